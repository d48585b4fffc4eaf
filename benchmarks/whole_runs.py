"""Whole runs as a user starts them, each in a fresh process: the wall time a user feels.

    python benchmarks/benchmark.py --sections runs            # the three runs below
    python benchmarks/benchmark.py --sections runs --quick    # the same commands, 20 iterations on 256 paths

- ``risk-control train`` (the unicycle at the defaults);
- ``risk-control train system=astrobee``;
- the README's Python trainer snippet (256 paths, 40 iterations).

Each row gives the process's wall time, the trainer's own time and iteration count (read from
its closing summary), and the ratio of the wall time to its target. The baseline measured in
the same run is a bare ``import risk_control.cli.commands`` in a fresh process: the start-up
that every command pays before its first iteration.
"""
from __future__ import annotations

import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def readme_snippet() -> str:
    """The README's one Python example, as it stands (tests/test_readme.py runs it too)."""
    return re.findall(r"^```python\n(.*?)^```", README.read_text(), flags=re.S | re.M)[0]


QUICK = ["scenarios.n_paths=256", "algorithm.iterations=20"]


def commands(quick: bool, out: Path) -> list[tuple[str, list[str], float]]:
    """(name, the arguments after the interpreter, the target wall time in s) of each run; the
    commands write into ``out``, and ``quick`` shortens them (not the README's snippet)."""
    train = ["-m", "risk_control", "train", *(QUICK if quick else [])]
    return [("risk-control train", [*train, f"output_dir={out / 'unicycle'}"], 30.0),
            ("risk-control train system=astrobee",
             [*train, "system=astrobee", f"output_dir={out / 'astrobee'}"], 180.0),
            ("README Python snippet", ["-c", readme_snippet()], 15.0)]


SUMMARY = re.compile(r"for (\d+) GDA iterations .*? in ([0-9.]+) s\.")


def _timed(args: list[str], cwd: Path) -> tuple[float, str]:
    began = time.perf_counter()
    done = subprocess.run([sys.executable, *args], cwd=cwd, capture_output=True, text=True)
    wall = time.perf_counter() - began
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(args)[:80]} exited with {done.returncode}: {done.stderr[-600:]}")
    return wall, done.stdout + done.stderr


def whole_runs(quick: bool = False) -> dict:
    """The rows of the module docstring, and the start-up baseline."""
    with tempfile.TemporaryDirectory(prefix="rc-runs-") as folder:
        cwd = Path(folder)
        startup, _ = _timed(["-c", "import risk_control.cli.commands"], cwd)
        rows = []
        for name, args, target in commands(quick, cwd):
            wall, out = _timed(args, cwd)
            found = SUMMARY.search(out)
            iterations, training = (int(found[1]), float(found[2])) if found else (None, None)
            rows.append({"run": name, "wall_s": wall, "training_s": training, "iterations": iterations,
                         "target_s": target, "wall_over_target": wall / target})
            print(f"{name}: {wall:.1f} s wall ({iterations} iterations, {training} s in the trainer), "
                  f"target {target:g} s: {wall / target:.2f}×", flush=True)
    return {"startup_s": startup, "quick": quick, "rows": rows}


def table(section: dict) -> str:
    lines = [f"start-up baseline (a fresh `import risk_control.cli.commands`): {section['startup_s']:.1f} s", "",
             "| run | wall s | iterations | s in the trainer | target s | wall / target |", "|---|---|---|---|---|---|"]
    for r in section["rows"]:
        trainer = "–" if r["training_s"] is None else f"{r['training_s']:.1f}"
        lines.append(f"| {r['run']} | {r['wall_s']:.1f} | {r['iterations']} | {trainer} | {r['target_s']:g} | "
                     f"{r['wall_over_target']:.2f} |")
    return "\n".join(lines)
