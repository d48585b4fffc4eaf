"""scripts/reproduce.py end to end at a tiny size (conf/reproduce/test.yaml), its resume, and the
report's checks and timings on numbers whose answers are known."""
from __future__ import annotations

import csv
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import matplotlib.image
import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from risk_control.io.checkpoint import load_checkpoint
from risk_control.errors import ConfigError
from risk_control.config.builders import checkpoint_parts
from risk_control.evaluation import EvaluationResult, Interval, collision_interval
from risk_control.study.claims import checks, seed_checks
from risk_control.study.feedback_comparison import FEEDBACK_HEADING
from risk_control.study.outcome import SystemOutcome
from risk_control.study.results_page import environment
from risk_control.study.tables import settling
from risk_control.study.reproduce import _validate
from risk_control.study.stages import gamma_values, key_of
import study_stage
from bitwise_arrays import signature

ROOT = Path(__file__).resolve().parents[1]
SYSTEMS = ("unicycle", "astrobee")
SEEDS = (11, 12)  # conf/reproduce/test.yaml's training_seeds
FIGURES = [f"fig{i}_{kind}_{s}.png" for s in SYSTEMS
           for i, kind in ((1, "gradient_norm"), (2, "trajectories"), (3, "cost_density"), (4, "cost_tail"),
                           (5, "policy"))]
FEEDBACK_SECTION = f"{FEEDBACK_HEADING}\n\nwritten by scripts/compare_feedback.py --publish\n\n### a table\n\n| a |"
TIMEOUT = 600  # generous: on a loaded machine the tiny study runs many times slower than alone


def _run(*overrides: str, preset: str = "test") -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    return subprocess.run([sys.executable, str(ROOT / "scripts" / "reproduce.py"), f"reproduce={preset}", *overrides],
                          cwd=ROOT, capture_output=True, text=True, timeout=TIMEOUT, env=env)


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    """One tiny study, published to a temporary docs folder."""
    base = tmp_path_factory.mktemp("reproduce")
    run_dir, docs = base / "run", base / "docs"
    docs.mkdir()  # an earlier publication: a stale study, and the section the feedback comparison owns
    (docs / "results.md").write_text(f"# an old study\n\n## Checks\n\nstale\n\n{FEEDBACK_SECTION}\n")
    proc = _run(f"hydra.run.dir={run_dir}", "publish=true", f"docs_dir={docs}", "jobs=1")
    assert proc.returncode == 0, proc.stderr[-3000:]
    return run_dir, docs, proc


def test_every_output_file_exists_and_parses(study):
    """Tables as markdown, CSV and JSON (the same rows), checks.json, six PNG figures that decode,
    config.yaml, and results.md naming the machine, versions, command and every figure."""
    run_dir, _, _ = study
    config = OmegaConf.load(run_dir / "config.yaml")
    assert config.size == "test"
    for name in ("table1", "table2", "baselines"):
        md = (run_dir / "tables" / f"{name}.md").read_text()
        assert md.count("|---") >= 1
        rows = json.loads((run_dir / "tables" / f"{name}.json").read_text())
        with open(run_dir / "tables" / f"{name}.csv", newline="") as handle:
            csv_rows = list(csv.DictReader(handle))
        assert len(rows) == len(csv_rows) > 0
        assert [r["policy"] for r in rows] == [r["policy"] for r in csv_rows]
    table1 = json.loads((run_dir / "tables" / "table1.json").read_text())
    assert len(table1) == 2 * 4 * len(SEEDS)  # two systems x (open loop + three α) x seeds
    assert sorted({r["seed"] for r in table1}) == list(SEEDS)
    table2 = json.loads((run_dir / "tables" / "table2.json").read_text())
    assert len(table2) == 2 * 3 * 2 * 2 * len(SEEDS)  # systems x α x (fixed, retrained) x 2 inflations x seeds
    baselines = json.loads((run_dir / "tables" / "baselines.json").read_text())
    assert len(baselines) == 2 * 5 * len(SEEDS)  # open loop, α = 1, GDA, RU, exact max per system and seed
    assert "±" in (run_dir / "tables" / "table1.md").read_text()  # cells are mean ± sd across seeds
    found = json.loads((run_dir / "checks.json").read_text())
    assert len(found) == 2 * 7 and all(isinstance(c["passed"], bool) for c in found)
    for name in FIGURES:
        image = matplotlib.image.imread(run_dir / "figures" / name)
        assert image.ndim == 3 and min(image.shape[:2]) > 50
    md = (run_dir / "results.md").read_text()
    for text in ("machine:", "cores", "python", "torch", "risk_control", "git commit",
                 "python scripts/reproduce.py reproduce=test", "## Table 1", "## Table 2", "## Baselines"):
        assert text in md, text
    for c in found:
        assert ("[PASS]" if c["passed"] else "[FAIL]") + f" {c['system']}: {c['name']}" in md
    for name in FIGURES:
        assert f"(figures/{name})" in md


@pytest.mark.slow
def test_the_quick_preset_runs_every_stage_of_the_study(tmp_path):
    """reproduce=quick (the same pipeline as the full study, small): every table row, check and
    figure is there, and results.md names the command; its wall time is in the log's last line."""
    run_dir = tmp_path / "quick"
    proc = _run(f"hydra.run.dir={run_dir}", preset="quick")
    assert proc.returncode == 0, proc.stderr[-3000:]
    config = OmegaConf.load(run_dir / "config.yaml")
    assert config.size == "quick"
    table2 = json.loads((run_dir / "tables" / "table2.json").read_text())
    assert len(table2) == 2 * 3 * 2 * len(config.inflations) * len(config.training_seeds)
    assert len(json.loads((run_dir / "checks.json").read_text())) == 2 * 7
    assert all((run_dir / "figures" / name).is_file() for name in FIGURES)
    assert "python scripts/reproduce.py reproduce=quick" in (run_dir / "results.md").read_text()


def _launch_with_two_workers(run_dir: Path, **popen) -> subprocess.Popen:
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    return subprocess.Popen([sys.executable, str(ROOT / "scripts" / "reproduce.py"), "reproduce=test", "jobs=2",
                             f"hydra.run.dir={run_dir}"], cwd=ROOT, env=env, stdout=subprocess.DEVNULL, **popen)


def _wait_for(proc: subprocess.Popen, pattern: str, run_dir: Path, began: float) -> float:
    """Seconds from ``began`` until a file matching ``pattern`` is in ``run_dir`` (the study's
    startup on this machine, under its present load); fails if the study ends or hangs first."""
    while not list(run_dir.glob(pattern)):
        if proc.poll() is not None:
            err = proc.stderr.read()[-3000:] if proc.stderr else ""
            pytest.fail(f"the study ended (exit {proc.returncode}) before writing {pattern}: {err}")
        assert time.monotonic() - began < TIMEOUT, f"no {pattern} after {TIMEOUT} s"
        time.sleep(0.2)
    return time.monotonic() - began


def _stop_bound(startup_s: float, floor_s: float) -> float:
    """How long a stop may take, from the startup just measured: ``floor_s`` (the promise, on an
    idle machine), or the startup when the machine is so loaded that starting took longer than
    that. Stopping computes nothing new and imports nothing, so under the same load it takes
    less than the start did (a stop takes seconds on an idle machine, a small part of the startup)."""
    return max(floor_s, startup_s)


def _stage_files(run_dir: Path) -> set[Path]:
    return {p for pattern in ("*/reference.pt", "*/evaluations/*.json", "*/seed*/*/*.json")
            for p in run_dir.glob(pattern)}


@pytest.mark.slow   # the default suite stops the study by a signal (the next test), which ends its workers too
@pytest.mark.skipif(not Path("/proc/self/status").is_file(), reason="reads /proc (Linux)")
def test_killing_the_study_leaves_no_worker_behind(tmp_path):
    """A second ``resume=`` of the running study is one line naming the folder. Then SIGKILL the
    command while its two system workers compute: they end soon after (they watch
    their parent) instead of computing on as orphans into the run directory. A worker still
    starting (importing torch under load) notices only once started, so the bound is derived
    from the startup measured here rather than fixed."""
    run_dir = tmp_path / "run"
    began = time.monotonic()
    proc = _launch_with_two_workers(run_dir, stderr=subprocess.DEVNULL)
    try:
        startup = _wait_for(proc, "*/reference.pt", run_dir, began)  # a worker computes
        workers = _spawned_children(proc.pid)
        assert len(workers) == 2, f"the study runs {len(workers)} workers, not 2"
        # one study process per folder: a second resume of it while it runs is refused in one line
        second = _run(f"resume={run_dir}", f"hydra.run.dir={tmp_path / 'second'}")
        lines = [line for line in second.stderr.splitlines() if line.strip()]
        assert second.returncode == 1 and len(lines) == 1, second.stderr[-2000:]
        assert str(run_dir) in lines[0] and "in use by another" in lines[0] and f"pid {proc.pid}" in lines[0], lines
    finally:
        proc.kill()
        proc.wait()
    killed = time.monotonic()
    bound = _stop_bound(2 * startup, 30)
    while any(_alive(pid) for pid in workers) and time.monotonic() - killed < bound:
        time.sleep(0.2)
    assert not [pid for pid in workers if _alive(pid)], f"workers alive {bound:.0f} s after the kill"
    ended = _stage_files(run_dir)
    time.sleep(1)
    assert _stage_files(run_dir) == ended  # nothing writes into the run directory any more


@pytest.mark.skipif(not Path("/proc/self/status").is_file(), reason="reads /proc (Linux)")
@pytest.mark.parametrize("signum, code", [pytest.param(signal.SIGTERM, 143, marks=pytest.mark.slow),
                                          (signal.SIGINT, 130)])
def test_a_signal_stops_the_study_cleanly_and_resume_finishes_it(tmp_path, signum, code):
    """SIGTERM, or SIGINT to a study launched with SIGINT ignored (as a background shell does):
    exit 128 + signal within a minute (the stages in progress abandoned, the workers ended), one
    line saying how many finished stages are kept and one saying to resume; nothing is written
    after the exit, and every kept stage file is whole; the SIGTERM variant (slow) also
    completes the study by resume=true with the finished stages kept (resuming a study is
    the default suite's test_resume_skips_finished_stages_and_refuses_a_changed_config). The bound
    of the stop is derived from the study's startup measured in the same run (_stop_bound)."""
    run_dir = tmp_path / "run"
    began = time.monotonic()
    proc = _launch_with_two_workers(run_dir, stderr=subprocess.PIPE, text=True,
                                    preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    try:
        startup = _wait_for(proc, "*/seed*/trainings/*.json", run_dir, began)
        workers = _spawned_children(proc.pid)
        assert workers, "the study did not start its workers"
        signalled = time.monotonic()
        proc.send_signal(signum)
        _, err = proc.communicate(timeout=TIMEOUT)  # a guard against a hang; the bound is below
    finally:
        proc.kill()
    stop_s, bound = time.monotonic() - signalled, _stop_bound(startup, 60)
    assert proc.returncode == code, (proc.returncode, err[-2000:])
    assert stop_s < bound, f"stopped {stop_s:.1f} s after the signal (bound {bound:.0f} s): {err[-2000:]}"
    assert "interrupted: the finished stages are on disk; go on with resume=true" in err.strip().splitlines()
    assert re.search(rf"stopped: \d+ finished stages kept in {re.escape(str(run_dir))}", err), err[-2000:]
    while any(_alive(pid) for pid in workers) and time.monotonic() - signalled < bound:
        time.sleep(0.2)
    assert not [pid for pid in workers if _alive(pid)]
    kept = _stage_files(run_dir)
    assert any("trainings" in p.parts for p in kept)
    time.sleep(1)
    assert _stage_files(run_dir) == kept  # nothing writes into the run directory any more
    for path in kept:  # every kept stage is whole (a stage file is written atomically)
        if path.suffix == ".json":
            json.loads(path.read_text())
    if signum == signal.SIGTERM:  # the slow variant also finishes the study from what was kept
        done = _run(f"resume={run_dir}", f"hydra.run.dir={tmp_path / 'unused'}", "jobs=2")  # as launched
        assert done.returncode == 0, done.stderr[-3000:]
        assert kept <= _stage_files(run_dir)
        assert (run_dir / "results.md").is_file()


def _spawned_children(parent: int) -> list[int]:
    """PIDs of ``parent``'s multiprocessing spawn workers (Linux /proc)."""
    found = []
    for status in Path("/proc").glob("[0-9]*/status"):
        try:
            fields = dict(line.split(":\t", 1) for line in status.read_text().splitlines() if ":\t" in line)
            cmdline = (status.parent / "cmdline").read_bytes()
        except OSError:
            continue
        if int(fields.get("PPid", "0")) == parent and b"spawn_main" in cmdline:
            found.append(int(status.parent.name))
    return found


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False
    return "State:\tZ" not in state


def test_table_numbers_are_the_stage_files_numbers(study):
    """Each Table 1 row is the collision rate stored in that policy's evaluation file at its seed."""
    run_dir, _, _ = study
    for row in json.loads((run_dir / "tables" / "table1.json").read_text()):
        folder = run_dir / row["system"] / ("" if row["key"] == "open_loop" else f"seed{row['seed']}")
        stored = json.loads((folder / "evaluations" / f"{row['key']}.json").read_text())
        assert row["collisions"] == stored["collisions"]
        assert row["collision_pct"] == pytest.approx(100 * stored["collision_rate"]["estimate"], rel=1e-12)


def test_one_stage_reproduces_its_stored_result(study):
    """Astrobee's α = 0.05 stage at seed 12 (tests/study_stage.py) equals the one stored in
    tests/data/study_stage.json: bit for bit (its training history and its fresh-path counts) on
    a machine of the stored signature; on another, each fresh-path estimate lies inside the
    stored 95 % interval and the stored one inside this run's."""
    run_dir, _, _ = study
    mine, stored = study_stage.record(run_dir), study_stage.stored()
    assert mine["stage"] == stored["stage"] and mine["evaluation"]["n_paths"] == stored["evaluation"]["n_paths"]
    if stored["signature"] == signature():
        assert mine == {k: v for k, v in stored.items() if k != "signature"}
        return
    for key in study_stage.ESTIMATES:
        a, b = mine["evaluation"][key], stored["evaluation"][key]
        assert a["low"] <= b["estimate"] <= a["high"] and b["low"] <= a["estimate"] <= b["high"], (key, a, b)


def test_publish_copies_results_and_figures(study):
    """publish=true puts the same results.md, tables and figures under docs_dir; the published
    results.md replaces the old study's sections and keeps the feedback comparison's, at its end."""
    run_dir, docs, _ = study
    published, own = (docs / "results.md").read_text(), (run_dir / "results.md").read_text()
    assert "stale" not in published and published == own.rstrip() + "\n\n" + FEEDBACK_SECTION + "\n"
    for table in (run_dir / "tables").iterdir():
        assert (docs / "tables" / table.name).read_bytes() == table.read_bytes()
    for name in FIGURES:
        assert (docs / "figures" / name).read_bytes() == (run_dir / "figures" / name).read_bytes()


def test_policies_are_checkpoints_that_rebuild_for_evaluation(study):
    """Every trained policy, at every seed, is a training run of the trainer: a verified
    checkpoint whose config rebuilds its system and policy (so scripts/evaluate.py reads it),
    trained on that seed's scenarios, with at most the iterations its preset asks."""
    run_dir, _, _ = study
    for seed in SEEDS:
        files = sorted((run_dir / "unicycle" / f"seed{seed}" / "runs").glob("*/checkpoints/final.pt"))
        gammas = 2 if seed == SEEDS[0] else 0  # the γ > 0 runs train at the first seed (gamma_seeds: 1)
        assert len(files) == 3 + gammas + 2 + 3 * 2  # α runs, γ runs, baselines, retrainings (3 α x 2 inflations)
        for file in files:
            record = load_checkpoint(file)
            parts = checkpoint_parts(record)
            assert parts.system.name == "unicycle" and parts.training_seed == seed
            budget = 2 if file.parts[-3].startswith("retrain_") else 6  # the test preset's retrain / train iterations
            assert record["iteration"] == len(record["history"]["grad_norm"]) <= budget
        retrained = load_checkpoint(run_dir / "unicycle" / f"seed{seed}" / "runs" /
                                    key_of("gda", 0.2, inflation=0.1) / "checkpoints" / "final.pt")
        assert checkpoint_parts(retrained).system.obstacles.inflation == pytest.approx(0.1)


def test_the_command_line_trains_exactly_the_studys_policy(study, tmp_path):
    """One trainer: scripts/train.py with the study's overrides for (astrobee, α = 0.05, seed 12)
    writes bitwise the policy, ζ and history of the study's own run."""
    run_dir, _, _ = study
    record = json.loads((run_dir / "astrobee" / "seed12" / "trainings" / "gda_a0.05.json").read_text())
    out = tmp_path / "cli"
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "train.py"), *record["overrides"],
                           f"output_dir={out}", "logging.progress=false", "logging.checkpoint_every=0"],
                          cwd=ROOT, capture_output=True, text=True, timeout=TIMEOUT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    mine = load_checkpoint(out / "checkpoints" / "final.pt")
    theirs = load_checkpoint(run_dir / "astrobee" / "seed12" / "runs" / "gda_a0.05" / "checkpoints" / "final.pt")
    for key in ("feedforward", "feedback.gain"):
        assert torch.equal(mine["policy"][key], theirs["policy"][key]), key
    assert torch.equal(mine["zeta"], theirs["zeta"]) and mine["history"] == theirs["history"]


def test_resume_skips_finished_stages_and_refuses_a_changed_config(study):
    """resume=<run> recomputes nothing (the policy files stay untouched) and rewrites the same
    tables; a resumed run whose config changes a number is refused with one line."""
    run_dir, _, _ = study
    policy = run_dir / "astrobee" / "seed11" / "runs" / "gda_a0.05" / "checkpoints" / "final.pt"
    stamp = policy.stat().st_mtime_ns
    before = (run_dir / "tables" / "table1.json").read_text()
    proc = _run(f"resume={run_dir}", f"hydra.run.dir={run_dir.parent / 'unused'}", "jobs=1")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert policy.stat().st_mtime_ns == stamp
    assert (run_dir / "tables" / "table1.json").read_text() == before
    assert not (run_dir.parent / "unused").exists()  # Hydra's fresh empty directory is removed
    proc = _run(f"resume={run_dir}", "unicycle.n_eval=2001", f"hydra.run.dir={run_dir.parent / 'unused2'}")
    assert proc.returncode == 1
    assert "unicycle.n_eval: 2000 → 2001" in proc.stderr.strip().splitlines()[-1]


# ---------------------------------------------------------------- configuration
def _compose(*overrides: str):
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return compose("reproduce", overrides=["run_dir=/tmp/unused", *overrides])


@pytest.mark.parametrize("override, message", [
    ("alphas=[0.05,0.2,1.0]", "decreasing order"),
    ("alphas=[0.5,0.2]", "must contain 1"),
    ("gamma_alpha=0.1", "gamma_alpha=0.1 must be one of"),
    ("unicycle.gammas=[0,-1]", "unicycle.gammas"),
    ("evaluation.seed=11", "training seed"),  # 11: one of conf/reproduce.yaml's training_seeds
    ("training_seeds=[1,1]", "must be distinct"),
    ("training_seeds=[]", "training_seeds=[] must be a list of at least 1"),
    ("astrobee.n_eval=5", "astrobee.n_eval=5"),
    ('astrobee.train=["algorithm.eta=-1"]', "algorithm.eta=-1 must be a number in [0, 1e+30]"),
    ('astrobee.train=["algorithm.etaa=1"]', "astrobee.train="),
    # 8fb4b20 accepted evaluation.engine and passed it to evaluate_policy, which has no such
    # parameter (a TypeError mid-study): the key is gone, and a config that sets it is refused
    ("+evaluation.engine=adjoint", "evaluation.engine='adjoint' is not a config key; evaluation has chunk_size"),
])
def test_bad_settings_are_refused_with_one_line(override, message):
    """Each bad setting raises ConfigError naming the key before anything runs."""
    with pytest.raises(ConfigError, match=re.escape(message)):
        _validate(_compose(override))


def test_the_full_and_quick_presets_validate():
    """The shipped presets are valid configurations (eps is read as the dtype's machine epsilon)."""
    for preset in ("full", "quick", "test"):
        _validate(_compose(f"reproduce={preset}"))
    assert gamma_values([0, "eps", 1e-3], torch.float32) == [0.0, torch.finfo(torch.float32).eps, 1e-3]


# ---------------------------------------------------------------- checks on known numbers
def _result(hits: int, n: int, mean: float, cvar: float, half: float = 0.01) -> EvaluationResult:
    iv = lambda x: Interval(x, x - half, x + half)  # noqa: E731
    return EvaluationResult(n_paths=n, seed=1, inflation=0.0, collisions=hits,
                            collision_rate=collision_interval(hits, n), mean_cost=iv(mean), risk_name="CVaR",
                            risk=iv(cvar), cvar_05=iv(cvar), quantiles={}, costs=None, wall_time_s=0.0)


def _outcome(rates: list[int], means: list[float], cvars: list[float], open_hits: int, free: bool = True):
    n = 1_000_000
    o = SystemOutcome(name="toy", plot_system=None, reference={"collision_free": free, "min_clearance": 1.1,
                                                               "min_wall_gap": 0.1},
                      reference_states=None, alphas=[1.0, 0.2, 0.05], baseline_alpha=0.05)
    o.evaluations["open_loop"] = _result(open_hits, n, 10.0, 40.0)
    for a, hits, m, c in zip(o.alphas, rates, means, cvars):
        o.evaluations[f"gda_a{a:g}"] = _result(hits, n, m, c)
    return o


def test_checks_pass_on_the_papers_pattern():
    """Unicycle-like numbers (3.96 % / 1.16 % / 0.341 %, open loop 88 %, rising means, the smallest
    CVaR_0.05 at α = 0.05) pass all seven checks."""
    found = checks(_outcome([39_600, 11_600, 3_410], [0.873, 0.958, 1.087], [1.745, 1.385, 1.367], 882_000))
    assert [c.passed for c in found] == [True] * 7, [c.line() for c in found if not c.passed]


def test_checks_fail_where_the_numbers_say_so():
    """A colliding reference, a 10 % open loop, α = 1 at 6 %, overlapping α = 0.2/0.05 intervals
    (10000 vs 9900 hits in 10^6: Wilson half-widths ≈ 0.02 %), falling means, a 6x ratio and
    α = 0.2 with the lowest CVaR fail exactly their checks."""
    found = checks(_outcome([60_000, 10_000, 9_900], [1.0, 0.9, 1.2], [2.0, 1.3, 1.4], 100_000, free=False))
    assert [c.passed for c in found] == [False] * 7
    ratio = checks(_outcome([39_600, 11_600, 6_600], [0.8, 0.9, 1.0], [1.7, 1.4, 1.3], 882_000))
    assert [c.passed for c in ratio] == [True] * 5 + [False, True]  # 39600 / 6600 = 6 < 10


def test_a_check_passes_only_when_it_passes_at_every_seed():
    """Two seeds, the second with a 6× ratio: the ratio check fails, says 1 of 2 seeds pass and
    names the failing seed's numbers; the other six pass with 2 of 2."""
    good = _outcome([39_600, 11_600, 3_410], [0.873, 0.958, 1.087], [1.745, 1.385, 1.367], 882_000)
    bad = _outcome([39_600, 11_600, 6_600], [0.8, 0.9, 1.0], [1.7, 1.4, 1.3], 882_000)
    good.seed, bad.seed = 1, 2
    found = seed_checks([good, bad])
    assert [c.passed for c in found] == [True] * 5 + [False, True]
    assert found[5].detail.startswith("1 of 2 seeds pass; seed 2: ratio 6×")
    assert all(c.detail.startswith("2 of 2 seeds pass") for c in found if c.passed)


def test_settling_is_the_first_iteration_after_which_the_risk_stays_within_one_percent():
    """Risks 10, 5, 2, 1.02, 0.995, 1.008 with final 1.0: within 1 % from iteration 4 on (1.02 is
    2 % off), reached when iteration 3 ended (its time 0.4 s)."""
    record = {"history": {"risk": [10, 5, 2, 1.02, 0.995, 1.008], "time_s": [0.1, 0.2, 0.3, 0.4, 0.5, 0.6]},
              "final": {"risk": 1.0}}
    assert settling(record) == (4, 0.4)
    record["final"]["risk"] = 2.0  # nothing is within 1 % of it but the final policy itself
    assert settling(record) == (6, 0.6)


A, B = "a" * 40, "b" * 40


@pytest.mark.parametrize("layout", ["branch", "packed", "detached", "worktree_branch", "worktree_detached"])
def test_the_report_reads_the_commit_of_a_checkout_or_a_linked_worktree(tmp_path, layout):
    """environment() names the commit without running git: from .git/HEAD through a loose or a
    packed branch ref, or in a linked worktree (a .git file pointing at its gitdir, whose branch
    refs live in the common directory)."""
    main = tmp_path / "main" / ".git"
    (main / "refs" / "heads").mkdir(parents=True)
    if layout == "packed":
        (main / "packed-refs").write_text(f"# pack-refs with: peeled\n{A} refs/heads/main\n")
    else:
        (main / "refs" / "heads" / "main").write_text(A + "\n")
    (main / "HEAD").write_text(B + "\n" if layout == "detached" else "ref: refs/heads/main\n")
    checkout = tmp_path / "main"
    if layout.startswith("worktree"):
        gitdir = main / "worktrees" / "wt"
        gitdir.mkdir(parents=True)
        (gitdir / "commondir").write_text("../..\n")
        (gitdir / "HEAD").write_text(B + "\n" if layout == "worktree_detached" else "ref: refs/heads/main\n")
        checkout = tmp_path / "wt"
        checkout.mkdir()
        (checkout / ".git").write_text(f"gitdir: {gitdir}\n")
    (checkout / "risk_control").mkdir()
    expected = B if "detached" in layout else A
    assert environment(checkout / "risk_control")["commit"] == expected


def test_the_published_command_names_no_folder_of_the_machine(tmp_path):
    """results.md's command line: a path inside the working folder becomes relative, any other
    absolute path a placeholder; the other words are kept as they were."""
    from risk_control.study.results_page import portable_command

    command = (f"python scripts/reproduce.py publish=true resume={tmp_path}/outputs/reproduce/full "
               "output_dir=/elsewhere/study seeds=[11,12] 'name=a b'")
    assert portable_command(command, here=tmp_path) == (
        "python scripts/reproduce.py publish=true resume=outputs/reproduce/full "
        "'output_dir=<the output_dir folder>' 'seeds=[11,12]' 'name=a b'")


@pytest.mark.parametrize("method, engine, chunk, want", [
    ("gda", "adjoint", None, 0), ("exact", "adjoint", None, 0), ("ru", "adjoint", None, 1),
    ("ru", "adjoint", 4000, 1), ("exact", "reverse", None, 40), ("ru", "adjoint", 1000, 41)])
def test_the_record_counts_the_simulations_beside_the_gradients(method, engine, chunk, want):
    """A baseline's extra forward passes (baselines.md's column): none where the adjoint weighs its
    reverse pass by its own sweep's costs (RU's one placing t₀ aside), one per iteration where the
    engine or a chunk below N cannot (40 iterations, N = 4000)."""
    from risk_control.study.stages import extra_forward_passes

    cfg = OmegaConf.create({"algorithm": {"engine": engine, "chunk_size": chunk}, "scenarios": {"n_paths": 4000}})
    assert extra_forward_passes(method, cfg, 40) == want


def test_each_stage_runs_once_in_one_process(study):
    """jobs=1 runs both shares of every (system, seed) and then reads them back for the report:
    each policy is trained once and each evaluation made once (the log says so per stage), and
    the two shares together train every policy the report lists, with no key in both."""
    run_dir, _, proc = study
    lines = [line.split("] ", 1)[1] for line in proc.stderr.splitlines()
             if ": trained " in line or ": evaluated " in line]
    stages = [re.match(r"(\w+ seed \d+: (?:trained|evaluated) \S+)", line)[1] for line in lines]
    assert stages and len(stages) == len(set(stages)), sorted(s for s in stages if stages.count(s) > 1)
    records = {p.stem for p in run_dir.glob("unicycle/seed11/trainings/*.json")}
    trained = {s.split("trained ")[1] for s in stages if s.startswith("unicycle seed 11: trained")}
    assert trained == records
