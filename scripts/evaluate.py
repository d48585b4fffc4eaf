"""Evaluate trained policies on fresh paths (docs/method.md §6).

    python scripts/evaluate.py checkpoint=outputs/train/<day>/<run>            # a run dir or a .pt file
    python scripts/evaluate.py 'checkpoints=[runA,runB,runC]' 'labels=[alpha 1,alpha 0.2,alpha 0.05]'
    python scripts/evaluate.py checkpoint=outputs/multirun/<day>/<sweep>    # every job of a -m sweep
    python scripts/evaluate.py checkpoint=<run> n_paths=100000 'inflations=[]'

Writes, under outputs/evaluate/<timestamp>_<unique>/: results.json, results.md (one
column per checkpoint, like the paper's Tables 1-2), cost_density.png (densities
overlaid) and trajectories_<label>.png (100 sample paths over the obstacles).
Exit codes: 0 done; 1 a bad configuration or checkpoint (one line on stderr, also for a
misspelled key); 130 / 143 stopped by SIGINT / SIGTERM. results.json and the other files are
written atomically, at the end: a stopped evaluation leaves none half-written, and run
again (the fresh paths are keyed by seed and path index) it gives the same result.

Under ``torchrun --nproc_per_node=K scripts/evaluate.py ...`` each process simulates a
contiguous shard of the fresh paths; collision counts are all-reduced (exactly the
single-process counts) and the costs gathered for the statistics; rank 0 writes.

A thin wrapper of ``risk-control evaluate`` (risk_control/cli/commands.py).
"""

from risk_control.cli.commands import run

if __name__ == "__main__":
    run("evaluate", invoked_as="python scripts/evaluate.py")
