"""torch.distributed under torchrun: NCCL on GPUs, gloo on CPUs; a no-op for a single process."""

from __future__ import annotations

import os
import re
from dataclasses import dataclass

import torch
import torch.distributed as dist


@dataclass(frozen=True)
class DistInfo:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1


def check_device(device: str, allow_auto: bool = True, here: bool = True) -> str:
    """``device`` if it is one this machine has: auto (CUDA if available), cpu, cuda or cuda:N; else a
    ConfigError naming what is valid here. ``here = False``: the name only (commands printed to run elsewhere)."""
    from smv2d.errors import ConfigError

    valid = ("auto, " if allow_auto else "") + "cpu, cuda or cuda:N"
    name = str(device).strip().lower()
    match = re.fullmatch(r"cuda(?::(\d+))?", name)
    if name == "cpu" or (allow_auto and name == "auto"):
        return name
    if not match:
        raise ConfigError(f"--device {device!r} is not a device this toolkit runs on; valid: {valid}")
    if not here:
        return name
    if not torch.cuda.is_available():
        raise ConfigError(
            f"--device {device}: no CUDA device is available on this machine "
            f"(torch {torch.__version__}, torch.cuda.is_available() is False); use --device cpu"
        )
    if match.group(1) is not None and int(match.group(1)) >= torch.cuda.device_count():
        raise ConfigError(
            f"--device {device}: this machine has {torch.cuda.device_count()} CUDA device(s), "
            f"cuda:0 to cuda:{torch.cuda.device_count() - 1}"
        )
    return name


def init_distributed(device: str = "auto") -> DistInfo:
    """Read torchrun's environment (RANK, WORLD_SIZE, LOCAL_RANK) and initialise the process group."""
    device = check_device(device)
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    use_cuda = torch.cuda.is_available() if device == "auto" else device.startswith("cuda")
    if device.startswith("cuda:") and world == 1:
        local = int(device.split(":")[1])
    dev = torch.device(f"cuda:{local}" if use_cuda else "cpu")
    if use_cuda:
        torch.cuda.set_device(dev)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if use_cuda else "gloo")
    return DistInfo(rank, world, local, dev)


def barrier(info: DistInfo) -> None:
    if info.enabled:
        dist.barrier()


def all_reduce_mean(value: torch.Tensor, info: DistInfo) -> torch.Tensor:
    if not info.enabled:
        return value
    value = value.detach().clone()
    dist.all_reduce(value)
    return value / info.world_size


def shutdown(info: DistInfo) -> None:
    if info.enabled and dist.is_initialized():
        dist.destroy_process_group()
