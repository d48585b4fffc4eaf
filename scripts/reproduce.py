"""Reproduce the paper's study on both systems, against baselines, and publish the results.

    python scripts/reproduce.py                     # the full study, outputs/reproduce/<run>/
    python scripts/reproduce.py reproduce=quick     # the same pipeline at a small size
    python scripts/reproduce.py resume=true         # finish the latest run of the same size
    python scripts/reproduce.py publish=true        # and copy results.md + figures to docs/

A thin wrapper: the work is risk_control.reproduce.run_study(cfg); conf/reproduce.yaml
lists every setting. Exit codes: 0 done (1 with strict=true when a check fails), 1 a bad
configuration or a diverged training run (one line on stderr), 130 / 143 stopped by SIGINT / SIGTERM (the
stages in progress are abandoned, finished ones stay on disk: resume=true goes on).
"""
from __future__ import annotations

import shlex
import signal
import sys

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, open_dict

from risk_control.checkpoint import CheckpointError
from risk_control.cli import GracefulStop, StartupErrors, discard_refused_run, hydra_run_dir, signal_exit_code
from risk_control.config import ConfigError, register_resolvers
from risk_control.reproduce import SCHEMA, run_study
from risk_control.reproduce_stages import StudyDiverged

register_resolvers()
STARTUP = StartupErrors(SCHEMA)


def _interrupt(signum, frame):
    raise KeyboardInterrupt(signum)


@hydra.main(version_base="1.3", config_path="../conf", config_name="reproduce")
def main(cfg: DictConfig) -> None:
    STARTUP.release()
    # SIGTERM stops like Ctrl-C; SIGINT too when a background launch set it to "ignore"
    for signum in GracefulStop.SIGNALS:
        signal.signal(signum, _interrupt)
    if cfg.command is None:
        with open_dict(cfg):
            cfg.command = " ".join(["python scripts/reproduce.py", *map(shlex.quote, HydraConfig.get().overrides.task)])
    try:
        summary = run_study(cfg)
    except (ConfigError, CheckpointError, StudyDiverged) as error:
        print(f"error: {error}", file=sys.stderr)
        discard_refused_run(hydra_run_dir())  # a study refused before it began leaves no empty folder
        sys.exit(1)
    except KeyboardInterrupt as stop:
        print("interrupted: the finished stages are on disk; go on with resume=true", file=sys.stderr)
        sys.exit(signal_exit_code(stop.args[0] if stop.args else signal.SIGINT))
    if cfg.strict and summary["passed"] < len(summary["checks"]):
        sys.exit(1)


if __name__ == "__main__":
    with STARTUP:
        main()
