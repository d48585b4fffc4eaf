"""Train a risk-averse policy by gradient descent–ascent.

    python scripts/train.py                                   # a small default run (unicycle, CVaR_0.05)
    python scripts/train.py system=astrobee risk=cvar risk.alpha=0.05 algorithm.gamma=1e-8
    python scripts/train.py -m risk.alpha=1,0.2,0.05           # a sweep, one run per α
    python scripts/train.py experiment=unicycle_cvar           # the paper's setting
    python scripts/train.py resume=outputs/train/<day>/<run> algorithm.iterations=600   # go on

A thin wrapper: the work is risk_control.training.train(cfg). Exit codes: 0 done;
1 a bad configuration or checkpoint, or a diverged run (one line on stderr, also for a
misspelled key); 130 / 143 stopped by SIGINT / SIGTERM (last.pt written when the
iterations had begun: resume= goes on from it).
"""
from __future__ import annotations

import logging
import signal
import sys

import hydra
from omegaconf import DictConfig

from risk_control.checkpoint import CheckpointError
from risk_control.cli import (GracefulStop, StartupErrors, discard_refused_run, file_log, hydra_run_dir,
                              signal_exit_code)
from risk_control.config import TRAIN_SCHEMA, ConfigError, register_resolvers
from risk_control.training import TrainingDiverged, train

register_resolvers()
STARTUP = StartupErrors(TRAIN_SCHEMA)


def _stop_now(signum, frame):
    # Until train() installs its graceful stop (after validation), a signal just ends the process.
    raise SystemExit(signal_exit_code(signum))


@hydra.main(version_base="1.3", config_path="../conf", config_name="train")
def main(cfg: DictConfig) -> float:
    STARTUP.release()
    # SIGINT too, even when the shell that launched us in the background set it to "ignore".
    for signum in GracefulStop.SIGNALS:
        signal.signal(signum, _stop_now)
    try:
        result = train(cfg)
    except (ConfigError, CheckpointError, TrainingDiverged) as error:
        print(f"error: {error}", file=sys.stderr)
        file_log(f"error: {error}", logging.ERROR)
        discard_refused_run(hydra_run_dir())  # a refused run leaves no empty folder behind
        sys.exit(1)
    print(result.summary())
    file_log(result.summary())
    for line in result.warnings():  # not converged, or colliding more than the start: one line each
        print(line, file=sys.stderr)
        file_log(line, logging.WARNING)
    if result.interrupted:
        sys.exit(signal_exit_code(result.stop_signal or signal.SIGINT))
    return result.final["risk"]  # the objective a Hydra sweeper (e.g. Optuna) minimises


if __name__ == "__main__":
    with STARTUP:
        main()
