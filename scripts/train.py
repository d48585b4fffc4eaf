"""Train a risk-averse policy by gradient descent–ascent.

    python scripts/train.py                                   # a small default run (unicycle, CVaR_0.05)
    python scripts/train.py system=astrobee risk=cvar risk.alpha=0.05 algorithm.gamma=1e-8
    python scripts/train.py -m risk.alpha=1,0.2,0.05           # a sweep, one run per α
    python scripts/train.py experiment=unicycle_cvar           # the paper's setting

A thin wrapper: the work is risk_control.training.train(cfg). Exit codes: 0 done,
1 bad configuration or checkpoint, or a diverged run (one line on stderr), 130 interrupted (last.pt written).
"""
from __future__ import annotations

import signal
import sys

import hydra
from omegaconf import DictConfig

from risk_control.checkpoint import CheckpointError
from risk_control.config import ConfigError, register_resolvers
from risk_control.training import TrainingDiverged, train

register_resolvers()


def _interrupt(signum, frame):
    raise KeyboardInterrupt


@hydra.main(version_base="1.3", config_path="../conf", config_name="train")
def main(cfg: DictConfig) -> float:
    # SIGTERM (a scheduler's pre-emption) stops like Ctrl-C. SIGINT too, even when the shell
    # that launched us in the background set it to "ignore" (Python then installs no handler).
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, _interrupt)
    try:
        result = train(cfg)
    except (ConfigError, CheckpointError, TrainingDiverged) as error:
        print(f"error: {error}", file=sys.stderr)
        sys.exit(1)
    print(result.summary())
    if result.interrupted:
        sys.exit(130)
    return result.final["risk"]  # the objective a Hydra sweeper (e.g. Optuna) minimises


if __name__ == "__main__":
    main()
