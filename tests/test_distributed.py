"""Tests of sharded training (risk_control.risk.communicator): sharded GDA over 2 gloo processes equals one process.

The multi-process tests launch this very file with torchrun (loopback only, a free port):
``python -m torch.distributed.run --nproc_per_node=2 tests/test_distributed.py <mode> <dir>``
runs :func:`_worker`, and rank 0 saves what it saw; the test compares it with the same
computation done here in one process. One launch serves the GDA, projection, risk and
evaluation tests (a module fixture), because starting torch in two processes costs seconds.
The end-to-end tests launch scripts/train.py and scripts/evaluate.py the same way.
"""
from __future__ import annotations

import json
import math
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from problems import grazing_unicycle
from risk_control.algorithms.gda import GDA
from risk_control.cli import evaluate as evaluation_run
from risk_control.io.checkpoint import load_checkpoint
from risk_control.training.state import SCALARS
from risk_control.training.loop import train
from risk_control.engines import weighted_gradient
from risk_control.evaluation import evaluate_policy
from risk_control.feedback import MLPFeedback
from risk_control.policy import Policy
from risk_control.risk import CVaR, Expectation, MeanCVaR, MeanUpperSemideviation, RiskMeasure, WorstCase
from risk_control.risk import Communicator, DistributedRisk
from risk_control.simulation import NoiseSource

ROOT = Path(__file__).resolve().parents[1]

F64 = torch.float64
N_PATHS = 63        # odd: the two shards differ in size (32 and 31 paths)
ALPHA = 0.2         # CVaR_0.2: ζ <= 5
ETA = 2e-4          # an SGD step that moves v by ~0.03 per iteration: collisions fall from 75 % to 8 %
BETA = 0.5          # costs spread over 0.4..23, so β J moves ζ by up to ~11: ζ hits both bounds 0 and 5
ITERATIONS = 4
N_EVAL = 1000       # evaluation paths: ~70 % of them collide with the grazing disc, so counts are informative
SEED, EVAL_SEED = 0, 7
RTOL = 1e-6         # the tolerance for float64 iterates
FAULT_ITERATION = 2
# every dual set the package knows, with αN < 1 for CVaR_0.01 (0.63 of a path in the tail)
RISKS = {"expectation": Expectation(), "cvar": CVaR(ALPHA), "cvar_tiny": CVaR(0.01), "worst": WorstCase(),
         "mean_cvar": MeanCVaR(0.5, 0.1), "semideviation": MeanUpperSemideviation(0.7)}


def _problem(feedback: str = "linear"):
    """The 20-step unicycle of test_gda's setup: one disc grazing the straight path, a nonzero gain;
    ``feedback="mlp"``: an MLP feedback instead, its output layer set off zero (every weight trains)."""
    system, policy = grazing_unicycle(steps=20)
    if feedback == "mlp":
        network = MLPFeedback(3, 1, system.horizon, hidden=4, depth=1, scale=0.5)
        with torch.no_grad():
            network.net[-1].weight.copy_(0.3 * torch.randn(3, 4, generator=torch.Generator().manual_seed(1),
                                                           dtype=F64))
        policy = Policy(policy.feedforward.detach(), policy.reference, system.horizon, feedback=network)
    return system, policy, NoiseSource.for_system(system, SEED)


def _projection_inputs() -> list[torch.Tensor]:
    """Vectors y (N,) to project: heavy ties (5 distinct values), Gaussian, and a constant."""
    gen = torch.Generator().manual_seed(3)
    ties = torch.randint(0, 5, (N_PATHS,), generator=gen).to(F64) * 0.7
    gauss = 10.0 * torch.randn(N_PATHS, generator=gen, dtype=F64)
    return [ties, gauss, torch.full((N_PATHS,), 2.5, dtype=F64), ties * 3.0 + 1e6]


def _run_gda(comm: Communicator, fault: str | None = None, feedback: str = "linear") -> list[dict]:
    """ITERATIONS GDA steps on this rank's shard; per iteration the parameters, the global ζ
    and costs (gathered) and the scalars."""
    system, policy, source = _problem(feedback)
    start, stop = comm.shard(N_PATHS)
    noise = source.increments(start, stop)
    gda = GDA(policy, torch.optim.SGD(policy.parameters(), lr=ETA), CVaR(ALPHA), stop - start, beta=BETA,
              communicator=comm)
    trace = []
    for it in range(ITERATIONS):
        if fault and comm.rank == 1 and it == FAULT_ITERATION:
            print(f"fault at {time.time():.3f}", flush=True)  # the test's clock starts here, after start-up
            if fault == "raise":
                raise RuntimeError(f"injected fault on rank 1 at iteration {it}")
            if fault == "stop":  # a stopped process: it cannot even take torchrun's SIGTERM
                os.kill(os.getpid(), signal.SIGSTOP)
            time.sleep(300)  # "hang": a stuck rank; the peer's collective must time out
        step = gda.step(lambda w: weighted_gradient(system, policy, noise, w))
        trace.append({"scalars": step.scalars(), "zeta": comm.all_gather(gda.zeta),
                      "costs": comm.all_gather(step.costs),
                      **{name: p.detach().clone() for name, p in policy.named_parameters()}})
        print(f"rank {comm.rank} finished iteration {it}", flush=True)
    return trace


def _risk_checks(comm: Communicator) -> dict:
    """Every risk's global project / value / argmax on the projection inputs, gathered."""
    start, stop = comm.shard(N_PATHS)
    out = {}
    for name, risk in RISKS.items():
        wrapped = DistributedRisk(risk, comm)
        for i, y in enumerate(_projection_inputs()):
            shard = y[start:stop]
            out[name, i] = {"project": comm.all_gather(wrapped.project(shard)), "value": wrapped.value(shard),
                            "argmax": comm.all_gather(wrapped.argmax(shard))}
    return out


def _evaluation_collisions(comm: Communicator) -> int:
    """Collisions on N_EVAL fresh paths, each rank simulating its shard, counts all-reduced."""
    system, policy, _ = _problem()
    start, stop = comm.shard(N_EVAL)
    local = evaluate_policy(system, policy, n_paths=stop - start, start=start, seed=EVAL_SEED, chunk_size=200)
    return int(comm.all_reduce_sum_(torch.tensor([local.collisions]))[0])


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def _worker(mode: str, out: Path) -> None:
    # as scripts/train.py does: SIGTERM (torchrun tearing the job down) raises KeyboardInterrupt,
    # which only fires once a blocking collective returns: the faults must not hang on it
    signal.signal(signal.SIGTERM, _interrupt)
    timeout = 3.0 if mode in ("hang", "stop") else 60.0  # "hang", "stop" test the collective timeout itself
    with Communicator.from_env(backend="gloo", timeout_s=timeout, device="cpu") as comm:
        result = {"world_size": comm.world_size, "shard": comm.shard(N_PATHS)}
        result["trace"] = _run_gda(comm, fault=None if mode == "agree" else mode)
        if mode == "agree":  # every parameter of a network feedback is all-reduced too
            result["trace_mlp"] = _run_gda(comm, feedback="mlp")
        result["risks"] = _risk_checks(comm)
        result["collisions"] = _evaluation_collisions(comm)
        if comm.is_main:
            torch.save(result, out / "rank0.pt")


# ------------------------------------------------------------------------- launching
def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _launch(script: Path | list[str], *args: str, cwd: Path | None = None,
            timeout: float = 120.0) -> subprocess.CompletedProcess:
    """``torchrun --nproc_per_node=2 script args`` on loopback (``script`` may be torchrun's
    ``["-m", module, ...]``)."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "GLOO_SOCKET_IFNAME": "lo", "PYTHONFAULTHANDLER": "1"}
    program = [str(script)] if isinstance(script, Path) else script
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--master_addr=127.0.0.1",
           f"--master_port={_free_port()}", *program, *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env, cwd=cwd)


def _torchrun(mode: str, out: Path) -> subprocess.CompletedProcess:
    """Run ``_worker(mode, out)`` on 2 local processes."""
    return _launch(Path(__file__).resolve(), mode, str(out))


@pytest.fixture(scope="module")
def two_ranks(tmp_path_factory) -> dict:
    out = tmp_path_factory.mktemp("dist")
    done = _torchrun("agree", out)
    if done.returncode != 0:  # one retry: _free_port's port can be taken between bind and launch
        done = _torchrun("agree", out)
    assert done.returncode == 0, done.stderr[-3000:]
    return torch.load(out / "rank0.pt", weights_only=False)


def _close(a: torch.Tensor, b: torch.Tensor, rtol: float = RTOL) -> bool:
    """|a − b| <= rtol · max|b| elementwise: relative to the vector's scale, as ζ has zeros."""
    return a.shape == b.shape and bool(((a - b).abs() <= rtol * b.abs().max().clamp(min=1e-300)).all())


# ------------------------------------------------------------------ multi-process tests
def test_sharded_gda_iterates_equal_one_process(two_ranks):
    """2 gloo ranks (32 + 31 paths) take the same GDA steps as one process over all 63:
    policy parameters, the gathered ζ and costs, and every reported scalar agree to 1e-6
    relative in float64 at every iteration; and ζ is non-trivial (some at 1/α, not all)."""
    assert two_ranks["world_size"] == 2 and two_ranks["shard"] == (0, 32)
    single = _run_gda(Communicator())
    assert len(two_ranks["trace"]) == len(single) == ITERATIONS
    for it, (dist_it, one_it) in enumerate(zip(two_ranks["trace"], single)):
        for key in ("feedforward", "feedback.gain", "zeta", "costs"):
            assert _close(dist_it[key], one_it[key]), (it, key)
        for key, value in one_it["scalars"].items():
            assert dist_it["scalars"][key] == pytest.approx(value, rel=RTOL, abs=1e-12), (it, key)
    at_bound = int((single[-1]["zeta"] >= 1 / ALPHA - 1e-9).sum())
    assert 0 < at_bound < N_PATHS and single[-1]["scalars"]["step_norm"] > 0


def test_sharded_gda_with_an_mlp_feedback_equals_one_process(two_ranks):
    """With an MLP feedback, 2 ranks take one process's steps too: every network weight, ζ and the
    costs agree to 1e-6 relative at every iteration, and every weight moved."""
    single = _run_gda(Communicator(), feedback="mlp")
    names = [name for name in single[0] if name.startswith("feedback.")]
    assert len(names) == 4  # two layers' weights and biases
    for it, (dist_it, one_it) in enumerate(zip(two_ranks["trace_mlp"], single)):
        for key in ("feedforward", "zeta", "costs", *names):
            assert _close(dist_it[key], one_it[key]), (it, key)
    initial = dict(_problem("mlp")[1].named_parameters())
    assert all(not torch.equal(single[-1][name], initial[name]) for name in names)


@pytest.mark.parametrize("name", list(RISKS))
def test_collective_risk_maths_equals_local(two_ranks, name):
    """For every risk measure and inputs with heavy ties: the collective projection equals the
    local exact projection to rounding (the projection is unique, ties or not); the collective
    value equals the local value; the collective argmax lies in the dual set (bounds, mean 1)
    and attains the value, E[ζ* z] = ρ(z)."""
    risk = RISKS[name]
    for i, y in enumerate(_projection_inputs()):
        got = two_ranks["risks"][name, i]
        scale = 1.0 + float(y.abs().max())  # rounding of τ grows with |y|
        assert (got["project"] - risk.project(y)).abs().max() <= 1e-12 * scale, i
        assert float(got["value"]) == pytest.approx(float(risk.value(y)), rel=1e-12, abs=1e-12 * scale), i
        zeta = got["argmax"]
        assert float(zeta.mean()) == pytest.approx(1.0, abs=1e-12), i
        assert float(zeta.min()) >= risk.lower_bound - 1e-12 and float(zeta.max()) <= risk.upper_bound + 1e-12, i
        assert float((zeta * y).mean()) == pytest.approx(float(risk.value(y)), rel=1e-12, abs=1e-12 * scale), i


def test_sharded_evaluation_counts_equal_one_process(two_ranks):
    """Collision counts over 1000 fresh paths, 500 per rank and all-reduced, equal the
    single-process count exactly (the noise of a path depends only on (seed, index))."""
    system, policy, _ = _problem()
    single = evaluate_policy(system, policy, n_paths=N_EVAL, seed=EVAL_SEED, chunk_size=300)
    assert 0 < single.collisions < N_EVAL
    assert two_ranks["collisions"] == single.collisions


# torchrun's grace between the SIGTERM to the remaining ranks and a SIGKILL (torch's default)
TORCHRUN_GRACE_S = 30.0


# the default suite injects the raise; hang and stop (SIGSTOP, 45 s) end through the same watchdog, under -m slow
@pytest.mark.parametrize("mode", ["raise", pytest.param("hang", marks=pytest.mark.slow),
                                  pytest.param("stop", marks=pytest.mark.slow)])
def test_one_failed_rank_ends_the_job(tmp_path, mode):
    """Rank 1 raises, hangs, or is stopped (SIGSTOP) at iteration 2 while rank 0 waits in a
    collective: the launcher exits non-zero instead of hanging, within the README's bound of the
    collective timeout (3 s here) + torchrun's 30 s grace, + 10 s of slack. Only the stopped rank needs
    the grace: it cannot act on torchrun's SIGTERM and is killed when the grace ends. The time
    counts from the fault, which rank 1 prints, so that a slow start-up on a loaded machine does
    not count. (The 120 s subprocess timeout is only a guard.)"""
    done = _torchrun(mode, tmp_path)
    ended = time.time()
    assert done.returncode != 0
    log = done.stdout + done.stderr
    fault = re.search(r"fault at (\d+\.\d+)", log)
    assert fault, log[-3000:]
    assert ended - float(fault.group(1)) < 3.0 + TORCHRUN_GRACE_S + 10.0, ended - float(fault.group(1))
    assert f"rank 0 finished iteration {FAULT_ITERATION - 1}" in log  # the job was running when it failed
    assert f"rank 0 finished iteration {FAULT_ITERATION}" not in log
    if mode == "raise":
        assert "injected fault on rank 1" in log
    assert not (tmp_path / "rank0.pt").exists()


# ------------------------------------------------------ end to end: the two scripts
# float64 so that 1e-6 is meaningful; 63 paths (32 + 31); β = 0.5 moves ζ off 1; one thread, as torchrun's ranks.
TINY = ["system.steps=20", "scenarios.n_paths=63", "algorithm.iterations=4", "algorithm.beta=0.5",
        "logging.figure_every=2", "logging.checkpoint_every=3", "logging.interval=2", "logging.n_trajectories=10",
        "logging.progress=false", "reference.iterations=30", "scenarios.dtype=float64", "scenarios.device=cpu",
        "logging.num_threads=1"]
TINY_EVAL = ["n_paths=400", "inflation_n_paths=200", "inflations=[0,0.1]", "n_trajectories=5", "progress=false",
             "device=cpu"]


def _compose(name: str, overrides: list[str]):
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return compose(name, overrides=overrides)


def _train_2(tmp: Path, name: str, *extra: str) -> Path:
    run_dir = tmp / name
    done = _launch(ROOT / "scripts" / "train.py", *TINY, *extra, f"output_dir={run_dir}",
                   f"hydra.run.dir={run_dir}", cwd=tmp)
    assert done.returncode == 0, done.stderr[-3000:]
    return run_dir


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> dict:
    """One-process and 2-process runs of scripts/train.py, and a 2-process resume from last.pt (iteration 3)."""
    tmp = tmp_path_factory.mktemp("train")
    single = train(_compose("train", [*TINY, f"output_dir={tmp / 'one'}"]))
    two = _train_2(tmp, "two")
    resumed = _train_2(tmp, "resumed", f"resume={two / 'checkpoints' / 'last.pt'}")
    return {"one": single.run_dir, "two": two, "resumed": resumed, "tmp": tmp}


def _assert_same_run(got: dict, want: dict) -> None:
    for key in ("feedforward", "feedback.gain"):
        assert _close(got["policy"][key], want["policy"][key]), key
    assert _close(got["zeta"], want["zeta"])
    for key in SCALARS:
        assert got["history"][key] == pytest.approx(want["history"][key], rel=RTOL, abs=1e-12), key
    for key, value in want["metrics"].items():
        assert got["metrics"][key] == pytest.approx(value, rel=RTOL), key


def test_torchrun_training_equals_one_process(trained):
    """``torchrun --nproc_per_node=2 scripts/train.py`` ends where one process does: the final
    checkpoint's (v, Λ), the gathered ζ (N,), every iteration's scalars and the final figures
    agree to 1e-6 relative in float64; ζ moved off 1; rank 0 alone wrote TensorBoard."""
    one, two = (load_checkpoint(trained[k]) for k in ("one", "two"))
    assert two["world_size"] == 2 and two["iteration"] == one["iteration"] == 4
    assert two["zeta"].shape == (63,) and float((two["zeta"] - 1).abs().max()) > 0.5
    _assert_same_run(two, one)
    assert len(list((trained["two"] / "tb").glob("events.out.tfevents.*"))) == 1


@pytest.mark.slow  # the same run as test_torchrun_training_equals_one_process, through the installed entry point
def test_torchrun_module_entry_point_equals_one_process(trained):
    """``torchrun --nproc_per_node=2 -m risk_control train``, as the README gives it for an
    installed package, from a folder outside the checkout: the same run as one process."""
    outside = trained["tmp"] / "elsewhere"
    outside.mkdir()
    run_dir = outside / "run"
    done = _launch(["-m", "risk_control", "train"], *TINY, f"output_dir={run_dir}", f"hydra.run.dir={run_dir}",
                   cwd=outside)
    assert done.returncode == 0, done.stderr[-3000:]
    got = load_checkpoint(run_dir)
    assert got["world_size"] == 2
    _assert_same_run(got, load_checkpoint(trained["one"]))


def test_torchrun_resume_continues_the_same_run(trained):
    """A 2-process run resumed from the 2-process last.pt (iteration 3) reaches the same
    iteration-4 checkpoint as one uninterrupted process: the checkpoint holds all the state."""
    assert load_checkpoint(trained["two"] / "checkpoints" / "last.pt")["iteration"] == 3
    _assert_same_run(load_checkpoint(trained["resumed"]), load_checkpoint(trained["one"]))


CONSTRAINED = ["constraint=collision", "constraint.probability=0.1"]   # about 6 of the 63 paths in its tail


def test_torchrun_training_under_the_chance_constraint_equals_one_process(tmp_path):
    """Under constraint=collision the 2-process run ends where one process does: (v, Λ), ζ and the
    gathered ξ (N,) to 1e-6 relative, μ and the penalty scale c, every iteration's scalars and
    the constraint's TensorBoard series; the constraint acted (μ > 0 at some iteration)."""
    single = train(_compose("train", [*TINY, *CONSTRAINED, f"output_dir={tmp_path / 'one'}"]))
    two = load_checkpoint(_train_2(tmp_path, "two", *CONSTRAINED))
    one = load_checkpoint(single.run_dir)
    assert two["world_size"] == 2 and two["constraint"]["xi"].shape == (63,)
    _assert_same_run(two, one)
    assert _close(two["constraint"]["xi"], one["constraint"]["xi"])
    for key in ("mu", "scale"):
        assert two["constraint"][key] == pytest.approx(one["constraint"][key], rel=RTOL, abs=1e-12), key
    series = {}
    for name in ("one", "two"):
        acc = EventAccumulator(str(tmp_path / name / "tb"))
        acc.Reload()
        series[name] = {tag: [e.value for e in acc.Scalars(f"train/{tag}")]
                        for tag in ("constraint_mu", "constraint_cvar", "constraint_margin_rate")}
    for tag, values in series["one"].items():
        assert series["two"][tag] == pytest.approx(values, rel=RTOL, abs=1e-12), tag
    assert max(series["one"]["constraint_mu"]) > 0


def test_torchrun_evaluation_counts_equal_one_process(trained):
    """``torchrun --nproc_per_node=2 scripts/evaluate.py``: the collision counts (400 paths, and
    200 per inflation level) equal one process's exactly, the mean cost to float32 rounding. The
    discs +10 % make some paths collide, so equal counts are not two zeros."""
    tmp, checkpoint = trained["tmp"], trained["one"]
    (one,) = evaluation_run.evaluate(_compose("evaluate", [*TINY_EVAL, f"checkpoint={checkpoint}",
                                                   f"output_dir={tmp / 'eval_one'}"]))["results"].values()
    done = _launch(ROOT / "scripts" / "evaluate.py", *TINY_EVAL, f"checkpoint={checkpoint}",
                   f"output_dir={tmp / 'eval_two'}", f"hydra.run.dir={tmp / 'eval_two'}", cwd=tmp)
    assert done.returncode == 0, done.stderr[-3000:]
    (two,) = json.loads((tmp / "eval_two" / "results.json").read_text())["results"].values()
    assert 0 < one["inflation"][-1]["collisions"] < 200   # seen: 17 of 200 at +10 %
    assert two["evaluation"]["collisions"] == one["evaluation"]["collisions"]
    assert [r["collisions"] for r in two["inflation"]] == [r["collisions"] for r in one["inflation"]]
    # the gathered costs are float32 copies of float64 costs: relative rounding 6e-8
    assert two["evaluation"]["mean_cost"]["estimate"] == pytest.approx(one["evaluation"]["mean_cost"]["estimate"],
                                                                       rel=1e-6)


# ------------------------------------------------------------- a signal to a 2-rank training
# A budget no test waits for, a checkpoint every iteration: the signal always lands mid-run.
ENDLESS = [*TINY, "algorithm.iterations=1000000", "algorithm.stopping.window=0", "logging.figure_every=null",
           "logging.checkpoint_every=1"]


def _wait_for(path: Path, procs: list[subprocess.Popen], timeout: float = 90.0) -> None:
    began = time.perf_counter()
    while not path.exists():
        assert all(p.poll() is None for p in procs), "a rank ended before the run began"
        assert time.perf_counter() - began < timeout, f"no {path} after {timeout} s"
        time.sleep(0.2)


def _train_args(run_dir: Path) -> list[str]:
    return [str(ROOT / "scripts" / "train.py"), *ENDLESS, f"output_dir={run_dir}", f"hydra.run.dir={run_dir}"]


# slow: the default suite stops a 2-rank job through the launcher (the next test), which forwards the signal
@pytest.mark.slow
@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_every_rank_stopped_by_a_signal_exits_with_the_shells_status(tmp_path, signum):
    """Both ranks of a 2-process training (started as torchrun starts them: RANK, WORLD_SIZE and
    the master's address in the environment) get the signal torchrun forwards. Each finishes its
    iteration, they agree to stop, rank 0 writes last.pt, and each exits 128 + signum (130, 143)."""
    run_dir, port = tmp_path / "run", _free_port()
    procs = []
    for rank in range(2):
        env = {**os.environ, "OMP_NUM_THREADS": "1", "GLOO_SOCKET_IFNAME": "lo", "MASTER_ADDR": "127.0.0.1",
               "MASTER_PORT": str(port), "WORLD_SIZE": "2", "RANK": str(rank), "LOCAL_RANK": str(rank),
               "LOCAL_WORLD_SIZE": "2"}
        procs.append(subprocess.Popen([sys.executable, *_train_args(run_dir)], cwd=tmp_path, env=env,
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    try:
        _wait_for(run_dir / "checkpoints" / "last.pt", procs)
        for p in procs:
            p.send_signal(signum)
        codes = [p.wait(timeout=60) for p in procs]
    finally:
        for p in procs:
            p.kill()
    assert codes == [128 + signum] * 2, [p.stderr.read()[-2000:] for p in procs]
    record = load_checkpoint(run_dir / "checkpoints" / "last.pt")
    assert record["interrupted"] and record["world_size"] == 2 and record["iteration"] >= 1


def test_a_signal_to_the_launcher_ends_the_job_with_the_shells_status(tmp_path):
    """``python -m risk_control.cli.launch`` (torchrun's arguments): SIGTERM to it reaches both ranks,
    which stop after an iteration and keep last.pt; the job exits 143 (torchrun's own status is 1)
    with one line, no traceback, and resume= goes on from last.pt."""
    run_dir = tmp_path / "run"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "GLOO_SOCKET_IFNAME": "lo"}
    launcher = subprocess.Popen([sys.executable, "-m", "risk_control.cli.launch", "--nproc_per_node=2",
                                 "--master_addr=127.0.0.1", f"--master_port={_free_port()}", *_train_args(run_dir)],
                                cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for(run_dir / "checkpoints" / "last.pt", [launcher])
        launcher.send_signal(signal.SIGTERM)
        out, err = launcher.communicate(timeout=60)
    finally:
        launcher.kill()
    assert launcher.returncode == 143, err[-2000:]
    assert "stopped by SIGTERM" in err and "Traceback" not in err, err[-3000:]
    assert "rank 1 of 2 interrupted" in out + err
    stopped = load_checkpoint(run_dir / "checkpoints" / "last.pt")
    assert stopped["interrupted"] and stopped["world_size"] == 2
    done = _launch(ROOT / "scripts" / "train.py", *TINY, f"algorithm.iterations={stopped['iteration'] + 1}",
                   f"resume={run_dir}", "allow_config_change=true", f"hydra.run.dir={tmp_path / 'resumed'}",
                   cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    assert load_checkpoint(run_dir / "checkpoints" / "final.pt")["iteration"] == stopped["iteration"] + 1


# ----------------------------------------------------------------- single-process tests
def test_shards_partition_the_paths():
    """Shards are contiguous, in rank order, cover 0..N−1 once and differ in size by at most 1."""
    for world, n in [(1, 5), (2, 63), (3, 10), (4, 4), (7, 100)]:
        shards = [Communicator(rank, world).shard(n) for rank in range(world)]
        assert shards[0][0] == 0 and shards[-1][1] == n
        assert all(a[1] == b[0] for a, b in zip(shards, shards[1:]))
        sizes = [stop - start for start, stop in shards]
        assert max(sizes) - min(sizes) <= 1 and min(sizes) >= 1
    assert Communicator(1, 2).shard(63) == (32, 63)  # the first N mod K ranks take the extra path


def test_ranks_agree_to_stop_even_when_the_signal_lands_during_the_vote():
    """The stop vote is one all-reduce of each rank's flag. A signal that reaches this rank while
    the all-reduce is in flight (after its 0 was sent; the peers saw 0 too) must not make this
    rank stop alone: it answers with the reduced flag, like its peers, and stops at the next vote."""
    from risk_control.training.signals import GracefulStop
    from risk_control.training.signals import stop_requested

    stop = GracefulStop()

    class Voting:  # a 2-rank vote whose peer has no signal
        distributed, device = True, "cpu"

        def __init__(self):
            self.sent = []

        def all_reduce_max(self, tensor):
            self.sent.append(int(tensor[0]))
            if len(self.sent) == 1:
                stop.signum = signal.SIGTERM    # the signal lands mid-collective
            return tensor.clone()               # the peer's 0 does not raise the max

    comm = Voting()
    assert stop_requested(stop, comm) is False            # the vote said 0: go on with the peer
    assert stop_requested(stop, comm) is True             # the next vote carries the signal
    assert comm.sent == [0, int(signal.SIGTERM)] and stop.signum == signal.SIGTERM


def test_single_process_is_the_local_code(monkeypatch):
    """Without torchrun's WORLD_SIZE, from_env is a 1-process no-op communicator, and
    DistributedRisk and GDA with it give bitwise the results of the plain code."""
    monkeypatch.delenv("WORLD_SIZE", raising=False)
    comm = Communicator.from_env(device="cpu")
    assert comm.world_size == 1 and comm.is_main and comm.shard(9) == (0, 9)
    y = _projection_inputs()[1]
    for risk in RISKS.values():
        wrapped = DistributedRisk(risk, comm)
        assert torch.equal(wrapped.project(y), risk.project(y)) and torch.equal(wrapped.argmax(y), risk.argmax(y))
        assert torch.equal(wrapped.value(y), risk.value(y)) and wrapped.name == risk.name
        assert (wrapped.lower_bound, wrapped.upper_bound) == (risk.lower_bound, risk.upper_bound)
    plain, with_comm = _run_gda(Communicator())[-1], _run_gda_plain()[-1]
    assert torch.equal(plain["feedforward"], with_comm["feedforward"]) and torch.equal(plain["zeta"], with_comm["zeta"])
    assert plain["scalars"] == with_comm["scalars"]


def _run_gda_plain() -> list[dict]:
    """_run_gda without any communicator (GDA's default)."""
    system, policy, source = _problem()
    noise = source.increments(0, N_PATHS)
    gda = GDA(policy, torch.optim.SGD(policy.parameters(), lr=ETA), CVaR(ALPHA), N_PATHS, beta=BETA)
    trace = []
    for _ in range(ITERATIONS):
        step = gda.step(lambda w: weighted_gradient(system, policy, noise, w))
        trace.append({"scalars": step.scalars(), "feedforward": policy.feedforward.detach().clone(),
                      "zeta": gda.zeta.clone()})
    return trace


def test_bad_inputs_raise_clear_errors():
    """Each bad input names the value and what was expected."""
    with pytest.raises(ValueError, match="n_paths=1 must be an integer >= world_size=2"):
        Communicator(0, 2).shard(1)
    with pytest.raises(ValueError, match="0 <= rank < world_size"):
        Communicator(2, 2)
    with pytest.raises(ValueError, match="backend='mpi'"):
        Communicator.from_env(backend="mpi")
    with pytest.raises(ValueError, match="timeout_s=0"):
        Communicator.from_env(timeout_s=0)

    class Odd(RiskMeasure):
        name, lower_bound, upper_bound = "odd", 0.0, math.inf
        _value = _project = _argmax = lambda self, z: z

    with pytest.raises(ValueError, match="no collective version of Odd"):
        DistributedRisk(Odd(), Communicator(0, 2))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_single_process(monkeypatch):
    """On CUDA, from_env picks the GPU and the wrapped risk keeps tensors there."""
    monkeypatch.delenv("WORLD_SIZE", raising=False)
    comm = Communicator.from_env(device="auto")
    assert comm.device.type == "cuda"
    y = _projection_inputs()[1].to(comm.device)
    zeta = DistributedRisk(CVaR(ALPHA), comm).project(y)
    assert zeta.device == y.device and torch.allclose(zeta.cpu(), CVaR(ALPHA).project(y.cpu()))


if __name__ == "__main__":  # a torchrun worker: python tests/test_distributed.py <mode> <out dir>
    _worker(sys.argv[1], Path(sys.argv[2]))
