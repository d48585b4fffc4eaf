"""Reproduce the paper's study on both systems, against baselines, and publish the results.

    python scripts/reproduce.py                     # the full study, outputs/reproduce/<run>/
    python scripts/reproduce.py reproduce=quick     # the same pipeline at a small size
    python scripts/reproduce.py resume=true         # finish the latest run of the same size
    python scripts/reproduce.py publish=true        # and copy results.md + figures to docs/

A thin wrapper of ``risk-control reproduce`` (risk_control/cli/commands.py): the work is
risk_control.study.reproduce.run_study(cfg); conf/reproduce.yaml lists every setting. Exit codes: 0 done
(1 with strict=true when a check fails), 1 a bad configuration or a diverged training run (one line on stderr),
130 / 143 stopped by SIGINT / SIGTERM (the stages in progress are abandoned, finished ones stay on disk:
resume=true goes on).
"""

from risk_control.cli.commands import run

if __name__ == "__main__":
    run("reproduce", invoked_as="python scripts/reproduce.py")
