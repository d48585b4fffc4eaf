"""Tests of scripts/evaluate.py: policies rebuilt from checkpoints alone, fresh paths with the
default seed, results.json / results.md / figures, several checkpoints in one table, and
the one-line refusals (missing checkpoint, wrong system, the training seed).

The checkpoints come from tiny in-process training runs (steps=20, N=64, 2 iterations).
"""
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from risk_control.cli import evaluate as evaluation_run
from risk_control.errors import CheckpointError
from risk_control.io.checkpoint import load_checkpoint
from risk_control.errors import ConfigError
from risk_control.config.builders import build_system
from risk_control.training.loop import train
from risk_control.policy import Policy
from risk_control.simulation import NoiseSource, simulate

ROOT = Path(__file__).resolve().parents[1]
CONF, SCRIPT = ROOT / "conf", ROOT / "scripts" / "evaluate.py"
TINY_TRAIN = ["system.steps=20", "scenarios.n_paths=64", "algorithm.iterations=2", "logging.figure_every=null",
              "logging.progress=false", "reference.iterations=30", "scenarios.device=cpu"]
# 400 fresh paths: enough for the ρ interval's 20 sections; 200 per inflation level.
TINY_EVAL = ["n_paths=400", "inflation_n_paths=200", "inflations=[0,0.1,0.2]", "n_trajectories=10",
             "progress=false", "device=cpu"]
SEED_OFFSET = 1_000_003  # the documented default: evaluation seed = training seed + 1_000_003


def _compose(name, overrides):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose(name, overrides=overrides)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Two trained runs: CVaR_0.05 and the expectation."""
    out = {}
    for risk in ("cvar", "expectation"):
        run_dir = tmp_path_factory.mktemp(risk)
        out[risk] = train(_compose("train", [*TINY_TRAIN, f"risk={risk}", f"output_dir={run_dir}"])).run_dir
    return out


def _run(cwd, *args):
    proc = subprocess.run([sys.executable, str(SCRIPT), *TINY_EVAL, *args], cwd=cwd, capture_output=True,
                          text=True, timeout=120)
    return proc


def test_two_checkpoints_give_one_table_and_all_files(tmp_path, runs):
    """checkpoints=[a,b] labels=[...]: exit 0; results.json, results.md (one column per label, the
    inflation table), cost_density.png and one trajectory figure per checkpoint under outputs/evaluate/."""
    proc = _run(tmp_path, f"checkpoints=[{runs['cvar']},{runs['expectation']}]", "labels=[tail,neutral]")
    assert proc.returncode == 0, proc.stderr
    (out,) = tmp_path.glob("outputs/evaluate/*")
    names = {p.name for p in out.iterdir()}
    assert {"results.json", "results.md", "cost_density.png", "trajectories_tail.png",
            "trajectories_neutral.png"} <= names
    markdown = (out / "results.md").read_text()
    assert "|  | tail | neutral |" in markdown and "| obstacles | tail | neutral |" in markdown
    assert markdown in proc.stdout  # the same table is printed
    results = json.loads((out / "results.json").read_text())["results"]
    assert list(results) == ["tail", "neutral"]
    assert results["tail"]["evaluation"]["risk_name"] == "CVaR(alpha=0.05)"
    assert results["neutral"]["evaluation"]["risk_name"] == "Expectation()"


def test_result_matches_an_independent_rollout_on_the_default_seed(tmp_path, runs):
    """The collision count and mean cost equal a direct simulation of the checkpoint's weights on
    paths 0..n-1 of seed = training seed + 1_000_003: the policy is rebuilt from the file alone."""
    cfg = _compose("evaluate", [*TINY_EVAL, f"checkpoint={runs['cvar']}", f"output_dir={tmp_path}"])
    payload = evaluation_run.evaluate(cfg)
    (entry,) = payload["results"].values()
    record = load_checkpoint(runs["cvar"])
    assert entry["evaluation"]["seed"] == entry["training_seed"] + SEED_OFFSET == SEED_OFFSET
    system = build_system(_compose("train", TINY_TRAIN).system, dtype=torch.float32)
    state = record["policy"]
    policy = Policy(state["feedforward"], state["reference"], system.horizon, gain=state["feedback.gain"])
    noise = NoiseSource.for_system(system, SEED_OFFSET).increments(0, 400, dtype=torch.float32)
    with torch.no_grad():
        rollout = simulate(system, policy, noise)
    assert entry["evaluation"]["collisions"] == int(rollout.collided.sum())
    assert entry["evaluation"]["mean_cost"]["estimate"] == pytest.approx(float(rollout.costs.double().mean()),
                                                                         rel=1e-5)  # float32 sums
    counts = [r["collisions"] for r in entry["inflation"]]
    assert [r["inflation"] for r in entry["inflation"]] == [0.0, 0.1, 0.2]
    assert counts == sorted(counts)  # bigger discs contain smaller ones, same paths: never fewer hits
    assert (tmp_path / "results.json").is_file()


def test_inflations_empty_skips_the_sweep(tmp_path, runs):
    """inflations=[] evaluates once, with no inflation rows and no inflation table."""
    cfg = _compose("evaluate", [*TINY_EVAL, "inflations=[]", "n_trajectories=0", f"checkpoint={runs['expectation']}",
                                f"output_dir={tmp_path}"])
    (entry,) = evaluation_run.evaluate(cfg)["results"].values()
    assert entry["inflation"] == []
    assert "obstacles grow" not in (tmp_path / "results.md").read_text()
    assert not list(tmp_path.glob("trajectories_*.png"))


def test_a_requirement_is_certified_in_results_json_and_md(tmp_path, runs, capsys):
    """requirement=ε: each policy's results.json entry holds its collisions, rate, exact one-sided
    95 % upper bound and verdict (met exactly when the bound is <= ε), results.md has the section
    and stderr one line per policy; ε outside (0, 1) is refused in one line before any simulation."""
    from risk_control.evaluation import collision_upper_bound
    from risk_control.config.compose import validate_evaluation

    cfg = _compose("evaluate", [*TINY_EVAL, "inflations=[]", "n_trajectories=0", "requirement=0.9",
                                f"checkpoints=[{runs['cvar']},{runs['expectation']}]", "labels=[tail,neutral]",
                                f"output_dir={tmp_path}"])
    results = evaluation_run.evaluate(cfg)["results"]
    for label, entry in results.items():
        hits, n = entry["evaluation"]["collisions"], entry["evaluation"]["n_paths"]
        certificate = entry["requirement"]
        assert certificate["upper_bound"] == collision_upper_bound(hits, n) and certificate["probability"] == 0.9
        assert certificate["met"] == (certificate["upper_bound"] <= 0.9) and certificate["rate"] == hits / n
        closest = entry["evaluation"]["closest"]  # on by default in the command: the approach's lower tail
        assert list(closest) == ["min", "q0.01%", "q0.1%", "q1%", "q5%", "q50%"]
        assert (closest["min"] >= 1.0 or hits > 0) and sorted(closest.values()) == list(closest.values())
    assert json.loads((tmp_path / "results.json").read_text())["results"]["tail"]["requirement"] == \
        results["tail"]["requirement"]
    assert "## Requirement: P(collision) <= 0.9" in (tmp_path / "results.md").read_text()
    lines = [line for line in capsys.readouterr().err.splitlines() if "requirement P(collision) <= 0.9" in line]
    assert [line.split(":")[0] for line in lines] == ["tail", "neutral"]
    for bad in ("0", "1", "-0.5", "1e-30x"):
        with pytest.raises(ConfigError, match="requirement="):
            validate_evaluation(_compose("evaluate", [*TINY_EVAL, f"checkpoint={runs['cvar']}", f"requirement={bad}"]))


def test_system_mismatch_exits_1_with_one_line(tmp_path, runs):
    """system=astrobee with a unicycle checkpoint: exit 1, one line naming both systems, no traceback."""
    proc = _run(tmp_path, f"checkpoint={runs['cvar']}", "system=astrobee")
    err = proc.stderr.strip()
    assert proc.returncode == 1 and len(err.splitlines()) == 1, err
    assert err.startswith("error: system=astrobee does not match") and "'unicycle'" in err


def test_missing_checkpoint_exits_1_naming_the_file(tmp_path):
    """A path that does not exist: exit 1, one line that names it."""
    proc = _run(tmp_path, "checkpoint=no/such/run")
    assert proc.returncode == 1 and proc.stderr.strip() == "error: checkpoint no/such/run: no such file or directory"


def test_refusals_before_any_simulation(tmp_path, runs):
    """The training seed itself, an unreadable file and a matching system check, called in-process."""
    base = [*TINY_EVAL, f"output_dir={tmp_path}"]
    with pytest.raises(ConfigError, match="seed=0 is the training seed"):
        evaluation_run.evaluate(_compose("evaluate", [*base, f"checkpoint={runs['cvar']}", "seed=0"]))
    (tmp_path / "junk.pt").write_bytes(b"\x00" * 64)
    with pytest.raises(CheckpointError, match="junk.pt"):
        evaluation_run.evaluate(_compose("evaluate", [*base, f"checkpoint={tmp_path / 'junk.pt'}"]))
    assert not (tmp_path / "results.json").exists()
    payload = evaluation_run.evaluate(_compose("evaluate", [*base, f"checkpoint={runs['cvar']}", "system=unicycle",
                                                    "inflations=[]", "seed=7"]))
    assert next(iter(payload["results"].values()))["evaluation"]["seed"] == 7


def test_a_sweep_folder_stands_for_its_runs_in_job_order(tmp_path, runs):
    """checkpoint=<a -m sweep folder> evaluates every job (<n>_<choices>/checkpoints/) in one table,
    job 10 after job 9; a folder with no run in it is refused in one line."""
    import shutil
    sweep = tmp_path / "sweep"
    for job, risk in (("10_unicycle_cvar", "cvar"), ("9_unicycle_expectation", "expectation")):
        shutil.copytree(runs[risk], sweep / job)
    (sweep / "multirun.yaml").write_text("hydra: {}\n")
    from risk_control.config.compose import checkpoint_paths
    assert checkpoint_paths(_compose("evaluate", [f"checkpoint={sweep}"])) == [
        str(sweep / "9_unicycle_expectation"), str(sweep / "10_unicycle_cvar")]
    proc = _run(tmp_path, f"checkpoint={sweep}", "inflations=[]")
    assert proc.returncode == 0, proc.stderr
    (out,) = tmp_path.glob("outputs/evaluate/*")
    results = json.loads((out / "results.json").read_text())["results"]
    assert [r["evaluation"]["risk_name"] for r in results.values()] == ["Expectation()", "CVaR(alpha=0.05)"]
    empty = tmp_path / "empty"
    empty.mkdir()
    proc = _run(tmp_path, f"checkpoint={empty}")
    assert proc.returncode == 1 and len(proc.stderr.strip().splitlines()) == 1
    assert "without checkpoints/final.pt" in proc.stderr


FORMAT2_FILE = ROOT / "tests" / "data" / "format2_8fb4b20_unicycle.pt"


def test_a_format_2_checkpoint_written_by_8fb4b20_still_loads_and_evaluates(tmp_path):
    """tests/data holds a checkpoint that commit 8fb4b20 (the flat layout, before the layer
    subpackages) wrote: ``python scripts/train.py algorithm.iterations=3 scenarios.n_paths=64
    system.steps=20``. It loads, names the same classes, and evaluates; the collision count and
    mean cost equal a direct simulation of its stored weights on the same fresh paths. Loading reads
    it in format 3's terms: its top-level ``gain`` is the linear feedback's, and its config (which
    predates the policy group) gains the linear policy node."""
    record = load_checkpoint(FORMAT2_FILE)
    assert record["format_version"] == 2 and record["kind"] == "risk_control.checkpoint"
    saved = OmegaConf.create(record["config"])  # the run's config, as YAML text
    assert saved.system._target_ == "risk_control.systems.Unicycle" and saved.risk._target_ == "risk_control.risk.CVaR"
    assert saved.policy._target_ == "risk_control.feedback.LinearFeedback"
    assert "gain" not in record["policy"] and record["policy"]["feedback.gain"].shape == (1, 3)
    cfg = _compose("evaluate", [*TINY_EVAL, f"checkpoint={FORMAT2_FILE}", f"output_dir={tmp_path}"])
    (entry,) = evaluation_run.evaluate(cfg)["results"].values()
    system = build_system(_compose("train", ["system.steps=20"]).system, dtype=torch.float32)
    state = record["policy"]
    policy = Policy(state["feedforward"], state["reference"], system.horizon, gain=state["feedback.gain"])
    noise = NoiseSource.for_system(system, SEED_OFFSET).increments(0, 400, dtype=torch.float32)
    with torch.no_grad():
        rollout = simulate(system, policy, noise)
    assert entry["evaluation"]["n_paths"] == 400
    assert entry["evaluation"]["collisions"] == int(rollout.collided.sum())
    assert entry["evaluation"]["mean_cost"]["estimate"] == pytest.approx(float(rollout.costs.double().mean()),
                                                                         rel=1e-5)
    assert (tmp_path / "results.json").is_file()
