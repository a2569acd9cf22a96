"""Timing and memory probes for `smv2d bench`: per-module wall time (synchronised on CUDA) and the peak
memory a function allocates (CUDA's allocator statistics; on the CPU, the profiler's allocation events)."""

from __future__ import annotations

import contextlib
import statistics
import time
from collections import defaultdict
from typing import Any, Callable, Iterator

import torch


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


class ModuleTimer:
    """Wraps named callables (module forwards, methods, module-level functions) and sums their wall time per
    frame; ``frame()`` opens a frame, ``summary()`` gives median and spread over the frames."""

    def __init__(self, device: torch.device):
        self.device = device
        self.frames: list[dict[str, float]] = []
        self._current: dict[str, float] | None = None
        self._undo: list[Callable[[], None]] = []

    def timed(self, fn: Callable, name: str) -> Callable:
        """``fn`` with its wall time added to ``name`` while a frame is open (a pass-through otherwise)."""

        def call(*args, **kwargs):
            if self._current is None:
                return fn(*args, **kwargs)
            synchronize(self.device)
            start = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                synchronize(self.device)
                self._current[name] = self._current.get(name, 0.0) + time.perf_counter() - start

        return call

    def wrap(self, owner: Any, attr: str, name: str) -> None:
        original = getattr(owner, attr)
        had_own = attr in vars(owner) if hasattr(owner, "__dict__") else False
        setattr(owner, attr, self.timed(original, name))
        self._undo.append(lambda: setattr(owner, attr, original) if had_own else delattr(owner, attr))

    def restore(self) -> None:
        for undo in reversed(self._undo):
            undo()
        self._undo.clear()

    @contextlib.contextmanager
    def frame(self) -> Iterator[dict[str, float]]:
        self._current = defaultdict(float)
        try:
            yield self._current
        finally:
            self.frames.append(dict(self._current))
            self._current = None

    def summary(self) -> dict[str, dict[str, float]]:
        """name -> median / p10 / p90 / min / max in milliseconds over the recorded frames."""
        names = {n for f in self.frames for n in f}
        return {n: spread([f.get(n, 0.0) for f in self.frames]) for n in sorted(names)}


def spread(seconds: list[float]) -> dict[str, float]:
    ms = sorted(1000 * s for s in seconds)
    q = (lambda p: ms[min(len(ms) - 1, max(0, round(p * (len(ms) - 1))))]) if ms else (lambda p: float("nan"))
    return {
        "median_ms": statistics.median(ms) if ms else float("nan"),
        "p10_ms": q(0.1),
        "p90_ms": q(0.9),
        "min_ms": ms[0] if ms else float("nan"),
        "max_ms": ms[-1] if ms else float("nan"),
        "n": len(ms),
    }


def peak_allocated_mb(fn: Callable[[], Any], device: torch.device) -> float:
    """Peak memory allocated while ``fn`` runs, above what was allocated before it (MiB).

    CUDA: ``max_memory_allocated``. CPU: the profiler's allocation events (every op's self allocation at its
    start, every free at its time), whose running sum peaks where the allocator's use did. The CPU's peak RSS
    cannot be reset, so it is not usable for one function in a process that already ran others."""
    if device.type == "cuda":
        synchronize(device)
        torch.cuda.reset_peak_memory_stats(device)
        before = torch.cuda.memory_allocated(device)
        fn()
        synchronize(device)
        return (torch.cuda.max_memory_allocated(device) - before) / 2**20
    from torch.profiler import ProfilerActivity, profile

    with quiet_native_stderr(), profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
        fn()
    deltas = []
    for e in prof.events():
        if e.name == "[memory]":
            deltas.append((e.time_range.start, 1, e.cpu_memory_usage))
        elif e.self_cpu_memory_usage:
            deltas.append((e.time_range.start, 0, e.self_cpu_memory_usage))
    running = peak = 0
    for _, _, nbytes in sorted(deltas):
        running += nbytes
        peak = max(peak, running)
    return peak / 2**20


@contextlib.contextmanager
def quiet_native_stderr() -> Iterator[None]:
    """Silence what native code writes to fd 2 (the profiler's start/stop and GPU-probe lines on a CPU machine)."""
    import os
    import sys

    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 2)
            yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def time_call(fn: Callable[[], Any], device: torch.device, iters: int, warmup: int) -> dict[str, float]:
    for _ in range(warmup):
        fn()
    seconds = []
    for _ in range(iters):
        synchronize(device)
        start = time.perf_counter()
        fn()
        synchronize(device)
        seconds.append(time.perf_counter() - start)
    return spread(seconds)
