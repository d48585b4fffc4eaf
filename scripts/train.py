"""Train a risk-averse policy by gradient descent–ascent.

    python scripts/train.py                                   # a small default run (unicycle, CVaR_0.05)
    python scripts/train.py system=astrobee risk=cvar risk.alpha=0.05 algorithm.gamma=1e-8
    python scripts/train.py -m risk.alpha=1,0.2,0.05           # a sweep, one run per α
    python scripts/train.py experiment=unicycle_cvar           # the paper's setting
    python scripts/train.py resume=outputs/train/<day>/<run> algorithm.iterations=600   # go on

A thin wrapper of ``risk-control train`` (risk_control/cli/commands.py): the work is
risk_control.training.loop.train(cfg).
Exit codes: 0 done;
1 a bad configuration or checkpoint, or a diverged run (one line on stderr, also for a
misspelled key); 130 / 143 stopped by SIGINT / SIGTERM (last.pt written when the
iterations had begun: resume= goes on from it).
"""

from risk_control.cli.commands import run

if __name__ == "__main__":
    run("train", invoked_as="python scripts/train.py")
