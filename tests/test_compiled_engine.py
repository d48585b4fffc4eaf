"""Tests of risk_control.engines.compiled: the torch.compile'd blocks of steps give the eager
engines' rollout and gradient, to 1e-12 in float64 and 1e-6 in float32, on both presets, on user
systems with no fast method (state-dependent noise included), with a gain schedule, a network
feedback and control limits; one graph serves every block; the compile is logged and cached.

The block is shortened to one step here (the module's ``BLOCK``): a graph's compile time grows
with its length, and the code path is the same. Each configuration is a fresh compile (8–25 s
here), so the default suite runs one of each kind (a preset in float64, the other in float32, a
user system with state-dependent noise); ``-m slow`` runs the rest.
"""
import os
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

from risk_control.engines import ENGINE_REGISTRY, weighted_gradient
from risk_control.engines import compiled
from risk_control.engines.adjoint import adjoint_gradient
from risk_control.engines.reverse import reverse_gradient
from risk_control.feedback import MLPFeedback, TimeVaryingFeedback
from risk_control.policy import Policy
from risk_control.io.checkpoint import load_checkpoint
from risk_control.io.reference_cache import CACHE_ENV
from risk_control.simulation import NoiseSource
from risk_control.training.loop import train

from problems import DiagonalPendulum, GeneralPendulum, preset_problem

F64, F32 = torch.float64, torch.float32
STEPS, N_PATHS, BLOCK = 40, 32, 1   # 40 blocks of one step: one graph per configuration


@pytest.fixture(autouse=True)
def short_block(monkeypatch):
    monkeypatch.setattr(compiled, "BLOCK", BLOCK)


def _weights(dtype):
    return (0.5 + torch.rand(N_PATHS, generator=torch.Generator().manual_seed(7), dtype=F64)).to(dtype)


def _relative(a, b):
    return float((a - b).detach().norm() / b.detach().norm())


def _assert_agrees(system, policy, noise, rtol, scheme="euler"):
    """compiled_gradient against the reverse engine (autograd through simulate) and the adjoint."""
    weights = _weights(noise.dtype)
    got, grads = compiled.compiled_gradient(system, policy, noise, weights, scheme)
    for engine in (reverse_gradient, adjoint_gradient):
        expected, expected_grads = engine(system, policy, noise, weights, scheme)
        assert _relative(got.costs, expected.costs) <= rtol, engine.__name__
        assert _relative(got.running, expected.running) <= rtol, engine.__name__
        assert torch.equal(got.collided, expected.collided), engine.__name__
        for mine, theirs in zip(grads, expected_grads):
            assert _relative(mine, theirs) <= rtol, (engine.__name__, _relative(mine, theirs))
    return got


def _preset(name, dtype, seed=0):
    system, policy = preset_problem(name, F64, seed=seed, steps=STEPS)
    noise = NoiseSource.for_system(system, seed).increments(0, N_PATHS, dtype=F64)
    return system.to(dtype), policy.to(dtype), noise.to(dtype)


SLOW = pytest.mark.slow


@pytest.mark.parametrize("name, dtype, rtol, block", [("astrobee", F64, 1e-12, 1), ("unicycle", F32, 1e-6, 3),
                                                      pytest.param("unicycle", F64, 1e-12, 1, marks=SLOW),
                                                      pytest.param("astrobee", F32, 1e-6, 1, marks=SLOW)])
def test_compiled_equals_the_eager_engines_on_presets(name, dtype, rtol, block, monkeypatch):
    """Costs, collisions and ∂/∂(v, Λ) of both presets, a constant gain, paths that do and do not
    collide: the compiled blocks give the eager engines' numbers. Blocks of 3 steps over 40 (13
    of them and a last one of 1, two graphs) exercise the steps inside a block and the remainder."""
    monkeypatch.setattr(compiled, "BLOCK", block)
    system, policy, noise = _preset(name, dtype)
    rollout = _assert_agrees(system, policy, noise, rtol)
    assert 0 < int(rollout.collided.sum()) < N_PATHS   # both kinds of path are exercised


@pytest.mark.parametrize("system_class, scheme", [(DiagonalPendulum, "euler"),
                                                   pytest.param(DiagonalPendulum, "milstein", marks=SLOW),
                                                   pytest.param(GeneralPendulum, "euler", marks=SLOW)])
def test_compiled_on_user_systems_with_state_dependent_noise(system_class, scheme):
    """A user system with drift and diffusion only, and σ(x) diagonal or general: the diffusion
    term (Milstein's correction, a forward-mode derivative, included) is traced into the block,
    and its derivative reaches the gradient (1e-12, float64)."""
    system = system_class(steps=STEPS)
    gen = torch.Generator().manual_seed(1)
    policy = Policy(0.5 * torch.randn(STEPS, 1, generator=gen, dtype=F64),
                    0.1 * torch.randn(STEPS + 1, 2, generator=gen, dtype=F64), system.horizon,
                    gain=torch.tensor([[-0.8, -0.4]], dtype=F64))
    noise = NoiseSource.for_system(system, 1).increments(0, N_PATHS, dtype=F64)
    _assert_agrees(system, policy, noise, 1e-12, scheme)


@SLOW
@pytest.mark.parametrize("kind", ["schedule", "network"])
def test_compiled_with_a_gain_schedule_and_a_network_feedback(kind):
    """Λ(t_k) of a time-varying feedback (mapped back to its knots by autograd), and an MLP
    feedback traced into the block as it is: both give the eager gradient (1e-12, float64)."""
    system, policy, noise = _preset("unicycle", F64, seed=2)
    n, m = system.state_dim, system.control_dim
    if kind == "schedule":
        feedback = TimeVaryingFeedback(n, m, system.horizon, segments=3, dtype=F64)
        with torch.no_grad():
            feedback.gains.copy_(policy.gain * (1 + 0.2 * torch.randn(feedback.gains.shape, dtype=F64,
                                                                       generator=torch.Generator().manual_seed(3))))
    else:
        feedback = MLPFeedback(n, m, system.horizon, hidden=4, seed=3, dtype=F64)
        with torch.no_grad():
            feedback.net[-1].weight.normal_(0, 0.1, generator=torch.Generator().manual_seed(4))
    policy = Policy(policy.feedforward, policy.reference, system.horizon, feedback=feedback)
    _assert_agrees(system, policy, noise, 1e-12)


@SLOW
def test_compiled_through_control_limits():
    """A box on Astrobee's forces that clips some steps: the clip is traced, and only the
    unclipped controls reach v and Λ (1e-12, float64)."""
    system, policy, noise = _preset("astrobee", F64, seed=5)
    peak = float(policy.feedforward[:, 0].detach().abs().max())
    limited = type(system)(steps=STEPS, x0=system.x0.tolist(), velocity_noise=5e-4,
                           control_limits=((-0.8 * peak, 0.8 * peak), (None, None), (None, None))).to(F64)
    assert bool((policy.feedforward[:, 0].detach().abs() > 0.8 * peak).any())
    _assert_agrees(limited, policy, noise, 1e-12)


def test_one_graph_per_block_length_and_a_note_per_compile():
    """The time enters as a tensor, so every block of one length shares one graph: a second
    gradient compiles nothing; each first compile leaves one log line."""
    system, policy, noise = _preset("astrobee", F64, seed=8)   # the graph of the preset test, if it ran
    weights = _weights(F64)
    compiled.compiled_gradient(system, policy, noise, weights)
    compiled.take_compile_notes()
    counters = dict(torch._dynamo.utils.counters["stats"])
    compiled.compiled_gradient(system, policy, noise, weights)
    assert dict(torch._dynamo.utils.counters["stats"]) == counters   # no new frame was compiled
    assert compiled.take_compile_notes() == []
    compiled._seen.clear()   # as in a new process (the graphs themselves stay compiled)
    compiled.compiled_gradient(system, policy, noise, weights)
    notes = compiled.take_compile_notes()
    assert len(notes) == 1 and "Astrobee" in notes[0] and f"N={N_PATHS}" in notes[0], notes


def test_the_registry_names_it():
    """``algorithm.engine=compiled`` names it."""
    assert ENGINE_REGISTRY["compiled"] is compiled.compiled_gradient


@SLOW
def test_weighted_gradient_chunks_add_up():
    """weighted_gradient's chunks of 16 paths through the compiled engine give the adjoint's
    gradient of all 32 at once (1e-12, float64)."""
    system, policy, noise = _preset("astrobee", F64, seed=9)
    weights = _weights(F64)
    grads = {}
    for engine, chunk in (("adjoint", None), ("compiled", 16)):
        for p in policy.params():
            p.grad = None
        weighted_gradient(system, policy, noise, weights, engine=engine, chunk_size=chunk)
        grads[engine] = [p.grad.clone() for p in policy.params()]
    for mine, theirs in zip(grads["compiled"], grads["adjoint"]):
        assert _relative(mine, theirs) <= 1e-12


def test_training_with_it_gives_the_adjoint_run(tmp_path, capsys):
    """``risk-control train algorithm.engine=compiled``: five iterations of a tiny float64 run
    give the adjoint run's ρ history and policy (1e-9), the run says what was compiled and for how
    long, and the compiled code sits in the cache folder, beside the references."""
    conf = Path(__file__).resolve().parents[1] / "conf"
    tiny = ["system.steps=20", "scenarios.n_paths=64", "algorithm.iterations=5", "logging.progress=true",
            "scenarios.dtype=float64", "scenarios.device=cpu", "logging.figure_every=0"]
    runs = {}
    for engine in ("adjoint", "compiled"):
        with initialize_config_dir(config_dir=str(conf), version_base="1.3"):
            cfg = compose("train", overrides=[*tiny, f"output_dir={tmp_path / engine}", f"algorithm.engine={engine}"])
        runs[engine] = load_checkpoint(train(cfg).run_dir)
    a, b = runs["adjoint"], runs["compiled"]
    rho_a, rho_b = torch.tensor(a["history"]["risk"]), torch.tensor(b["history"]["risk"])
    assert len(rho_b) == len(rho_a) == 5   # one entry per iteration
    assert float((rho_b - rho_a).abs().max() / rho_a.abs().max()) <= 1e-9
    for key, value in a["policy"].items():
        assert _relative(b["policy"][key], value) <= 1e-9, key
    said = capsys.readouterr().err
    assert "compiled engine: 1 graph(s) for Unicycle (N=64, torch.float64), compiled and run in" in said, said
    if compiled._USER_CACHE is None:   # unless the user chose inductor's folder themselves
        assert any((Path(os.environ[CACHE_ENV]) / "inductor").rglob("*.py"))


@SLOW
def test_the_chance_constraints_margin_cost_through_it():
    """The margin system of ``constraint=collision`` (its cost Δt e^{G/τ}) reads the discs as Python
    numbers, so its blocks break into several graphs: its gradient is still the adjoint's (1e-12)."""
    from risk_control.systems.margin import margin_system

    system, policy, noise = _preset("unicycle", F64, seed=10)
    _assert_agrees(margin_system(system, 0.02), policy, noise, 1e-12)
