"""SIGINT and SIGTERM as a graceful stop of the training loop, and the exit status of a stopped process.

A first signal during the loop is recorded and honoured at the end of the iteration: the
checkpoint is written and the run returns its best iterate. A second one interrupts at once.
"""
from __future__ import annotations

import signal
import threading

import torch

from ..risk import Communicator


def signal_exit_code(signum: int) -> int:
    """The shell's convention for a process stopped by signal ``signum``: 128 + signum."""
    return 128 + int(signum)


class GracefulStop:
    """SIGINT and SIGTERM handlers for a loop of iterations (the trainer's).

    While ``deferring`` is False (before the loop: imports, the reference solve) a signal
    raises KeyboardInterrupt at once, as Python's default SIGINT does. While True, the
    first signal is only recorded in ``signum``: the loop finishes its iteration, checks
    ``signum``, writes its checkpoint and stops. A second signal raises KeyboardInterrupt
    (an impatient user). Installs nothing outside the main thread (Python only delivers
    signals there); the previous handlers come back on exit.
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.signum: int | None = None
        self.deferring = False
        self._previous: dict[int, object] = {}

    def _handle(self, signum, frame) -> None:
        first = self.signum is None
        if first:
            self.signum = signum
        if not (self.deferring and first):
            raise KeyboardInterrupt

    def __enter__(self) -> "GracefulStop":
        if threading.current_thread() is threading.main_thread():
            for signum in self.SIGNALS:
                self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def __exit__(self, *exc) -> bool:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        self._previous.clear()
        return False


def stop_requested(stop: GracefulStop, comm: Communicator) -> bool:
    """Whether to stop before the next iteration; under torchrun the ranks agree (one tiny
    all-reduce of the largest signal number), so that all of them stop after the same iteration
    and can gather ζ to save it. The answer is the reduced flag alone, the same on every rank: a
    signal that lands on a rank after its flag was read counts at the next iteration."""
    if not comm.distributed:
        return stop.signum is not None
    flag = int(comm.all_reduce_max(torch.tensor([stop.signum or 0], device=comm.device))[0])
    if flag:
        stop.signum = stop.signum or flag
    return flag != 0
