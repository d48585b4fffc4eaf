"""Size bounds and the run-folder lock (issue 28, points 5 and 10).

* A feedback, a figure sample or a physical key too large for this machine (or for the physics)
  is one line through the CLI, exit 1, no traceback, and it comes before any reference solve or
  allocation: each refusal takes only the config's composition and check (the same values
  inside a checkpoint's config are one line on resume too).
* A run folder is locked while a process trains in it: a second ``train resume=`` of it is one
  line naming the folder while the first runs; a lock left by a killed process blocks nothing.
"""
from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from hydra import compose, initialize_config_dir

from risk_control.io.checkpoint import load_checkpoint, save_checkpoint
from risk_control.config.compose import CONF_DIR
from risk_control.io.run_folder import LOCK_NAME
from risk_control.training.loop import train

from cli_driver import run_cases

TINY = ["system.steps=20", "scenarios.n_paths=32", "algorithm.iterations=2", "logging.figure_every=null",
        "logging.checkpoint_every=0", "logging.n_trajectories=0", "logging.progress=false", "reference.iterations=20",
        "scenarios.device=cpu"]
TINY_EVAL = ["n_paths=40", "inflation_n_paths=20", "inflations=[]", "progress=false", "device=cpu"]
# One refusal inside a started interpreter (tests/cli_driver.py): composing the config and checking
# it; a reference solve or a 16 GB allocation is not in it.
FAST_S = 10.0


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("train", overrides=[*TINY, f"output_dir={tmp_path_factory.mktemp('bounds') / 'run'}"])
    return train(cfg).run_dir


def _cli(cwd: Path, *args: str) -> tuple[subprocess.CompletedProcess, float]:
    began = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "risk_control", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=120)
    return proc, time.perf_counter() - began


def _one_line(code, stderr: str) -> str:
    lines = stderr.strip().splitlines()
    assert code == 1 and len(lines) == 1 and "Traceback" not in stderr, stderr
    return lines[0]


def _planted(run: Path, to: Path, group: str, key: str, value) -> Path:
    """A copy of the run's checkpoint (a valid digest) whose saved config has ``group.key=value``."""
    record = load_checkpoint(run)
    record.pop("path")
    config = yaml.safe_load(record["config"])  # the saved config is YAML text
    config[group][key] = value
    record["config"] = yaml.safe_dump(config)
    save_checkpoint(to / "checkpoints" / "final.pt", record)
    return to


def test_bad_sizes_are_one_line_before_any_work(tmp_path, run):
    horizon, eta = _planted(run, tmp_path / "h", "system", "horizon", 1e308), \
        _planted(run, tmp_path / "e", "algorithm", "eta", 1e308)
    cases = {  # arguments -> what the line must name
        ("train", "policy=mlp", "policy.hidden=1000000000"): ("policy.hidden=1000000000", "parameters"),
        ("train", "policy=time_varying", "policy.segments=1000000000"): ("policy.segments=1000000000", "parameters"),
        ("train", "policy=mlp", "policy.depth=1000000"): ("policy.depth=1000000", "per-step work"),
        ("train", "system.horizon=1e308"): ("system.horizon=1e+308", "(0, 1e+06]"),
        ("train", "algorithm.eta=1e308"): ("algorithm.eta=1e+308", "[0, 1e+30]"),
        ("train", "optimizer=sgd", "optimizer.lr=1e308"): ("optimizer.lr=1e+308", "[0, 1e+30]"),
        ("evaluate", f"checkpoint={run}", "n_trajectories=1000000000", *TINY_EVAL, f"output_dir={tmp_path / 'ev'}"):
            ("n_trajectories=1000000000", "figure"),
        ("train", f"resume={horizon}"): ("system.horizon=1e+308", "(0, 1e+06]"),
        ("train", f"resume={eta}"): ("algorithm.eta=1e+308", "[0, 1e+30]"),
    }
    results = run_cases([{"id": str(i), "args": list(args)} for i, args in enumerate(cases)], tmp_path)
    for i, args in enumerate(cases):
        result = results[str(i)]
        line = _one_line(result["code"], result["stderr"])
        assert all(word in line for word in cases[args]), (args, line)
        if args[0] == "train" and not args[1].startswith("resume="):
            assert "needs about" in line or "must be" in line, line
            assert "more than the" in line or "must be" in line, line  # the estimate and the limit
        assert result["wall_s"] < FAST_S, (args, result["wall_s"])
    assert not list(tmp_path.rglob("tb")), list(tmp_path.rglob("tb"))  # nothing was started
    assert not (tmp_path / "ev" / "results.json").exists()


def _wait_for(path: Path, proc: subprocess.Popen, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not path.exists():
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "the first resume never took the lock"
        time.sleep(0.1)


def test_a_second_resume_of_a_running_run_is_one_line(tmp_path, run):
    lock = run / LOCK_NAME
    first = subprocess.Popen([sys.executable, "-m", "risk_control", "train", f"resume={run}",
                              "algorithm.iterations=1000000"], cwd=tmp_path, stdout=subprocess.DEVNULL,
                             stderr=subprocess.PIPE, text=True)
    try:
        _wait_for(lock, first)
        second, wall = _cli(tmp_path, "train", f"resume={run}", "algorithm.iterations=3")
        line = _one_line(second.returncode, second.stderr)
        assert str(run) in line and "in use by another training process" in line and f"pid {first.pid}" in line, line
        assert first.poll() is None  # the first was still training when the second was refused
    finally:
        first.send_signal(signal.SIGKILL)  # a crash: the lock file stays, its flock goes with the process
        first.communicate(timeout=60)
    assert lock.exists()
    proc, _ = _cli(tmp_path, "train", f"resume={run}", "algorithm.iterations=3")
    assert proc.returncode == 0, proc.stderr
    assert not lock.exists()  # a run that ends normally removes it
    assert load_checkpoint(run)["iteration"] == 3
