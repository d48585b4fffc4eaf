"""benchmarks/benchmark.py, run as a command on a tiny size: its evaluation section's rows do the
work they name, the table prints whichever sections were measured, and the parser checks the
sections.

Timings are never asserted (a slow machine must not fail a test): the rows are checked for
the work they do, the table for what it reports.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "benchmark.py"
PATHS, CHUNK = 3000, 1000


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=600, env={**os.environ, "OMP_NUM_THREADS": "1"})


@pytest.fixture(scope="module")
def evaluation(tmp_path_factory):
    """An evaluation-only run (--sections evaluation) of the open loop on 20 steps: its JSON and stdout."""
    out = tmp_path_factory.mktemp("benchmark") / "bench.json"
    proc = _run("--sections", "evaluation", "--quick", "--open-loop", "--steps", "20", "--threads", "1",
                "--eval-paths", str(PATHS), "--eval-chunk", str(CHUNK), "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    return json.loads(out.read_text()), proc.stdout


def test_every_simulating_row_counts_the_same_collisions(evaluation):
    """The project's row (evaluate_policy's chunk_rollouts, without the statistics), simulate and
    the plain loop over the system's methods count the same collisions on the same fresh paths;
    the open loop makes some of them collide, so the check is not vacuous. The noise rows simulate
    nothing."""
    results, _ = evaluation
    rates = results["evaluation"]["collision_rate"]
    assert results["open_loop"] and results["evaluation"]["paths"] == PATHS
    assert rates["adjoint"] > 0
    assert rates["autograd"] == rates["adjoint"] and rates["plain"] == rates["adjoint"]
    assert rates["noise"] == rates["noise_workers"] == 0.0


def test_the_table_prints_the_sections_that_were_measured(evaluation):
    """An evaluation-only run prints its rows, each share of the noise rates and the ratio to the
    plain loop; the sections not measured are left out, not a KeyError."""
    results, stdout = evaluation
    table = results["table"]
    assert table in stdout
    workers = results["evaluation"]["workers"]
    assert f"evaluation, N = {PATHS} in chunks of {CHUNK}, {workers} worker(s)" in table
    assert "training, N =" not in table and "training memory" not in table
    project = next(line for line in table.splitlines() if "evaluate_policy's chunk_rollouts" in line)
    assert "of the noise rate, " in project and "of the workers' noise rate)" in project
    assert "×" in project  # vs the plain loop


def test_the_sections_are_checked_by_the_parser():
    """--sections takes training, evaluation, memory and reference only: another name exits with usage
    code 2 and one line naming it and the choices."""
    proc = _run("--sections", "speed")
    assert proc.returncode == 2
    message = proc.stderr.strip().splitlines()[-1]
    assert "--sections: invalid choice: 'speed'" in message  # the choices' quoting varies with Python
    assert all(name in message for name in ("training", "evaluation", "memory"))


def _load(name: str, path: Path):
    """A benchmarks/ script imported as a module (the folder is no package)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_jax_peer_computes_the_projects_costs_and_gradients():
    """benchmarks/jax_peer.py, the small_n section's second implementation, on the adjoint engine's
    increments and weights (N = 64, S = 50): its per-path costs and both gradients (v and Λ) agree with
    the engine's to 1e-4 relative in float32, and to 1e-10 in float64 (jax's x64 mode)."""
    jax = pytest.importorskip("jax")
    import torch

    if hasattr(jax, "enable_x64"):  # jax >= 0.8; before, the experimental context manager
        enable_x64 = jax.enable_x64
    else:
        from jax.experimental import enable_x64

    from risk_control.policy import Policy
    from risk_control.simulation import NoiseSource
    from risk_control.systems import Astrobee

    bench = _load("benchmark_script", SCRIPT)
    peer_module = _load("jax_peer", ROOT / "benchmarks" / "jax_peer.py")
    steps, n_paths = 50, 64
    system, policy = bench.make_problem(steps)
    for dtype, tolerance in ((torch.float32, 1e-4), (torch.float64, 1e-10)):
        if dtype == torch.float64:
            system = Astrobee(steps=steps).to(dtype)
            policy = Policy(policy.feedforward.detach().to(dtype), policy.reference.to(dtype), system.horizon,
                            gain=policy.gain.detach().to(dtype))
        noise = NoiseSource.for_system(system, bench.TRAIN_SEED).increments(0, n_paths, dtype=dtype)
        weights = bench.make_weights(n_paths).to(dtype)
        with enable_x64(dtype == torch.float64):
            peer = peer_module.Peer(system, policy, noise, weights)
            agreement = bench.peer_agreement(peer, system, policy, noise, weights)
            (_, costs), grads = peer()
        assert str(costs.dtype) == str(dtype).removeprefix("torch.") and len(grads) == 2
        assert max(agreement.values()) < tolerance, (dtype, agreement)
        assert float(policy.gain.grad.abs().sum()) > 0  # the engine's gradient is there to compare


def test_the_whole_run_rows_read_the_trainers_own_summary(tmp_path):
    """benchmarks/whole_runs.py reads the iterations and the trainer's seconds from the closing
    summary a run prints: its pattern matches a real summary, with the run's own numbers."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        import whole_runs
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))
    from risk_control import compose_train, train

    result = train(compose_train(["scenarios.n_paths=32", "algorithm.iterations=3", "system.steps=20",
                                  "logging.progress=false", "logging.figure_every=null", f"output_dir={tmp_path}"]))
    found = whole_runs.SUMMARY.search(result.summary())
    assert found is not None, result.summary()
    assert int(found[1]) == result.iterations == 3 and float(found[2]) == pytest.approx(result.wall_time_s, abs=0.05)


@pytest.mark.slow
def test_the_runs_section_times_the_three_user_runs(tmp_path):
    """--sections runs --quick: the three runs (the unicycle and Astrobee commands on 256 paths and
    20 iterations, the README snippet's 40) each in a fresh process, with their iterations read back."""
    out = tmp_path / "runs.json"
    proc = _run("--sections", "runs", "--quick", "--threads", "1", "--out", str(out))
    assert proc.returncode == 0, proc.stderr[-2000:]
    section = json.loads(out.read_text())["runs"]
    assert [r["iterations"] for r in section["rows"]] == [20, 20, 40]
    assert section["startup_s"] > 0 and all(r["wall_s"] > r["training_s"] > 0 for r in section["rows"])
    assert "| README Python snippet |" in proc.stdout
