"""SIGTERM and Ctrl-C as a request to stop at the next safe point. A cluster's preemption (SLURM) and torchrun's
shutdown send SIGTERM; `smv2d train` then finishes the iteration it is in, writes its checkpoint and exits, so
that ``--resume`` continues exactly there. A second signal stops at once."""

from __future__ import annotations

import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager


class StopRequest:
    """Which signal asked to stop (None: none yet)."""

    def __init__(self) -> None:
        self.signum: int | None = None

    def __bool__(self) -> bool:
        return self.signum is not None

    @property
    def name(self) -> str:
        return signal.Signals(self.signum).name if self.signum is not None else ""


@contextmanager
def stop_requests(message: str = "") -> Iterator[StopRequest]:
    """Within the block, SIGINT / SIGTERM set the request (and print ``message``, formatted with ``signal``)
    instead of raising; a second one raises KeyboardInterrupt. A signal that the process ignores (SIGINT of a
    job started with `&`) stays ignored. Outside the main thread nothing is installed."""
    request = StopRequest()
    if threading.current_thread() is not threading.main_thread():
        yield request
        return

    def handler(signum, frame):
        if request:
            raise KeyboardInterrupt
        request.signum = signum
        if message:
            print(message.format(signal=request.name), file=sys.stderr, flush=True)

    previous = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        if signal.getsignal(sig) is not signal.SIG_IGN:
            previous[sig] = signal.signal(sig, handler)
    try:
        yield request
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


@contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Within the block, SIGTERM raises KeyboardInterrupt, as Ctrl-C does (a command whose Ctrl-C path already
    cleans up and says how to resume: `smv2d ablate`, `smv2d ladder`)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
