"""A user's own system end to end from the command line (issue 32, 2): the PointMass of the docs'
"Add your own system", its class in ``my_systems.py`` and its config in ``my_conf/system/``,
in a folder outside the package, trained, evaluated, exported, resumed and swept with one
command each, as a user types them (``PYTHONPATH=.`` and ``--config-dir my_conf``):

    PYTHONPATH=. risk-control train --config-dir my_conf system=point_mass
    PYTHONPATH=. risk-control evaluate --config-dir my_conf system=point_mass checkpoint=<run>
    risk-control export checkpoint=<run>
    PYTHONPATH=. risk-control train --config-dir my_conf resume=<run> algorithm.iterations=<more>
    PYTHONPATH=. risk-control train -m --config-dir my_conf system=point_mass risk.alpha=0.2,1

The training summary prints the evaluate command for its run, and that printed line is what
the evaluation test runs. Tiny sizes: the whole file takes well under two minutes on 2 cores.
"""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from risk_control.io.checkpoint import load_checkpoint

ROOT = Path(__file__).resolve().parents[1]
# the system's own steps (50, from its config) stay: a resume restates nothing
TINY = ["scenarios.n_paths=64", "algorithm.iterations=3", "reference.iterations=20", "logging.progress=false",
        "logging.figure_every=null", "logging.n_trajectories=0", "scenarios.device=cpu"]
EVALUATE_TINY = ["n_paths=2000", "inflations=[0.1]", "inflation_n_paths=400", "n_trajectories=0", "progress=false"]
CLI = ["risk-control"] if shutil.which("risk-control") else [sys.executable, "-m", "risk_control"]


def _block(pattern: str, language: str) -> str:
    """The first ```<language> block of the README or the docs that contains ``pattern``."""
    for page in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        for block in re.findall(rf"```{language}\n(.*?)```", page.read_text(), flags=re.S):
            if pattern in block:
                return block
    raise AssertionError(f"no ```{language} block with {pattern!r} in the README or docs/")


def _run(args, cwd, pythonpath: bool = True, timeout=300):
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    if pythonpath:
        env["PYTHONPATH"] = "."
    return subprocess.run(args, cwd=cwd, capture_output=True, text=True, timeout=timeout, env=env)


def _summary_command(stdout: str) -> str:
    found = re.search(r"Evaluate on fresh paths with: (.+)$", stdout, flags=re.M)
    assert found, stdout
    return found.group(1).strip()


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    """The user's folder, with one trained run in run/ (and the training's stdout)."""
    root = tmp_path_factory.mktemp("mine")
    (root / "my_systems.py").write_text(_block("class PointMass", "python"))
    (root / "my_conf" / "system").mkdir(parents=True)
    (root / "my_conf" / "system" / "point_mass.yaml").write_text(_block("_target_: my_systems.PointMass", "yaml"))
    train = _run([*CLI, "train", "--config-dir", "my_conf", "system=point_mass", *TINY, "hydra.run.dir=run"], root)
    assert train.returncode == 0, train.stderr
    return root, train.stdout


def test_training_prints_the_exact_evaluate_command(folder):
    root, stdout = folder
    assert (root / "run" / "checkpoints" / "final.pt").is_file()
    assert _summary_command(stdout) == ("PYTHONPATH=. risk-control evaluate --config-dir my_conf system=point_mass "
                                        "checkpoint=run")


def test_the_printed_evaluate_command_evaluates_the_run(folder):
    """The summary's line, run as printed (a shell, PYTHONPATH included), from the user's folder;
    its tables name the paths they were measured on."""
    root, stdout = folder
    command = _summary_command(stdout)
    if CLI[0] != "risk-control":
        command = command.replace("risk-control", f"{sys.executable} -m risk_control", 1)
    out = subprocess.run(f"{command} {' '.join(EVALUATE_TINY)} hydra.run.dir=eval", shell=True, cwd=root,
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert (root / "eval" / "results.json").is_file()
    markdown = (root / "eval" / "results.md").read_text()
    assert "# Evaluation on 2,000 fresh paths per policy" in markdown
    assert "On 400 fresh paths per policy and inflation" in markdown and "| +10% |" in markdown
    assert markdown.strip() in out.stdout  # what it prints is what it writes


def test_export_reads_only_the_checkpoint(folder, tmp_path):
    """No PYTHONPATH, no --config-dir: export needs the policy's tensors, not the class. The
    training's own command line (--config-dir my_conf system=point_mass) works too."""
    root, _ = folder
    out = _run([*CLI, "export", "checkpoint=run", f"output_dir={tmp_path / 'bare'}"], root, pythonpath=False)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == [str(tmp_path / "bare" / "policy.pt2"), str(tmp_path / "bare" / "policy.npz")]
    assert "float32" in out.stderr and len(out.stderr.strip().splitlines()) == 1  # the pt2's input dtype, said
    same = _run([*CLI, "export", "--config-dir", "my_conf", "system=point_mass", "checkpoint=run",
                 f"output_dir={tmp_path / 'same'}"], root)
    assert same.returncode == 0, same.stderr
    arrays = np.load(tmp_path / "bare" / "policy.npz")
    assert str(arrays["system"]) == "point_mass" and "feedforward[k]" in str(arrays["formula"])
    assert arrays["feedforward"].shape == (50, 2) and arrays["gain"].shape == (2, 4)
    program = torch.export.load(str(tmp_path / "bare" / "policy.pt2")).module()
    t = torch.linspace(0.0, 5.0, 7)
    u = program(t, torch.zeros(7, 4))
    k = np.clip(np.floor(t.numpy() / 0.1 + 1e-6), 0, 49).astype(int)
    expected = arrays["feedforward"][k] + (0 - arrays["reference"][k]) @ arrays["gain"].T
    np.testing.assert_allclose(u.numpy(), expected, rtol=1e-5, atol=1e-6)
    wide = program(t.double(), torch.zeros(7, 4, dtype=torch.float64))  # numpy's float64, uncast
    assert wide.dtype == torch.float64
    np.testing.assert_allclose(wide.numpy(), expected, rtol=1e-5, atol=1e-6)


def test_resume_goes_on_with_the_users_own_config_dir(folder, tmp_path):
    """``--config-dir my_conf`` names the class the checkpoint's config holds: nothing is
    restated, the budget grows, and the summary still prints the run's evaluate command."""
    root, _ = folder
    shutil.copytree(root / "run", root / "run_resumed")
    out = _run([*CLI, "train", "--config-dir", "my_conf", "resume=run_resumed", "algorithm.iterations=5",
                "logging.progress=false"], root)
    assert out.returncode == 0, out.stderr
    assert load_checkpoint(root / "run_resumed" / "checkpoints" / "final.pt")["iteration"] == 5
    assert _summary_command(out.stdout) == ("PYTHONPATH=. risk-control evaluate --config-dir my_conf "
                                            "system=point_mass checkpoint=run_resumed")


def test_a_sweep_of_the_users_system_trains_each_job_and_evaluates_as_one(folder):
    """``-m`` anywhere on the line (flags go before the overrides for argparse); the sweep folder
    is then evaluated as one table, a column per job."""
    root, _ = folder
    sweep = _run([*CLI, "train", "--config-dir", "my_conf", "system=point_mass", "-m", "risk.alpha=0.2,1", *TINY,
                  "algorithm.iterations=2", "hydra.sweep.dir=sweep"], root)
    assert sweep.returncode == 0, sweep.stderr
    jobs = sorted(p.name for p in (root / "sweep").iterdir() if p.is_dir())
    assert jobs == ["0_point_mass_cvar0.2", "1_point_mass_cvar1"]
    for job in jobs:
        assert load_checkpoint(root / "sweep" / job)["system"] == "point_mass"
    evaluate = _run([*CLI, "evaluate", "--config-dir", "my_conf", "system=point_mass", "checkpoint=sweep",
                     *EVALUATE_TINY, "inflations=[]", "hydra.run.dir=eval_sweep"], root)
    assert evaluate.returncode == 0, evaluate.stderr
    header = (root / "eval_sweep" / "results.md").read_text().splitlines()[2]
    assert header.count(" | ") == 2, header
