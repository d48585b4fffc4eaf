"""Reliability promises of the trainer and the evaluation, each checked end to end:

* one-line refusals of misspelled keys on the command line (Hydra's struct errors included);
* exact resume: n iterations straight equal k, stop, resume to n, bitwise, for k = 1, n/2, n−1,
  in the policy, the optimizer state, ζ, the history and every TensorBoard scalar (one value
  per step, no stale steps); a resume that changes the problem is refused, listing the changes;
* crash safety: a training process SIGKILLed at random moments 20 times, resumed each time
  from the newest checkpoint, ends bitwise where an uninterrupted run ends;
* clean stops: SIGINT / SIGTERM finish the iteration, checkpoint, flush and exit 130 / 143;
* guarded numerics: a non-finite cost, gradient or ζ at iteration k stops the run naming k and
  the quantity, and the last finite checkpoint stays as it was;
* evaluation: 10^6 paths within 2 GiB, results.json written atomically, an interrupted
  evaluation run again gives the same result.

Tiny runs (steps=20, N=64 paths) keep each training to about a second.
"""
import json
import os
import random
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from tensorboard.backend.event_processing.event_accumulator import STORE_EVERYTHING_SIZE_GUIDANCE, EventAccumulator

import risk_control.training.problem as training_problem
from risk_control.cli import evaluate as evaluation_run
from risk_control.io.checkpoint import load_checkpoint, non_finite_entries
from risk_control.errors import ConfigError
from risk_control.training.safeguard import TrainingDiverged
from risk_control.training.state import SCALARS
from risk_control.training.loop import train

ROOT = Path(__file__).resolve().parents[1]
CONF, TRAIN, EVALUATE = ROOT / "conf", ROOT / "scripts" / "train.py", ROOT / "scripts" / "evaluate.py"
# steps=20: a reference solve of about a second; N=64 paths; one thread, as the trainer's default.
TINY = ["system.steps=20", "scenarios.n_paths=64", "logging.figure_every=null", "logging.checkpoint_every=1",
        "logging.interval=2", "logging.n_trajectories=10", "logging.progress=false", "reference.iterations=30",
        "scenarios.device=cpu", "logging.num_threads=1",
        # the numbers below (ρ(J(u_0)) = 42.65, the gradient's size) are those of the L-BFGS reference's open loop
        "reference.solver=lbfgs", "algorithm.initial_gain=zero"]


def _cfg(out, *overrides):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose("train", overrides=[*TINY, f"output_dir={out}", *overrides])


def _scalars(run_dir: Path) -> dict[str, list[tuple[int, float]]]:
    """Every scalar tag of a run's TensorBoard logs, as TensorBoard's own reader sees it (purges applied)."""
    acc = EventAccumulator(str(run_dir / "tb"), size_guidance={k: 0 for k in STORE_EVERYTHING_SIZE_GUIDANCE})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def _assert_same_state(a: dict, b: dict) -> None:
    """Two checkpoint records hold bitwise the same policy, optimizer state, ζ, history and metrics."""
    assert a["iteration"] == b["iteration"]
    for key in a["policy"]:
        assert torch.equal(a["policy"][key], b["policy"][key]), key
    assert torch.equal(a["zeta"], b["zeta"])
    sa, sb = a["optimizer"]["state"], b["optimizer"]["state"]
    assert sa.keys() == sb.keys()
    for index in sa:
        for key, value in sa[index].items():
            assert torch.equal(torch.as_tensor(value), torch.as_tensor(sb[index][key])), (index, key)
    assert a["optimizer"]["param_groups"] == b["optimizer"]["param_groups"]
    assert a["history"] == b["history"] and a["metrics"] == b["metrics"]


# ----------------------------------------------------------------------- 1. config on the command line
@pytest.mark.parametrize("script,args,expected", [
    (TRAIN, ["algorithm.etaa=1"],
     "error: algorithm.etaa=1 is not a config key; algorithm has beta, beta_scale, chunk_size, engine, eta, "
     "eta_feedforward, eta_gain, gamma, initial_gain, iterations, method"),
    (EVALUATE, ["checkpoint=x", "n_path=5"], "error: n_path=5 is not a config key; the config has checkpoint,"),
], ids=["train", "evaluate"])
def test_misspelled_keys_exit_1_with_one_line(tmp_path, script, args, expected):
    """A misspelled key written without + (Hydra's struct error, several lines of its own) exits 1
    before any simulation with one line naming the full key, its value and the keys that exist;
    no traceback. (Keys added with +, nested ones too, are the schema's: tests/test_config.py.)"""
    proc = subprocess.run([sys.executable, str(script), *args, f"output_dir={tmp_path / 'out'}"], cwd=tmp_path,
                          capture_output=True, text=True, timeout=120)
    err = proc.stderr.strip()
    assert proc.returncode == 1 and len(err.splitlines()) == 1 and err.startswith(expected), err
    assert "Traceback" not in proc.stdout + proc.stderr and not (tmp_path / "out" / "tb").exists()


def test_hydra_reports_become_one_line():
    """StartupErrors turns Hydra's multi-line reports (copied from Hydra 1.3) into one line that
    keeps what matters: the missing option and the ones that exist; the unparsable override."""
    from risk_control.cli.arguments import StartupErrors
    from risk_control.config.schema import TRAIN_SCHEMA

    hint = "\nSet the environment variable HYDRA_FULL_ERROR=1 for a complete stack trace.\n"
    missing = ("In 'train': Could not find 'system/foo'\n\nAvailable options in 'system':\n\tastrobee\n"
               "\tunicycle\nConfig search path:\n\tprovider=hydra, path=pkg://hydra.conf\n" + hint)
    assert StartupErrors(TRAIN_SCHEMA, ["system=foo"]).summary(missing) == (
        "In 'train': Could not find 'system/foo' Available options in 'system': astrobee unicycle")
    grammar = "no viable alternative at input '[1'\nSee https://hydra.cc/docs/1.2/advanced/override_grammar/basic" \
              " for details\n" + hint
    assert StartupErrors(TRAIN_SCHEMA, ["scenarios.seed=1", "algorithm.eta=[1"]).summary(grammar).startswith(
        "cannot parse the override 'algorithm.eta=[1': no viable alternative at input '[1'")
    struct = ("Could not override 'system.speeed'.\nTo append to your config use +system.speeed=2\n"
              "Key 'speeed' is not in struct\n    full_key: system.speeed\n    object_type=dict" + hint)
    assert StartupErrors(TRAIN_SCHEMA, ["system.speeed=2"]).summary(struct) == (
        "system.speeed=2 is not a config key; system's keys are its _target_ class's arguments "
        "(see conf/system/); did you mean system.speed=2?")  # a near miss: the key it meant, never a +


def test_graceful_stop_defers_the_first_signal_and_restores_the_handlers():
    """Deferring, a first SIGTERM is only recorded; a second raises KeyboardInterrupt; not
    deferring, the first raises at once; the previous handler is back afterwards."""
    from risk_control.training.signals import GracefulStop

    before = signal.getsignal(signal.SIGTERM)
    with GracefulStop() as stop:
        stop.deferring = True
        os.kill(os.getpid(), signal.SIGTERM)
        assert stop.signum == signal.SIGTERM
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
    with pytest.raises(KeyboardInterrupt), GracefulStop() as stop:
        os.kill(os.getpid(), signal.SIGINT)
    assert stop.signum == signal.SIGINT and signal.getsignal(signal.SIGTERM) is before


# ----------------------------------------------------------------------- 3. exact resume
N_ITERATIONS = 4  # n; the resumed runs stop at k = 1, n/2 = 2 and n - 1 = 3
# A run of k iterations ends its step schedule at k, so only a constant schedule makes k, then
# n, the same steps as n straight (a run stopped by a signal keeps its schedule: see the SIGKILL test).
CONSTANT = "algorithm.schedule.name=constant"
# The guarded-numerics tests below check the stop itself: no recovery from the bad step.
NO_RECOVERY = "algorithm.safeguard.max_recoveries=0"


@pytest.fixture(scope="module")
def straight(tmp_path_factory):
    """n iterations in one go: the known answer every resumed run must reproduce bitwise."""
    out = tmp_path_factory.mktemp("straight")
    result = train(_cfg(out, f"algorithm.iterations={N_ITERATIONS}", CONSTANT))
    return result, load_checkpoint(result.checkpoint), _scalars(out)


@pytest.mark.parametrize("k", [1, N_ITERATIONS // 2, N_ITERATIONS - 1])
def test_stop_and_resume_is_bitwise_the_straight_run(tmp_path, straight, k):
    """k iterations, then resume=<run dir> to n, equals n straight: the final checkpoint's policy,
    Adam state, ζ, history and metrics are bitwise equal, and every TensorBoard scalar tag
    holds exactly the straight run's (step, value) pairs: one value per step, none stale from
    the first leg (its final/* and hparams/* at step k are purged)."""
    result, expected, expected_scalars = straight
    first = train(_cfg(tmp_path, f"algorithm.iterations={k}", CONSTANT))
    assert first.iterations == k and _scalars(tmp_path)["final/risk"][0][0] == k  # the first leg's end, logged
    resumed = train(_cfg(tmp_path, f"algorithm.iterations={N_ITERATIONS}", f"resume={tmp_path}", CONSTANT))
    assert resumed.history == result.history
    _assert_same_state(load_checkpoint(tmp_path), expected)
    scalars = _scalars(tmp_path)
    assert scalars == expected_scalars
    for key in SCALARS:
        assert [step for step, _ in scalars[f"train/{key}"]] == list(range(N_ITERATIONS)), key


def test_resume_that_changes_the_problem_is_refused_listing_the_changes(tmp_path):
    """A resume with another α and η is refused with every difference as key: old → new; it goes
    ahead with allow_config_change=true; iterations and logging may change freely; and N,
    which fixes ζ's shape, is refused even when changes are allowed."""
    train(_cfg(tmp_path, "algorithm.iterations=1"))
    with pytest.raises(ConfigError) as info:
        train(_cfg(tmp_path, "algorithm.iterations=2", "risk.alpha=0.2", "algorithm.eta=0.01", f"resume={tmp_path}"))
    message = str(info.value)
    assert "\n" not in message and "allow_config_change=true" in message
    for change in ("algorithm.eta: 0.1 → 0.01", "optimizer.lr: 0.1 → 0.01", "risk.alpha: 0.05 → 0.2"):
        assert change in message, message
    allowed = train(_cfg(tmp_path, "algorithm.iterations=2", "risk.alpha=0.2", "allow_config_change=true",
                         f"resume={tmp_path}"))
    assert allowed.iterations == 2 and allowed.labels["risk"] == "CVaR(alpha=0.2)"
    free = train(_cfg(tmp_path, "algorithm.iterations=3", "risk.alpha=0.2", "logging.interval=1",
                      f"resume={tmp_path}"))  # against the saved α = 0.2 now: only free keys differ
    assert free.iterations == 3
    with pytest.raises(ConfigError, match="scenarios.n_paths=32 differs"):
        train(_cfg(tmp_path, "scenarios.n_paths=32", "allow_config_change=true", f"resume={tmp_path}"))


# ----------------------------------------------------------------------- 2. crash safety under SIGKILL
ZYGOTE = textwrap.dedent("""
    # Imports torch and the trainer once, then forks one training process per "start" line:
    # each child is a real, separate training process, started in milliseconds.
    import os, sys, traceback
    from pathlib import Path
    from hydra import compose, initialize_config_dir
    from risk_control.config.compose import register_resolvers
    from risk_control.training.loop import train
    register_resolvers()
    conf, run, *overrides = sys.argv[1:]
    with initialize_config_dir(config_dir=conf, version_base="1.3"):
        fresh = compose("train", overrides=[*overrides, f"output_dir={run}"])
        resumed = compose("train", overrides=[*overrides, f"output_dir={run}", f"resume={run}"])
    for line in sys.stdin:
        command, *args = line.split()
        if command == "start":
            cfg = resumed if (Path(run) / "checkpoints" / "last.pt").exists() else fresh
            pid = os.fork()
            if pid == 0:
                try:
                    train(cfg)
                    os._exit(0)
                except BaseException:
                    traceback.print_exc()
                    os._exit(3)
            print(pid, flush=True)
        elif command == "wait":
            print(os.waitpid(int(args[0]), 0)[1], flush=True)
""")
KILLS = 20  # the count


def test_sigkill_at_random_moments_then_resume_ends_like_a_straight_run(tmp_path):
    """A training process (checkpoint every iteration) is SIGKILLed at a random moment 20 times,
    and restarted with resume= each time. After every kill the newest checkpoint loads, it
    never goes back, and the next process resumes from it: its history starts with the killed
    one's. A last process stopped by SIGTERM leaves TensorBoard with one value per step, and the
    whole interrupted run equals, bitwise, an uninterrupted run of as many iterations."""
    run = tmp_path / "run"
    # the same step schedule and returned iterate whatever the budget: the killed run's and the straight one's
    fixed = [CONSTANT, "algorithm.selection=last", "algorithm.stopping.window=0"]
    overrides = [*TINY, "algorithm.iterations=100000", *fixed]
    zygote = subprocess.Popen([sys.executable, "-c", ZYGOTE, str(CONF), str(run), *overrides], cwd=tmp_path,
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)

    def command(text: str) -> int:
        zygote.stdin.write(text + "\n")
        zygote.stdin.flush()
        return int(zygote.stdout.readline())

    last = run / "checkpoints" / "last.pt"
    gen = random.Random(6)  # seeded: the kill moments are random but the test is reproducible
    history: list = []
    iterations = []
    deadline = time.time() + 240  # a bound for a stuck child, not a timing assertion
    try:
        pid = command("start")
        while not last.exists():  # the first process must get past its reference solve once
            assert time.time() < deadline, "the first training process wrote no checkpoint"
            time.sleep(0.05)
        for _ in range(KILLS):
            time.sleep(gen.uniform(0.0, 0.8))
            os.kill(pid, signal.SIGKILL)
            status, pid = command(f"wait {pid}"), None
            assert os.WIFSIGNALED(status) and os.WTERMSIG(status) == signal.SIGKILL  # killed, not crashed
            record = load_checkpoint(last)  # the newest checkpoint loads, whatever the kill interrupted
            assert record["iteration"] >= (iterations[-1] if iterations else 1)
            assert record["history"]["risk"][:len(history)] == history  # resumed from the one before
            history = record["history"]["risk"]
            iterations.append(record["iteration"])
            pid = command("start")
        while load_checkpoint(last)["iteration"] <= iterations[-1]:  # the last one makes progress, then stops
            assert time.time() < deadline, "the last training process made no progress"
            time.sleep(0.05)
        os.kill(pid, signal.SIGTERM)
        status, pid = command(f"wait {pid}"), None
    finally:
        if pid is not None:  # a failure above: leave no training process behind
            os.kill(pid, signal.SIGKILL)
        zygote.stdin.close()
        zygote.wait(timeout=30)
    assert os.WIFEXITED(status), status
    final = load_checkpoint(last)
    n = final["iteration"]
    assert final["interrupted"] is True and n > iterations[0]
    assert not list((run / "checkpoints").glob(".*.tmp"))  # the killed writers' temporaries are gone
    scalars = _scalars(run)
    for key in SCALARS:
        assert [step for step, _ in scalars[f"train/{key}"]] == list(range(n)), key
    straight = train(_cfg(tmp_path / "straight", f"algorithm.iterations={n}", "logging.checkpoint_every=0", *fixed))
    _assert_same_state({**final, "metrics": {}}, {**load_checkpoint(straight.checkpoint), "metrics": {}})
    assert scalars["train/risk"] == _scalars(tmp_path / "straight")["train/risk"]


# ----------------------------------------------------------------------- 4. clean stops
# one handler serves both signals: SIGTERM runs under -m slow
@pytest.mark.parametrize("signum,code", [(signal.SIGINT, 130),
                                         pytest.param(signal.SIGTERM, 143, marks=pytest.mark.slow)],
                         ids=["SIGINT", "SIGTERM"])
def test_signal_finishes_the_iteration_checkpoints_and_exits(tmp_path, signum, code):
    """SIGINT / SIGTERM during training: exit 130 / 143 within 30 s; last.pt marks the stop and
    holds k whole iterations; TensorBoard, flushed, has steps 0..k-1. Resuming to k + 1 (for
    SIGTERM through ``train.py resume=<run>`` alone, which goes on in the run's own directory)
    gives bitwise what k + 1 straight iterations give, with one TensorBoard value per step."""
    run = tmp_path / "run"
    # the budget changes from 100000 to k + 1: a schedule that does not depend on it (cosine's does)
    proc = subprocess.Popen([sys.executable, str(TRAIN), *TINY, CONSTANT, "algorithm.iterations=100000",
                             f"output_dir={run}"], cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    deadline = time.time() + 120  # a bound for a stuck start, not a timing assertion
    while time.time() < deadline and not (run / "checkpoints" / "last.pt").exists():
        time.sleep(0.05)
    proc.send_signal(signum)
    out, err = proc.communicate(timeout=30)  # the promise: gone within 30 s
    assert proc.returncode == code, err
    record = load_checkpoint(run)
    k = record["iteration"]
    assert record["interrupted"] is True and len(record["history"]["risk"]) == k >= 1
    assert [step for step, _ in _scalars(run)["train/risk"]] == list(range(k))
    assert "Interrupted" in out
    if signum == signal.SIGTERM:  # resume= alone (no output_dir): it goes on in the run's own directory
        done = subprocess.run([sys.executable, str(TRAIN), *TINY, CONSTANT, f"algorithm.iterations={k + 1}",
                               f"resume={run}"], cwd=tmp_path, capture_output=True, text=True, timeout=120)
        assert done.returncode == 0, done.stderr
    else:
        train(_cfg(run, f"algorithm.iterations={k + 1}", f"resume={run}", CONSTANT))
    straight = train(_cfg(tmp_path / "straight", f"algorithm.iterations={k + 1}", CONSTANT))
    _assert_same_state(load_checkpoint(run / "checkpoints" / "final.pt"), load_checkpoint(straight.checkpoint))
    assert [step for step, _ in _scalars(run)["train/risk"]] == list(range(k + 1))


# ----------------------------------------------------------------------- 5. guarded numerics
def test_too_large_a_step_stops_naming_the_iteration_and_keeps_the_last_finite_checkpoint(tmp_path):
    """SGD with η = 3.5e16 (float32): the gradient at u_0 has U-norm ≈ 300 here, so u_1 has
    ‖v‖_U ≈ 1e19: J(u_1) ≈ 1e38 is still finite (‖∇J(u_1)‖² would overflow). With no recovery
    allowed, the safeguard stops the run at iteration 1 naming the blown-up training risk against
    the best so far; last.pt, written after iteration 0, is kept: iteration 1, every value finite;
    no final.pt."""
    with pytest.raises(TrainingDiverged) as info:
        train(_cfg(tmp_path, "optimizer=sgd", "algorithm.eta=3.5e16", "scenarios.dtype=float32",
                   "algorithm.iterations=5", "algorithm.step_scale=absolute", NO_RECOVERY))
    message = str(info.value)
    assert message.startswith("iteration 1: the training risk ρ(J) = 1.1") and "above the best, 42.65" in message
    assert "\n" not in message, message
    assert "checkpoints/last.pt (iteration 1) is kept" in message
    record = load_checkpoint(tmp_path / "checkpoints" / "last.pt")
    assert record["iteration"] == 1 and non_finite_entries(record) == []
    assert not (tmp_path / "checkpoints" / "final.pt").exists()


def _poison_at(monkeypatch, call: int, what: str, snapshot: dict, last: Path):
    """Make the oracle's call number ``call`` (0-based) return a NaN cost or gradient (or nothing
    wrong: "none"); record last.pt's bytes at that moment in ``snapshot``."""
    real, calls = training_problem.weighted_gradient, []

    def oracle(system, policy, *args, **kw):
        rollout = real(system, policy, *args, **kw)
        if len(calls) == call:
            snapshot["bytes"] = last.read_bytes()
            if what == "gradient":
                policy.gain.grad[0, 0] = float("nan")
            elif what == "cost":
                rollout.costs[5] = float("inf")
        calls.append(1)
        return rollout

    monkeypatch.setattr(training_problem, "weighted_gradient", oracle)


@pytest.mark.parametrize("what,named", [("cost", "1 of 64 path costs are not finite"),
                                        ("gradient", "the gradient of the gain Λ has 1 of 3 entries not finite")])
def test_non_finite_cost_or_gradient_stops_without_touching_the_checkpoint(tmp_path, monkeypatch, what, named):
    """An inf path cost or a NaN gradient entry at iteration 2 stops the run naming iteration 2
    and the quantity; last.pt is byte for byte what it was before iteration 2 began."""
    snapshot = {}
    _poison_at(monkeypatch, 2, what, snapshot, tmp_path / "checkpoints" / "last.pt")
    with pytest.raises(TrainingDiverged) as info:
        train(_cfg(tmp_path, "algorithm.iterations=5", NO_RECOVERY))
    assert str(info.value).startswith(f"iteration 2: {named}"), str(info.value)
    assert (tmp_path / "checkpoints" / "last.pt").read_bytes() == snapshot["bytes"]
    assert load_checkpoint(tmp_path)["iteration"] == 2


def test_non_finite_zeta_stops_without_touching_the_checkpoint(tmp_path, monkeypatch):
    """A NaN ζ from the projection at iteration 2 stops the run naming iteration 2 and ζ; last.pt
    is byte for byte the one written after iteration 1, and it loads with finite values."""
    from risk_control.risk import CVaR

    real, calls = CVaR.project, []

    def project(self, y):
        calls.append(1)
        out = real(self, y)
        return out * float("nan") if len(calls) == 3 else out

    monkeypatch.setattr(CVaR, "project", project)
    last = tmp_path / "checkpoints" / "last.pt"
    snapshot = {}
    _poison_at(monkeypatch, 2, "none", snapshot, last)
    with pytest.raises(TrainingDiverged) as info:
        train(_cfg(tmp_path, "algorithm.iterations=5", NO_RECOVERY))
    assert str(info.value).startswith("iteration 2: ζ (the ascent weights) has 64 of 64 entries not finite")
    assert last.read_bytes() == snapshot["bytes"]
    assert non_finite_entries(load_checkpoint(last)) == []


def test_divergence_on_the_command_line_exits_nonzero_in_one_line(tmp_path):
    """The same overflow through scripts/train.py: exit 1, one line naming the iteration."""
    proc = subprocess.run([sys.executable, str(TRAIN), *TINY, "optimizer=sgd", "algorithm.eta=3.5e16",
                           "scenarios.dtype=float32", "algorithm.iterations=5", NO_RECOVERY, f"output_dir={tmp_path}"],
                          cwd=tmp_path, capture_output=True, text=True, timeout=120)
    err = proc.stderr.strip()
    assert proc.returncode == 1 and len(err.splitlines()) == 1 and err.startswith("error: iteration 1: "), err


# ----------------------------------------------------------------------- 6. evaluation
@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A tiny run's final checkpoint (steps=20, 2 iterations)."""
    out = tmp_path_factory.mktemp("trained")
    return train(_cfg(out, "algorithm.iterations=2")).checkpoint


def _evaluate_cfg(out, checkpoint, *overrides):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose("evaluate", overrides=[f"checkpoint={checkpoint}", "n_paths=2000", "chunk_size=256",
                                              "inflations=[0,0.1]", "inflation_n_paths=400", "n_trajectories=0",
                                              "progress=false", "device=cpu", f"output_dir={out}", *overrides])


def _results(out: Path) -> dict:
    """results.json without its wall times and output directory, which differ from run to run."""
    payload = json.loads((out / "results.json").read_text())
    payload["config"].pop("output_dir")
    for entry in payload["results"].values():
        for record in [entry["evaluation"], *entry["inflation"]]:
            record.pop("wall_time_s")
    return payload


def test_ten_to_the_six_paths_fit_in_2_gib(tmp_path, checkpoint):
    """10^6 fresh paths (steps=20, the default 65536 per chunk, two workers) evaluate within 2 GiB
    of peak RSS: the work is chunked, only the costs (8 bytes a path) are kept. Peak RSS is the
    child's ru_maxrss."""
    measure = textwrap.dedent("""
        import resource, subprocess, sys
        code = subprocess.call(sys.argv[1:])
        print(code, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)  # KiB on Linux
    """)
    proc = subprocess.run([sys.executable, "-c", measure, sys.executable, str(EVALUATE), f"checkpoint={checkpoint}",
                           "n_paths=1000000", "inflations=[]", "n_trajectories=0", "progress=false", "device=cpu",
                           f"output_dir={tmp_path}"], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    code, peak_kib = map(int, proc.stdout.split()[-2:])
    assert code == 0, proc.stderr
    assert peak_kib < 2 * 1024 * 1024, f"peak RSS {peak_kib / 1024:.0f} MiB"
    assert json.loads((tmp_path / "results.json").read_text())["results"]  # it did evaluate


def test_interrupted_evaluation_run_again_gives_the_same_result(tmp_path, checkpoint,
                                                                 interrupt_on_call, monkeypatch):
    """An evaluation stopped midway (Ctrl-C in its 3rd chunk) writes no results.json; run again
    into the same directory it gives exactly the result of an evaluation never interrupted."""
    import risk_control.evaluation.paths as evaluation  # the module whose evaluate_policy runs the chunks

    real = interrupt_on_call(evaluation, "fast_rollout", 3)  # the chunk simulator evaluate_policy calls
    with pytest.raises(KeyboardInterrupt):
        evaluation_run.evaluate(_evaluate_cfg(tmp_path / "a", checkpoint))
    assert not (tmp_path / "a" / "results.json").exists()
    evaluation_run.evaluate(_evaluate_cfg(tmp_path / "a", checkpoint))
    monkeypatch.setattr(evaluation, "fast_rollout", real)
    evaluation_run.evaluate(_evaluate_cfg(tmp_path / "b", checkpoint))
    assert _results(tmp_path / "a") == _results(tmp_path / "b")


def test_results_json_is_replaced_atomically(tmp_path, checkpoint, monkeypatch):
    """A crash while results.json is being rewritten (injected at the fsync, after the bytes are
    written to the temporary file) leaves the previous complete results.json and no temporary."""
    import risk_control.io.checkpoint as checkpoint_module

    evaluation_run.evaluate(_evaluate_cfg(tmp_path, checkpoint))
    before = (tmp_path / "results.json").read_bytes()
    real = checkpoint_module.os.fsync

    def crash(fd):
        if os.readlink(f"/proc/self/fd/{fd}").endswith(".tmp") and ".results.json." in os.readlink(
                f"/proc/self/fd/{fd}"):
            raise KeyboardInterrupt
        return real(fd)

    monkeypatch.setattr(checkpoint_module.os, "fsync", crash)
    with pytest.raises(KeyboardInterrupt):
        evaluation_run.evaluate(_evaluate_cfg(tmp_path, checkpoint, "n_paths=3000"))
    assert (tmp_path / "results.json").read_bytes() == before
    assert not list(tmp_path.glob(".*.tmp"))
    assert json.loads(before)["results"]
