"""One stage of the test-size study (conf/reproduce/test.yaml) as stored numbers: Astrobee's
α = 0.05 policy at training seed 12, its training history and its evaluation on fresh paths.

``python tests/study_stage.py --save`` runs the test-size study and writes the stage to
``tests/data/study_stage.json`` with the machine's signature (tests/bitwise_arrays.py).
tests/test_reproduce.py compares every new run of that study with it: bit for bit on a machine
of the same signature, and within the 95 % intervals on another. Regenerate it whenever the
study's training changes (a default, an experiment preset, the test preset).
"""
from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path

from bitwise_arrays import signature

ROOT = Path(__file__).resolve().parents[1]
FILE = ROOT / "tests" / "data" / "study_stage.json"
SYSTEM, SEED, KEY = "astrobee", 12, "gda_a0.05"
ESTIMATES = ("collision_rate", "mean_cost", "cvar_05")


def record(run_dir: Path) -> dict:
    """The stage's numbers in a finished study's run directory."""
    folder = Path(run_dir) / SYSTEM / f"seed{SEED}"
    training = json.loads((folder / "trainings" / f"{KEY}.json").read_text())
    evaluation = json.loads((folder / "evaluations" / f"{KEY}.json").read_text())
    return {"stage": f"{SYSTEM}/seed{SEED}/{KEY}",
            "history": {k: training["history"][k] for k in ("risk", "objective", "grad_norm", "step_norm")},
            "final": training["final"],
            "evaluation": {k: evaluation[k] for k in ("n_paths", "seed", "collisions", *ESTIMATES)}}


def stored() -> dict:
    return json.loads(FILE.read_text())


if __name__ == "__main__":
    with tempfile.TemporaryDirectory() as folder:
        proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "reproduce.py"), "reproduce=test", "jobs=1",
                               f"hydra.run.dir={folder}/run"], cwd=ROOT, capture_output=True, text=True)
        if proc.returncode != 0:
            sys.exit(proc.stderr[-3000:])
        payload = {"signature": signature(), **record(Path(folder) / "run")}
    print(json.dumps(payload["evaluation"], indent=1))
    if "--save" in sys.argv:
        FILE.write_text(json.dumps(payload, indent=1) + "\n")
        print(f"wrote {FILE}")
