"""``python -m risk_control.cli.launch``: torchrun, with the shell's exit status for a signal.

It takes torchrun's own arguments and runs torchrun in this process. The one difference is
what a SIGINT or SIGTERM to the launcher ends in:

* torchrun forwards the signal to every rank. Each rank finishes its iteration, rank 0 writes
  ``checkpoints/last.pt``, and every rank exits 130 (SIGINT) or 143 (SIGTERM).
* torchrun itself then raises its ``SignalException`` and exits 1 with a traceback. This
  launcher prints one line instead and exits 128 + the signal's number, so a job scheduler
  sees the same status as from a one-process run of ``scripts/train.py``.

Any other ending (success, a failed rank) is torchrun's own, unchanged.

    python -m risk_control.cli.launch --standalone --nproc_per_node=2 scripts/train.py \\
        scenarios.device=cpu output_dir=runs/x hydra.run.dir=runs/x
"""
from __future__ import annotations

import signal
import sys


def main(argv: list[str] | None = None) -> int:
    from torch.distributed.elastic.multiprocessing.api import SignalException
    from torch.distributed.run import main as torchrun

    try:
        torchrun(argv)
    except BaseException as error:
        stopped = _signal_exception(error, SignalException)
        if stopped is None:
            raise
        name = signal.Signals(stopped.sigval).name
        print(f"stopped by {name}: every rank was sent {name} and ended its iteration; a training run "
              f"keeps checkpoints/last.pt (resume= goes on from it)", file=sys.stderr)
        return 128 + int(stopped.sigval)
    return 0


def _signal_exception(error: BaseException, kind: type) -> BaseException | None:
    """The SignalException that ``error`` is or arose while handling: torchrun's agent tears the
    workers down inside its handler, and the signal can land in its bookkeeping there."""
    seen = set()
    while error is not None and id(error) not in seen:
        if isinstance(error, kind):
            return error
        seen.add(id(error))
        error = error.__cause__ or error.__context__
    return None


if __name__ == "__main__":
    sys.exit(main())
