"""`smv2d train`: AdamW (backbone lr multiplier), linear warm-up + cosine, grad-norm clipping, AMP on
CUDA, atomic checkpoints with exact resume, JSONL metrics, a rich progress bar, DDP under torchrun.

The loop, whole:
    for each batch (scene-ordered in stream mode, shuffled in pair mode):
        memory = previous iteration's (stream) | the previous frame run without grad (pair)
        loss = model(batch, memory)["losses"]["loss"]          # eq. 21
        backward, clip, step, schedule;  log;  checkpoint
"""

from __future__ import annotations

import dataclasses
import json
import math
import random
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
import torch
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from smv2d.config import ExperimentConfig, dump, to_dict
from smv2d.data.factory import build_dataset
from smv2d.data.loader import TorchDataset, collate, make_sampler
from smv2d.engine.checkpoint import (
    git_commit,
    link_checkpoint,
    load_checkpoint,
    memory_from_state,
    memory_to_state,
    prune_checkpoints,
    remove_stale_temps,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from smv2d.engine.dist import DistInfo, all_reduce_mean, barrier, init_distributed, shutdown
from smv2d.errors import CheckpointError, ConfigError, SMV2DError
from smv2d.model.build import build_model
from smv2d.model.memory import FrameMemory
from smv2d.utils.io import atomic_write_text, naming
from smv2d.utils.memory import peak_memory_mb
from smv2d.utils.signals import stop_requests
from smv2d.utils.tensors import to_device


class TrainingError(SMV2DError):
    """Training cannot go on (e.g. a non-finite loss)."""


class TrainingStopped(SMV2DError):
    """SIGTERM or Ctrl-C stopped training after an iteration, whose checkpoint was written; exit status 128 +
    the signal's number, as a process killed by it."""

    def __init__(self, message: str, signum: int):
        super().__init__(message)
        self.exit_code = 128 + signum


@dataclass
class TrainResult:
    work_dir: Path
    iterations: int
    checkpoint: Path
    seconds: float


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def param_groups(model: torch.nn.Module, cfg) -> list[dict[str, Any]]:
    backbone = [p for p in model.backbone.parameters() if p.requires_grad]
    ids = {id(p) for p in backbone}
    rest = [p for p in model.parameters() if p.requires_grad and id(p) not in ids]
    return [
        {"params": backbone, "lr": cfg.lr * cfg.backbone_lr_mult, "name": "backbone"},
        {"params": rest, "lr": cfg.lr, "name": "rest"},
    ]


def lr_factor(it: int, total: int, warmup: int, warmup_ratio: float, min_ratio: float) -> float:
    """Linear warm-up from warmup_ratio to 1, then cosine from 1 to min_ratio."""
    if warmup > 0 and it < warmup:
        return warmup_ratio + (1 - warmup_ratio) * it / warmup
    progress = (it - warmup) / max(1, total - warmup)
    return min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))


class _Skip(torch.utils.data.Sampler[int]):
    """The epoch's order without its first ``n`` indices (resuming mid-epoch)."""

    def __init__(self, sampler, n: int):
        self.sampler, self.n = sampler, n

    def __iter__(self) -> Iterator[int]:
        for k, i in enumerate(self.sampler):
            if k >= self.n:
                yield i

    def __len__(self) -> int:
        return max(0, len(self.sampler) - self.n)


def with_resolved_dataroot(cfg: ExperimentConfig) -> ExperimentConfig:
    """``cfg`` with ``data.dataroot`` (when set) an absolute path, as a checkpoint records it: a relative one would
    be read against whatever folder a later `smv2d eval` runs in."""
    if not cfg.data.dataroot:
        return cfg
    root = str(Path(cfg.data.dataroot).expanduser().resolve())
    return dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, dataroot=root))


def _same_root(a, b) -> bool:
    return a == b or (bool(a) and bool(b) and Path(a).expanduser().resolve() == Path(b).expanduser().resolve())


def _same_experiment(a: dict, b: dict) -> list[str]:
    """Fields that differ between two config dicts, except bookkeeping that may change on resume (a dataroot
    differs only if it names another folder: relative in an older checkpoint, absolute now)."""
    from smv2d.config.schema import BOOKKEEPING

    return [
        f"{s}.{k}"
        for s in ("data", "model", "train")
        for k in a[s]
        if (s, k) not in BOOKKEEPING
        and a[s][k] != b[s].get(k)
        and not ((s, k) == ("data", "dataroot") and _same_root(a[s][k], b[s].get(k)))
    ]


def trim_log(path: Path, iteration: int) -> None:
    """Keep the records of ``metrics.jsonl`` up to ``iteration`` (the checkpoint a run resumes from): the
    iterations logged after it are trained again and logged again, once. A torn last line is dropped too."""
    if not path.is_file():
        return
    lines = path.read_text().splitlines()
    kept = []
    for line in lines:
        try:
            if int(json.loads(line)["iteration"]) <= iteration:
                kept.append(line)
        except (ValueError, KeyError, TypeError):
            continue
    if kept != lines:
        atomic_write_text(path, "".join(f"{line}\n" for line in kept))


class Trainer:
    def __init__(
        self,
        cfg: ExperimentConfig,
        work_dir: str | Path | None = None,
        resume: bool = False,
        device: str = "auto",
        progress: bool = True,
    ):
        cfg = with_resolved_dataroot(cfg)  # the checkpoint records where the data is, from any folder
        self.cfg, self.resume, self.show_progress = cfg, resume, progress
        self.work_dir = Path(work_dir or Path("work_dirs") / cfg.name)
        self.info: DistInfo = init_distributed(device)
        t = cfg.train
        if t.mode == "stream" and t.batch_size != 1:
            raise ConfigError(
                f"train.batch_size = {t.batch_size}: the streaming mode carries one scene per process; "
                "use batch_size = 1 (the released code's setting) or train.mode = pair"
            )
        seed_everything(t.seed + self.info.rank)
        self.source = build_dataset(cfg.data, cfg.data.train_split, progress=self.info.is_main and progress)
        if self.info.world_size > len(self.source.scenes) and t.mode == "stream":
            raise ConfigError(
                f"{len(self.source.scenes)} training scenes cannot be streamed by {self.info.world_size} ranks"
            )
        self.sampler = make_sampler(
            self.source, t.mode, t.seed, self.info.rank, self.info.world_size, streams=t.stream_scenes
        )
        self.model = build_model(cfg).to(self.info.device)
        # pair mode runs the previous frame only for a model that reads history (not query = mono, S-config)
        self.needs_previous = t.mode == "pair" and self.model.uses_history
        self.dataset = TorchDataset(
            self.source,
            cfg.data.image_size,
            cfg.data.crop_bottom,
            previous_images=self.needs_previous,
            previous_history=t.previous_history,
            image_cache_mb=cfg.data.image_cache_mb,
        )
        self.pretrained_records = []
        if cfg.model.pretrained:  # (a resumed run's weights then come from its checkpoint)
            from smv2d.model.mmdet_weights import load_starting_weights

            self.pretrained_records = load_starting_weights(self.model, cfg.model.pretrained)
        self.net = self.model
        if self.info.enabled:
            self.net = torch.nn.parallel.DistributedDataParallel(
                self.model,
                device_ids=[self.info.local_rank] if self.info.device.type == "cuda" else None,
                find_unused_parameters=True,
            )
        self.optimizer = torch.optim.AdamW(
            param_groups(self.model, t), lr=t.lr, weight_decay=t.weight_decay, fused=True
        )
        self.iters_per_epoch = math.ceil(len(self.sampler) / t.batch_size)
        if self.info.enabled:  # ranks stream shards of unequal length: all stop at the shortest (no hang)
            n = torch.tensor([self.iters_per_epoch], device=self.info.device)
            torch.distributed.all_reduce(n, op=torch.distributed.ReduceOp.MIN)
            self.iters_per_epoch = int(n)
        self.total = t.max_iters or t.epochs * self.iters_per_epoch
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer, lambda it: lr_factor(it, self.total, t.warmup_iters, t.warmup_ratio, t.min_lr_ratio)
        )
        self.amp = t.amp and self.info.device.type == "cuda"
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.amp)
        self.iteration = 0
        # stream mode: per scene, the memory its last trained frame left, with that frame's epoch and index
        self.memory: dict[str, tuple[int, int, FrameMemory]] = {}
        self.commit = git_commit()

    # -- checkpoints ----------------------------------------------------------------------
    def state(self) -> dict[str, Any]:
        return {
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "scaler": self.scaler.state_dict(),
            "rng": rng_state(),
            "iteration": self.iteration,
            "memory": {
                scene: {"epoch": e, "index": i, "state": memory_to_state([m])[0]}
                for scene, (e, i, m) in self.memory.items()
            },
            "config": to_dict(self.cfg),
            "commit": self.commit,
            "world_size": self.info.world_size,
        }

    def save(self, periodic: bool) -> Path:
        """Write the state once: as iter_XXXXXXX.pth (periodic) with latest.pth linked to it, else as latest.pth."""
        latest = self.work_dir / "latest.pth"
        if self.info.is_main:
            if periodic:
                numbered = save_checkpoint(self.work_dir / f"iter_{self.iteration:07d}.pth", self.state())
                link_checkpoint(numbered, latest)
                prune_checkpoints(self.work_dir, self.cfg.train.keep_checkpoints)
            else:
                save_checkpoint(latest, self.state())
        return latest

    def load(self, path: Path) -> None:
        ckpt = load_checkpoint(path)
        diff = _same_experiment(ckpt["config"], to_dict(self.cfg))
        if diff:
            raise CheckpointError(
                f"{path}: cannot resume, the config differs in {', '.join(diff[:8])}"
                f"{' ...' if len(diff) > 8 else ''} (use another --work-dir for a new run)"
            )
        if ckpt.get("world_size", 1) != self.info.world_size:
            raise CheckpointError(
                f"{path}: written by {ckpt.get('world_size')} processes, resumed by {self.info.world_size}"
            )
        self.model.load_state_dict(ckpt["model"])
        self.optimizer.load_state_dict(ckpt["optimizer"])
        self.scheduler.load_state_dict(ckpt["scheduler"])
        self.scaler.load_state_dict(ckpt["scaler"])
        set_rng_state(ckpt["rng"])
        self.iteration = int(ckpt["iteration"])
        stored = ckpt["memory"] if isinstance(ckpt["memory"], dict) else {}  # (a list: an older format, dropped)
        self.memory = {}
        for scene, v in stored.items():
            memory = memory_from_state([v["state"]])[0]  # None: a frame of the detector-only iterations (no 3D stage)
            self.memory[scene] = (
                int(v["epoch"]),
                int(v["index"]),
                None if memory is None else memory.to(self.info.device),
            )

    # -- the loop -------------------------------------------------------------------------
    def batches(self) -> Iterator[dict[str, Any]]:
        """Batches from the current iteration on, epoch after epoch (the same order after a resume)."""
        t = self.cfg.train
        while True:
            epoch, offset = divmod(self.iteration, self.iters_per_epoch)
            self.sampler.set_epoch(epoch)
            loader = torch.utils.data.DataLoader(
                self.dataset,
                batch_size=t.batch_size,
                sampler=_Skip(self.sampler, offset * t.batch_size),
                collate_fn=collate,
                num_workers=self.cfg.data.num_workers,
                generator=torch.Generator().manual_seed(t.seed + epoch),
            )  # keeps the global RNG untouched
            for k, batch in enumerate(loader):
                if offset + k >= self.iters_per_epoch:
                    break
                yield batch

    def _memory_for(self, batch) -> list:
        if self.cfg.train.mode == "pair":
            if not self.needs_previous:
                return [None] * len(batch["scene_start"])
            return self.model.memory_from_previous(to_device(batch, self.info.device))
        memory = []
        for start, scene, index in zip(
            batch["scene_start"].tolist(), batch["current"]["scene"], batch["index_in_scene"]
        ):
            kept = self.memory.get(scene)  # only the memory of this scene's previous frame, left in this epoch
            memory.append(kept[2] if kept and not start and kept[0] == self.epoch and kept[1] == index - 1 else None)
        return memory

    @property
    def epoch(self) -> int:
        """The epoch of the iteration being trained (0-based)."""
        return self.iteration // self.iters_per_epoch

    def _keep_memory(self, batch, memory: list) -> None:
        if self.cfg.train.mode == "stream":
            for scene, index, m in zip(batch["current"]["scene"], batch["index_in_scene"], memory):
                self.memory[scene] = (self.epoch, int(index), m)

    def step(self, batch: dict[str, Any], mark: Callable[[str], None] = lambda phase: None):
        """One iteration (eq. 21's loss, backward, clip, AdamW, schedule); returns the model's output and the
        gradient norm. ``mark(phase)`` is called as each phase ends (the train-step profiler's clock)."""
        t = self.cfg.train
        self.model.masm.set_progress(self.iteration / self.total)
        batch = to_device(batch, self.info.device)
        memory = self._memory_for(batch)
        mark("previous frame")
        detector_only = self.iteration < t.detector_pretrain_iters  # ours: the 2D detector's pretraining
        with torch.autocast("cuda", enabled=self.amp):
            out = self.net(batch, memory, detector_only=detector_only)
        loss = out["losses"]["loss"]
        if not torch.isfinite(loss):
            latest = self.work_dir / "latest.pth"
            raise TrainingError(
                f"non-finite loss ({loss.item()}) at iteration {self.iteration + 1}; stopped. "
                f"The last good checkpoint stays at {latest}"
                f"{'' if latest.exists() else ' (none was written yet)'}"
            )
        mark("forward")
        self.optimizer.zero_grad(set_to_none=True)
        self.scaler.scale(loss).backward()
        mark("backward")
        self.scaler.unscale_(self.optimizer)
        grad_norm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), t.grad_clip) if t.grad_clip > 0 else None
        self.scaler.step(self.optimizer)
        self.scaler.update()
        self.scheduler.step()
        mark("optimizer")
        self._keep_memory(batch, out["memory"])
        self.iteration += 1
        return out, grad_norm

    def run(self, stop_after: int | None = None) -> TrainResult:
        t = self.cfg.train
        latest = self.work_dir / "latest.pth"
        if self.resume and latest.exists():
            self.load(latest)
        elif not self.resume and latest.exists():
            raise CheckpointError(f"{latest} exists: pass --resume to continue that run, or choose another --work-dir")
        log_path = self.work_dir / "metrics.jsonl"
        if self.info.is_main:
            self.work_dir.mkdir(parents=True, exist_ok=True)
            remove_stale_temps(self.work_dir)
            trim_log(log_path, self.iteration)
            dump(self.cfg, self.work_dir / "config.toml")
            if self.pretrained_records and not (self.resume and self.iteration):
                from smv2d.model.mmdet_weights import summary, write_load_report

                report = write_load_report(self.pretrained_records, self.work_dir / "pretrained_load.csv")
                if self.show_progress:
                    print(
                        f"starting weights {self.cfg.model.pretrained}: {summary(self.pretrained_records)}; "
                        f"every key in {report}",
                        flush=True,
                    )
        start, window = time.perf_counter(), time.perf_counter()
        columns = [
            TextColumn("[bold]train {task.fields[name]}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("loss {task.fields[loss]:.4f} lr {task.fields[lr]:.2e} {task.fields[speed]:.2f} it/s"),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
        ]
        self.net.train()
        show = self.show_progress and self.info.is_main
        console = Console()
        bar_visible = show and console.is_terminal  # rich hides its bar off a terminal: print log lines there
        stopping = stop_requests(
            "{signal}: training stops after this iteration and writes its checkpoint (again: at once)"
            if self.info.is_main
            else ""
        )
        with Progress(*columns, console=console, disable=not bar_visible) as bar, stopping as stop:
            task = bar.add_task(
                "train",
                total=self.total,
                completed=self.iteration,
                name=self.cfg.name,
                loss=0.0,
                lr=self.optimizer.param_groups[-1]["lr"],
                speed=0.0,
            )
            saved_at = self.iteration
            for batch in _until_stopped(self.batches(), stop):
                if self.iteration >= self.total:
                    break
                out, grad_norm = self.step(batch)
                losses = out["losses"]
                if self.iteration % t.log_interval == 0 or self.iteration == self.total:
                    speed = t.log_interval / max(1e-9, time.perf_counter() - window)
                    window = time.perf_counter()
                    record = {
                        "iteration": self.iteration,
                        "epoch": (self.iteration - 1) // self.iters_per_epoch,
                        "lr": self.optimizer.param_groups[-1]["lr"],
                        "it_per_s": round(speed, 4),
                        "grad_norm": None if grad_norm is None else float(grad_norm),
                        "memory_mb": round(peak_memory_mb(self.info.device), 1),
                    }
                    record.update({k: float(all_reduce_mean(v.detach(), self.info)) for k, v in losses.items()})
                    if self.info.is_main:
                        try:
                            with open(log_path, "a") as f:
                                f.write(json.dumps(record) + "\n")
                        except OSError as e:  # a full disk's write() names no file
                            raise naming(e, log_path) from None
                    bar.update(task, loss=record["loss"], lr=record["lr"], speed=speed)
                    if show and not bar_visible:
                        eta = (self.total - self.iteration) / max(speed, 1e-9)
                        print(
                            f"train {self.cfg.name}: iteration {self.iteration}/{self.total} loss {record['loss']:.4f} "
                            f"lr {record['lr']:.2e} {speed:.2f} it/s elapsed {_clock(time.perf_counter() - start)} "
                            f"ETA {_clock(eta)}",
                            flush=True,
                        )
                bar.update(task, completed=self.iteration)
                if self.iteration % t.checkpoint_interval == 0 or self.iteration == self.total:
                    self.save(periodic=self.iteration % t.checkpoint_interval == 0)
                    barrier(self.info)
                    saved_at = self.iteration
                if self._stop_signal(stop):
                    break
                if stop_after is not None and self.iteration >= stop_after:
                    break
        if stop and self.iteration < self.total:  # SIGTERM / Ctrl-C: the finished iterations are kept
            if saved_at != self.iteration:
                self.save(periodic=False)
                barrier(self.info)
            raise TrainingStopped(
                f"stopped by {stop.name} after iteration {self.iteration} of {self.total}; "
                f"checkpoint {latest}; continue with the same command and --resume",
                stop.signum,
            )
        return TrainResult(self.work_dir, self.iteration, latest, time.perf_counter() - start)

    def _stop_signal(self, stop) -> int:
        """The signal that asked to stop (0: none); with several ranks, all agree on rank 0's."""
        if self.info.enabled:
            flag = torch.tensor([float(stop.signum or 0)], device=self.info.device)
            torch.distributed.broadcast(flag, src=0)
            stop.signum = int(flag.item()) or None
        return stop.signum or 0

    def close(self) -> None:
        shutdown(self.info)


def _until_stopped(batches, stop) -> Iterator[Any]:
    """The batches, ending early where a stop was requested and the loader then failed (its worker processes
    received the same SIGINT / SIGTERM and died): the iterations done so far are still saved."""
    iterator = iter(batches)
    while True:
        try:
            batch = next(iterator)
        except StopIteration:
            return
        except Exception:
            if stop:
                return
            raise
        yield batch


def _clock(seconds: float) -> str:
    seconds = int(round(seconds))
    return f"{seconds // 3600}:{seconds // 60 % 60:02d}:{seconds % 60:02d}"


def train(
    cfg: ExperimentConfig,
    work_dir: str | Path | None = None,
    resume: bool = False,
    device: str = "auto",
    progress: bool = True,
) -> TrainResult:
    trainer = Trainer(cfg, work_dir, resume, device, progress)
    try:
        return trainer.run()
    finally:
        trainer.close()
