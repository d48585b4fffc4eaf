"""Nothing is lost silently (issue 28): evaluate keeps every checkpoint's result apart, export
writes a finite controller whole or not at all, and a bad reference-cache entry is solved again.

* Two sweeps whose jobs share a name (``0_unicycle_cvar0.05``) give two columns and two
  entries in results.json, each named after its sweep; a checkpoint named twice is one line.
* Export refuses a NaN or inf policy in one line naming the file and the key; under
  ``ulimit -f`` (or a full disk) it is one line and the previous files stay as they were; an
  existing export folder is replaced whole, with a line saying so, and a folder holding other
  files is refused; an MLP run with the default formats is one line and leaves no folder.
* A NaN reference in the cache is solved again, replaced and the run trains.

The checkpoints come from tiny in-process runs (20 steps, 32 paths, 2 iterations).
"""
from __future__ import annotations

import json
import resource
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

from risk_control.cli import evaluate as evaluation_run
from risk_control.io import export as export_module
from risk_control.config.builders import checkpoint_parts
from risk_control.errors import CheckpointError, WriteError
from risk_control.io.checkpoint import load_checkpoint, save_checkpoint
from risk_control.config.compose import CONF_DIR
from risk_control.errors import ConfigError
from risk_control.io.reference_cache import CACHE_ENV
from risk_control.training.loop import train
from risk_control.cli.commands import export as export_command

TINY = ["system.steps=20", "scenarios.n_paths=32", "algorithm.iterations=2", "logging.figure_every=null",
        "logging.checkpoint_every=0", "logging.n_trajectories=0", "logging.progress=false", "reference.iterations=20",
        "scenarios.device=cpu"]
TINY_EVAL = ["n_paths=40", "inflation_n_paths=20", "inflations=[]", "n_trajectories=0", "progress=false", "device=cpu"]


def _compose(name: str, overrides: list[str]):
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose(name, overrides=overrides)


def _train(run_dir: Path, *extra: str) -> Path:
    return train(_compose("train", [*TINY, f"output_dir={run_dir}", *extra])).run_dir


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    return _train(tmp_path_factory.mktemp("linear") / "run")


def _cli(cwd: Path, *args: str, limit_bytes: int | None = None) -> subprocess.CompletedProcess:
    def limit():  # ulimit -f: a write past it fails with EFBIG (Python ignores SIGXFSZ)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, limit_bytes))
    return subprocess.run([sys.executable, "-m", "risk_control", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=120, preexec_fn=limit if limit_bytes is not None else None)


def _one_line(proc: subprocess.CompletedProcess) -> str:
    """The refusal: exit 1, one line on stderr, no traceback."""
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 1 and len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    return lines[0]


def _tampered(run: Path, to: Path, key: str, value: float) -> Path:
    """A copy of the run's checkpoint (a valid digest: written by save_checkpoint) whose policy
    tensor ``key`` is filled with ``value`` at its first entry."""
    record = load_checkpoint(run)
    record.pop("path")
    tensor = record["policy"][key].clone()
    tensor.view(-1)[0] = value
    record["policy"][key] = tensor
    save_checkpoint(to, record)
    return to


# ----------------------------------------------------------------- evaluate
def test_two_sweeps_with_the_same_job_names_keep_both_results(tmp_path, run):
    """sweepA/0_unicycle_cvar0.05 and sweepB/0_unicycle_cvar0.05: two entries, each naming its
    sweep and its own checkpoint (before, sweepB's hid sweepA's and the exit was 0)."""
    job = "0_unicycle_cvar0.05"
    for sweep in ("sweepA", "sweepB"):
        shutil.copytree(run, tmp_path / sweep / job)
        (tmp_path / sweep / "multirun.yaml").write_text("hydra: {}\n")
    cfg = _compose("evaluate", [*TINY_EVAL, f"checkpoints=[{tmp_path / 'sweepA'},{tmp_path / 'sweepB'}]",
                                f"output_dir={tmp_path / 'out'}"])
    evaluation_run.evaluate(cfg)
    results = json.loads((tmp_path / "out" / "results.json").read_text())["results"]
    assert list(results) == [f"CVaR(alpha=0.05) [sweepA/{job}]", f"CVaR(alpha=0.05) [sweepB/{job}]"]
    assert [Path(r["checkpoint"]).parents[2].name for r in results.values()] == ["sweepA", "sweepB"]
    table = (tmp_path / "out" / "results.md").read_text()
    assert f"sweepA/{job}" in table and f"sweepB/{job}" in table


def test_two_files_of_one_run_get_their_file_names(tmp_path, run):
    shutil.copy(run / "checkpoints" / "final.pt", run / "checkpoints" / "last.pt")
    try:
        labels = [label for label, _ in evaluation_run._load(_compose("evaluate", [
            *TINY_EVAL, f"checkpoints=[{run / 'checkpoints' / 'final.pt'},{run / 'checkpoints' / 'last.pt'}]"]))]
    finally:
        (run / "checkpoints" / "last.pt").unlink()
    assert labels == [f"CVaR(alpha=0.05) [{run.name}/final.pt]", f"CVaR(alpha=0.05) [{run.name}/last.pt]"]


def test_a_checkpoint_named_twice_is_one_line(tmp_path, run):
    """The same run twice, and a run and its own file: exit 1 before any simulation, one line."""
    line = _one_line(_cli(tmp_path, "evaluate", *TINY_EVAL, f"checkpoints=[{run},{run / 'checkpoints' / 'final.pt'}]"))
    assert "the same checkpoint" in line and "entries 1 and 2" in line and str(run) in line
    with pytest.raises(ConfigError, match="is the same checkpoint"):
        evaluation_run.evaluate(_compose("evaluate", [*TINY_EVAL, f"checkpoints=[{run},{run}]",
                                                      f"output_dir={tmp_path / 'out'}"]))
    assert not (tmp_path / "out" / "results.json").exists()


# ----------------------------------------------------------------- export
@pytest.mark.parametrize("key, value", [("feedback.gain", float("nan")), ("feedback.gain", float("inf")),
                                        ("feedforward", float("nan"))])
def test_export_refuses_a_non_finite_policy_naming_the_file_and_the_key(tmp_path, run, key, value):
    bad = _tampered(run, tmp_path / "bad.pt", key, value)
    with pytest.raises(CheckpointError, match=rf"{bad}: policy\.{key} holds NaN or inf"):
        export_command(_compose("export", [f"checkpoint={bad}", f"output_dir={tmp_path / 'out'}"]))
    assert not (tmp_path / "out").exists()
    policy = checkpoint_parts(load_checkpoint(run)).policy  # the API too, by key
    with torch.no_grad():
        policy.state_dict()[key].view(-1)[0] = value
    with pytest.raises(ValueError, match=rf"policy\.{key} holds NaN or inf"):
        export_module.export_policy(policy, tmp_path / "api")
    assert not (tmp_path / "api").exists()


def test_export_of_a_nan_policy_through_the_cli_is_one_line(tmp_path, run):
    bad = _tampered(run, tmp_path / "bad.pt", "feedback.gain", float("nan"))
    line = _one_line(_cli(tmp_path, "export", f"checkpoint={bad}", "formats=[npz]"))
    assert line == f"error: checkpoint {bad}: policy.feedback.gain holds NaN or inf; export writes only a finite policy"
    assert not (tmp_path / "export").exists()


def _contents(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def _no_temporaries(parent: Path) -> None:
    assert not [p.name for p in parent.iterdir() if p.name.startswith(".")], list(parent.iterdir())


def test_export_under_a_file_size_limit_is_one_line_and_keeps_the_previous_files(tmp_path, run):
    """ulimit -f (before: chained tracebacks, then a C++ abort, exit 134)."""
    out = tmp_path / "out"
    export_command(_compose("export", [f"checkpoint={run}", f"output_dir={out}"]))
    before = _contents(out)
    assert set(before) == {"policy.pt2", "policy.npz"}
    line = _one_line(_cli(tmp_path, "export", f"checkpoint={run}", f"output_dir={out}", limit_bytes=4096))
    assert "could not be written" in line and "policy.pt2" in line and "unchanged" in line
    assert _contents(out) == before
    _no_temporaries(tmp_path)


def test_export_on_a_full_disk_keeps_the_previous_export(tmp_path, run, monkeypatch):
    """The second file's write fails (ENOSPC): the first file is not in place either."""
    policy = checkpoint_parts(load_checkpoint(run)).policy
    out = tmp_path / "out"
    export_module.export_policy(policy, out, ["npz"])
    before = _contents(out)
    real, calls = open, []

    def full(path, mode="r", *args, **kwargs):
        if "x" in mode:
            calls.append(path)
            if len(calls) == 2:
                raise OSError(28, "No space left on device")
        return real(path, mode, *args, **kwargs)

    monkeypatch.setattr(export_module, "open", full, raising=False)
    with pytest.raises(WriteError, match="policy.npz: could not be written .*No space left on device"):
        export_module.export_policy(policy, out)
    assert len(calls) == 2 and _contents(out) == before
    _no_temporaries(tmp_path)


def test_an_existing_export_is_replaced_whole_and_says_so(tmp_path, run):
    policy = checkpoint_parts(load_checkpoint(run)).policy
    out, lines = tmp_path / "out", []
    export_module.export_policy(policy, out, say=lines.append)
    assert lines == [] and set(_contents(out)) == {"policy.pt2", "policy.npz"}
    export_module.export_policy(policy, out, ["npz"], say=lines.append)
    assert set(_contents(out)) == {"policy.npz"}  # the old policy.pt2 went with the old folder
    assert len(lines) == 1 and "replaced the previous export" in lines[0] and str(out) in lines[0]
    _no_temporaries(tmp_path)
    (out / "notes.txt").write_text("mine")
    with pytest.raises(WriteError, match="holds notes.txt besides an export"):
        export_module.export_policy(policy, out)
    assert (out / "notes.txt").read_text() == "mine" and set(_contents(out)) == {"notes.txt", "policy.npz"}


def test_an_mlp_run_with_the_default_formats_is_one_line_and_leaves_no_folder(tmp_path):
    run = _train(tmp_path / "mlp", "policy=mlp", "algorithm.iterations=1")
    line = _one_line(_cli(tmp_path, "export", f"checkpoint={run}"))
    assert "not linear in the state" in line and "formats=[pt2]" in line
    assert not (run / "export").exists()
    (written,) = export_command(_compose("export", [f"checkpoint={run}", "formats=[pt2]"]))
    assert written == run / "export" / "policy.pt2" and written.is_file()


# ----------------------------------------------------------------- the reference cache
def test_a_nan_reference_in_the_cache_is_solved_again_and_the_run_trains(tmp_path, monkeypatch, capsys):
    """Before, the NaN solve was reused forever and every run failed as 'diverged'."""
    monkeypatch.setenv(CACHE_ENV, str(tmp_path / "cache"))
    _train(tmp_path / "a")
    (path,) = (tmp_path / "cache" / "reference").glob("*.pt")
    record = torch.load(path, weights_only=True)
    good = record["feedforward"].clone()
    record["feedforward"] = torch.full_like(good, float("nan"))
    torch.save(record, path)
    capsys.readouterr()
    run = _train(tmp_path / "b", "logging.progress=true")  # the cache's notes on stderr
    said = capsys.readouterr().err
    assert "is unusable (feedforward holds NaN or inf); solving again" in said and "cached as" in said
    assert torch.equal(load_checkpoint(run)["reference"]["feedforward"], good)
    assert torch.equal(torch.load(path, weights_only=True)["feedforward"], good)
