"""Tests of risk_control.training.loop and scripts/train.py on tiny runs: the data flow
(scenarios keyed by the seed, the reference as the start), TensorBoard contents read
back with TensorBoard's own reader, checkpoints, resume, Ctrl-C, run directories,
multirun and the command line's exit codes.

Tiny runs (steps=20, N=64, a few iterations) keep each run to seconds.
"""
import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf
from tensorboard.backend.event_processing.event_accumulator import STORE_EVERYTHING_SIZE_GUIDANCE, EventAccumulator

import risk_control.training.problem as training_problem
from risk_control.io.checkpoint import load_checkpoint
from risk_control.config.builders import build_risk, build_system
from risk_control.training.safeguard import TrainingDiverged
from risk_control.training.state import SCALARS
from risk_control.training.loop import train
from risk_control.feedback import LinearFeedback
from risk_control.policy import Policy
from risk_control.simulation.linearised import linearised_gain
from risk_control.simulation import NoiseSource, simulate

ROOT = Path(__file__).resolve().parents[1]
CONF, SCRIPT = ROOT / "conf", ROOT / "scripts" / "train.py"
# steps=20: a reference solve of about a second; N=64 paths; float64 so comparisons are tight.
TINY = ["system.steps=20", "scenarios.n_paths=64", "algorithm.iterations=3", "logging.figure_every=2",
        "logging.checkpoint_every=1", "logging.interval=2", "logging.n_trajectories=10", "logging.progress=false",
        "reference.iterations=30", "scenarios.dtype=float64", "scenarios.device=cpu"]


def _cfg(tmp_path, *overrides):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose("train", overrides=[*TINY, f"output_dir={tmp_path}", *overrides])


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("run")
    cfg = _cfg(run_dir)
    return cfg, train(cfg)


def test_history_starts_at_the_reference_policy_on_the_seeded_scenarios(tiny_run):
    """Iteration 0's ρ(J) and mean cost equal an independent rollout of (v_ref, Λ₀) on the
    scenarios NoiseSource(seed) draws for paths 0..N-1, Λ₀ the linearised start gain of the
    checkpoint's reference (the default algorithm.initial_gain), and x_ref is that reference."""
    cfg, result = tiny_run
    record = load_checkpoint(result.run_dir)
    system = build_system(cfg.system)
    ref = record["reference"]
    start = linearised_gain(system, ref["feedforward"], ref["states"], LinearFeedback(3, 1, system.horizon),
                            system.gain_weight)
    policy = Policy(ref["feedforward"], ref["states"], system.horizon, start.state["gain"])
    noise = NoiseSource.for_system(system, int(cfg.scenarios.seed)).increments(0, 64)
    with torch.no_grad():
        costs = simulate(system, policy, noise).costs
    # 1e-12: the same float64 rollout; only the order of the path sums may differ.
    assert result.history["risk"][0] == pytest.approx(float(build_risk(cfg.risk).value(costs)), rel=1e-12)
    assert result.history["mean_cost"][0] == pytest.approx(float(costs.mean()), rel=1e-12)
    assert torch.equal(record["policy"]["reference"], ref["states"])  # x_ref is the policy's reference


def test_result_and_final_checkpoint(tiny_run):
    """The run did every iteration; final.pt holds the format's keys, the iteration count, the
    resolved config (which re-creates), ζ (N,), the history and the final policy's figures."""
    cfg, result = tiny_run
    assert not result.interrupted and result.iterations == 3
    assert all(len(result.history[k]) == 3 for k in SCALARS)
    assert result.checkpoint == result.run_dir / "checkpoints" / "final.pt"
    record = load_checkpoint(result.checkpoint)
    for key in ("format_version", "config", "system", "iteration", "policy", "optimizer", "zeta", "reference",
                "rng", "history", "metrics"):
        assert key in record, key
    assert record["iteration"] == 3 and record["system"] == "unicycle" and record["zeta"].shape == (64,)
    saved = OmegaConf.create(record["config"])
    assert saved.scenarios.n_paths == 64 and saved.optimizer.lr == cfg.algorithm.eta  # resolved, not "${...}"
    assert record["metrics"] == result.final and all(math.isfinite(v) for v in result.final.values())
    assert 0.0 <= result.final["collision_rate"] <= 1.0
    assert (result.run_dir / "checkpoints" / "last.pt").is_file()  # checkpoint_every=1
    assert str(result.run_dir) in result.summary() and "collision rate" in result.summary()
    # the summary sets the first iterate's figures beside the final ones: what the run learned
    first = f"the first iterate: ρ(J) = {result.start['risk']:.4g}, collision rate"
    assert first in result.summary() and result.start["risk"] == result.history["risk"][0]


def test_tensorboard_has_every_tag_and_finite_values(tiny_run):
    """TensorBoard's reader finds every GDAStep scalar each iteration, cost and ζ histograms,
    the trajectory / cost / gradient figures, the config text and the HParams summaries."""
    _, result = tiny_run
    acc = EventAccumulator(str(result.run_dir / "tb"), size_guidance={k: 0 for k in STORE_EVERYTHING_SIZE_GUIDANCE})
    acc.Reload()
    tags = acc.Tags()
    for key in SCALARS:
        events = acc.Scalars(f"train/{key}")
        assert [e.step for e in events] == [0, 1, 2], key
        assert all(math.isfinite(e.value) for e in events), key
    for tag in ("final/risk", "final/mean_cost", "final/collision_rate", "hparams/risk"):
        assert math.isfinite(acc.Scalars(tag)[-1].value), tag
    assert {"train/costs", "train/zeta"} <= set(tags["histograms"])
    assert [e.step for e in acc.Histograms("train/costs")] == [0, 2]  # logging.interval=2
    # figure_every=2 gives step 2; the end gives step 3.
    assert [e.step for e in acc.Images("figures/trajectories")] == [2, 3]
    assert {"figures/cost_density", "figures/gradient_norm", "figures/policy", "figures/gain"} <= set(tags["images"])
    text = acc.Tensors("config/text_summary")[0].tensor_proto.string_val[0].decode()
    assert text.startswith("```yaml") and "n_paths: 64" in text
    assert {"_hparams_/experiment", "_hparams_/session_start_info"} <= set(acc.PluginTagToContent("hparams"))


def test_figure_every_null_draws_no_figure_and_changes_no_number(tiny_run, tmp_path):
    """logging.figure_every=null (what the study's runs use): TensorBoard gets the scalars and
    histograms but no image, and the run's history and policy are those of the run with figures."""
    _, with_figures = tiny_run
    result = train(_cfg(tmp_path, "logging.figure_every=null"))
    acc = EventAccumulator(str(result.run_dir / "tb"), size_guidance={k: 0 for k in STORE_EVERYTHING_SIZE_GUIDANCE})
    acc.Reload()
    tags = acc.Tags()
    assert tags["images"] == [] and "train/costs" in tags["histograms"] and "final/risk" in tags["scalars"]
    assert result.history == with_figures.history
    mine, theirs = load_checkpoint(result.run_dir)["policy"], load_checkpoint(with_figures.run_dir)["policy"]
    assert all(torch.equal(mine[key], theirs[key]) for key in theirs)


def test_resume_continues_exactly_like_an_uninterrupted_run(tmp_path):
    """2 iterations, then resume to 4, gives the same history and weights as 4 iterations at once
    (noise keyed by (seed, path), Adam moments and ζ restored from the checkpoint)."""
    # a step schedule that does not depend on the budget (cosine's does: 2 then 4 is another schedule)
    constant = "algorithm.schedule.name=constant"
    first = train(_cfg(tmp_path / "a", "algorithm.iterations=2", constant))
    resumed = train(_cfg(tmp_path / "b", "algorithm.iterations=4", f"resume={first.run_dir}", constant))
    straight = train(_cfg(tmp_path / "c", "algorithm.iterations=4", constant))
    assert resumed.iterations == 4 and resumed.history == straight.history
    a, b = load_checkpoint(resumed.checkpoint)["policy"], load_checkpoint(straight.checkpoint)["policy"]
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_resume_refuses_other_scenarios(tmp_path, tiny_run):
    """Resuming with another N would silently change the problem: refused, naming the key."""
    _, result = tiny_run
    with pytest.raises(ValueError, match="scenarios.n_paths=32 differs"):
        train(_cfg(tmp_path, "scenarios.n_paths=32", f"resume={result.run_dir}"))


def test_keyboard_interrupt_writes_last_and_closes(tmp_path, interrupt_on_call):
    """Ctrl-C in iteration 2 (0-based) ends cleanly: last.pt holds the 2 finished iterations, marked
    interrupted, and the event file is complete enough for TensorBoard to read."""
    interrupt_on_call(training_problem, "weighted_gradient", 3)
    # from Λ = 0 no step of this tiny run is undone, so the third gradient is iteration 2's
    result = train(_cfg(tmp_path, "algorithm.iterations=5", "logging.checkpoint_every=0",
                        "algorithm.initial_gain=zero"))
    assert result.interrupted and result.iterations == 2
    record = load_checkpoint(tmp_path / "checkpoints" / "last.pt")
    assert record["interrupted"] is True and record["iteration"] == 2 and len(record["history"]["risk"]) == 2
    assert not (tmp_path / "checkpoints" / "final.pt").exists()
    acc = EventAccumulator(str(tmp_path / "tb"))
    acc.Reload()
    assert len(acc.Scalars("train/risk")) == 2
    assert "Interrupted" in result.summary()


def test_zero_iterations_saves_the_reference_policy(tmp_path):
    """algorithm.iterations=0 still writes final.pt: the open-loop reference policy (with
    algorithm.initial_gain=zero), for evaluation."""
    result = train(_cfg(tmp_path, "algorithm.iterations=0", "algorithm.initial_gain=zero"))
    record = load_checkpoint(result.checkpoint)
    assert record["iteration"] == 0 and torch.equal(record["policy"]["feedforward"],
                                                    record["reference"]["feedforward"])
    assert torch.count_nonzero(record["policy"]["feedback.gain"]) == 0


# ----------------------------------------------------------------------- the command line
def _script(cwd, *args, flags=(), **kw):
    cmd = [sys.executable, str(SCRIPT), *flags, *TINY, *args]
    return subprocess.Popen(cmd, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def test_two_runs_started_together_get_different_directories(tmp_path):
    """Two train.py processes started in the same second write to two run directories under
    outputs/train/, each with its final checkpoint and the one-paragraph summary."""
    procs = [_script(tmp_path, "algorithm.iterations=1") for _ in range(2)]
    outs = [p.communicate(timeout=120) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    runs = sorted(tmp_path.glob("outputs/train/*/*"))
    assert len(runs) == 2 and runs[0] != runs[1]
    for run in runs:
        assert (run / "checkpoints" / "final.pt").is_file() and (run / ".hydra" / "config.yaml").is_file()
        assert "_unicycle_cvar0.05_" in run.name
    assert all("Outputs in" in out for out, _ in outs)


def test_multirun_sweeps_alpha_into_numbered_subdirectories(tmp_path):
    """-m risk.alpha=1,0.5 gives two runs under outputs/multirun/<stamp>/, subdirs numbered by job."""
    proc = _script(tmp_path, "algorithm.iterations=1", "risk.alpha=1,0.5", flags=["-m"])
    out, err = proc.communicate(timeout=180)
    assert proc.returncode == 0, err
    subdirs = sorted(p.name for p in tmp_path.glob("outputs/multirun/*/*/*") if p.is_dir())
    assert subdirs == ["0_unicycle_cvar1", "1_unicycle_cvar0.5"]
    alphas = [OmegaConf.create(load_checkpoint(p)["config"]).risk.alpha
              for p in sorted(tmp_path.glob("outputs/multirun/*/*/*")) if p.is_dir()]
    assert alphas == [1, 0.5]


@pytest.mark.parametrize("override,needle", [("risk.alpha=1.5", "error: risk.alpha=1.5 must be a number in [1e-09, 1]"),
                                             ("scenarios.n_paths=-3", "error: scenarios.n_paths=-3 must be")])
def test_bad_value_exits_1_with_one_line_and_no_traceback(tmp_path, override, needle):
    """A bad value exits 1 before any simulation, with exactly one line on stderr and no traceback."""
    proc = _script(tmp_path, override)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 1 and err.strip().startswith(needle) and len(err.strip().splitlines()) == 1, err
    assert "Traceback" not in err + out
    assert not list(tmp_path.glob("outputs/train/*/*/tb"))  # refused before the run started logging


def test_unknown_group_option_exits_nonzero_naming_the_options(tmp_path):
    """system=foo fails (Hydra's message) naming the group and the options that exist."""
    proc = _script(tmp_path, "system=foo")
    out, err = proc.communicate(timeout=60)
    assert proc.returncode != 0
    assert "system/foo" in err and "astrobee" in err and "unicycle" in err
    assert "Traceback" not in err


def test_sigint_writes_last_checkpoint_and_exits_130(tmp_path):
    """SIGINT during training: exit code 130 and an interrupted last.pt that loads."""
    proc = _script(tmp_path, "algorithm.iterations=100000", "logging.figure_every=null")
    deadline = time.time() + 90
    while time.time() < deadline and not list(tmp_path.glob("outputs/train/*/*/checkpoints/last.pt")):
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    (last,) = tmp_path.glob("outputs/train/*/*/checkpoints/last.pt")
    assert load_checkpoint(last)["interrupted"] is True
    assert "Interrupted" in out


def test_divergence_is_one_clear_error(tmp_path):
    """A step so large that J overflows float32 (η = 1e30 with |∇| ~ 1e2 puts v² beyond 3.4e38) stops
    the run with TrainingDiverged naming algorithm.eta, instead of a NaN deep in the ζ projection."""
    with pytest.raises(TrainingDiverged, match="algorithm.eta") as info:
        train(_cfg(tmp_path, "optimizer=sgd", "algorithm.eta=1e30", "scenarios.dtype=float32"))
    assert "\n" not in str(info.value)


def test_thread_setting_does_not_leak(tmp_path):
    """logging.num_threads applies during the run only: the caller's torch thread count comes back."""
    before = torch.get_num_threads()
    torch.set_num_threads(3)  # any count other than the run's 1, so that a leak would show
    try:
        train(_cfg(tmp_path, "algorithm.iterations=1", "logging.num_threads=1"))
        assert torch.get_num_threads() == 3
    finally:
        torch.set_num_threads(before)


@pytest.mark.parametrize("script,groups", [
    ("train", ["system", "policy", "risk", "optimizer", "algorithm", "scenarios", "logging", "constraint",
               "experiment"]),
    ("evaluate", ["system", "policy"]),
    ("reproduce", ["reproduce"]),
])
def test_help_lists_only_the_scripts_own_config_groups(script, groups):
    """``--help`` lists each group the script composes, with every option file of conf/<group>/,
    and no group of another script (conf/ is shared: train.py used to offer ``reproduce``)."""
    out = subprocess.run([sys.executable, str(ROOT / "scripts" / f"{script}.py"), "--help"], cwd=ROOT,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    section = out.stdout.split("== Configuration groups ==")[1].split("== Config ==")[0]
    listed = {line.split(":")[0]: line.split(":")[1].strip() for line in section.splitlines() if ": " in line}
    assert list(listed) == groups
    for group in groups:
        options = sorted(p.stem for p in (ROOT / "conf" / group).glob("*.yaml"))
        assert listed[group] == ", ".join(options)
