"""This checkout's speed against another commit's, measured in one run: a change that only
restructures code should show ratios within the run-to-run spread.

    python benchmarks/compare_commits.py --base f28d204 --rounds 3

The base commit is checked out into a temporary git worktree (removed afterwards). Each round
runs the same probe once in a fresh process per tree, the trees alternating, so that both see
the same machine load; the table gives the median (min–max) per tree and this/base as a
rate ratio (> 1: this checkout is faster). The probe uses only the top-level public names,
so it runs against any commit that has them:

- ``gradient N``: one adjoint gradient (``weighted_gradient``) of Astrobee, float32, S = 200;
- ``evaluation``: ``evaluate_policy`` on 2¹⁸ fresh paths, after a first call on 1024 (whose
  imports and allocations are not the simulation's rate);
- ``trainer``: the seconds per GDA iteration of ``train`` on the unicycle at N = 512 (what
  the training loop itself costs around the gradient), from the run's own iteration times.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

PROBE = r"""
import json, sys, tempfile, time
import torch
torch.set_num_threads(int(sys.argv[1]))
from risk_control import Astrobee, NoiseSource, Policy, compose_train, evaluate_policy, train, weighted_gradient
out = {}
system = Astrobee().to(torch.float32)
steps, m, n = system.steps, system.control_dim, system.state_dim
gain = torch.zeros(m, n)
gain[0, 3] = gain[1, 4] = -2.0  # velocity damping on both axes and the rotation: a stable closed loop
gain[2, 5] = -3.2e-2
policy = Policy(torch.zeros(steps, m), torch.zeros(steps + 1, n), system.horizon, gain=gain)
for n_paths in (4096, 32768):
    noise = NoiseSource.for_system(system, 0).increments(0, n_paths, dtype=torch.float32)
    weights = torch.ones(n_paths)
    best = float("inf")
    for _ in range(3):
        for p in policy.params():
            p.grad = None
        began = time.perf_counter()
        weighted_gradient(system, policy, noise, weights)
        best = min(best, time.perf_counter() - began)
    out[f"gradient {n_paths}"] = n_paths * steps / best / 1e6
    del noise
evaluate_policy(system, policy, n_paths=1024, seed=1, keep_costs=False)  # first-call costs (imports) out of the timing
began = time.perf_counter()
evaluate_policy(system, policy, n_paths=2**18, seed=1, keep_costs=False)
out["evaluation"] = 2**18 * steps / (time.perf_counter() - began) / 1e6
with tempfile.TemporaryDirectory() as folder:
    cfg = compose_train(["scenarios.n_paths=512", "algorithm.iterations=30", "logging.progress=false",
                         "reference.iterations=20", "algorithm.stopping.window=0", "logging.figure_every=0",
                         "logging.checkpoint_every=0", "logging.n_trajectories=0", f"output_dir={folder}/run"])
    times = train(cfg).times
    out["trainer"] = (len(times) - 1) / (times[-1] - times[0])  # iterations per second
print(json.dumps(out))
"""
UNITS = {"trainer": "iterations/s"}


def _probe(tree: Path, threads: int) -> dict[str, float]:
    env = {**os.environ, "PYTHONPATH": str(tree), "PYTHONWARNINGS": "ignore",
           "RISK_CONTROL_CACHE": tempfile.mkdtemp(prefix="rc-cache-")}
    proc = subprocess.run([sys.executable, "-c", PROBE, str(threads)], cwd=tree, env=env, capture_output=True,
                          text=True, timeout=1800)
    if proc.returncode != 0:
        raise SystemExit(f"the probe failed in {tree}: {proc.stderr.strip().splitlines()[-1:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _row(values: list[float]) -> str:
    return f"{statistics.median(values):.3g} ({min(values):.3g}–{max(values):.3g})"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--base", required=True, help="the commit to compare against (any git revision)")
    parser.add_argument("--rounds", type=int, default=3, help="probes per tree, alternating (default 3)")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    if args.rounds < 1:
        parser.error(f"--rounds={args.rounds} must be at least 1")
    with tempfile.TemporaryDirectory(prefix="rc-base-") as folder:
        base = Path(folder) / "tree"
        subprocess.run(["git", "worktree", "add", "--detach", str(base), args.base], cwd=ROOT, check=True,
                       capture_output=True)
        try:
            runs: dict[str, list[dict]] = {"this": [], "base": []}
            for i in range(args.rounds):
                for name, tree in (("this", ROOT), ("base", base)) if i % 2 == 0 else (("base", base), ("this", ROOT)):
                    runs[name].append(_probe(tree, args.threads))
                    print(f"round {i + 1}/{args.rounds}: {name} done", file=sys.stderr)
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(base)], cwd=ROOT, capture_output=True)
    print(f"| figure ({args.threads} threads) | this checkout | {args.base} | this / base |\n|---|---|---|---|")
    for key in runs["this"][0]:
        this, other = [r[key] for r in runs["this"]], [r[key] for r in runs["base"]]
        unit = UNITS.get(key, "M sample-steps/s")
        print(f"| {key}, {unit} | {_row(this)} | {_row(other)} | "
              f"{statistics.median(this) / statistics.median(other):.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
