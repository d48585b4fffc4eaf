"""Box limits on the control (risk_control.systems.limits): the simulators apply the policy's output
clipped into the system's ``control_limits``, every engine differentiates through the clip
(engines agree to 1e-8 in float64, and match central finite differences), a fully saturated
control passes only the penalty's gradient, and the exported policy clips the same way.
"""
import math

import numpy as np
import pytest
import torch

from risk_control.engines.adjoint import adjoint_gradient
from risk_control.engines.pathwise import pathwise_gradient
from risk_control.engines.reverse import reverse_gradient
from risk_control.feedback import TimeVaryingFeedback
from risk_control.io.export import export_policy
from risk_control.policy import Policy
from risk_control.simulation import NoiseSource, fast_rollout, simulate
from risk_control.systems import Astrobee, Unicycle
from risk_control.systems.limits import check_control_limits, saturate, saturation_mask

F64 = torch.float64
STEPS, N_PATHS = 30, 16
ENGINE_RTOL = 1e-8  # docs/method.md §3: the engines agree to 1e-8 relative in float64
# Limits that bind on part of the steps and paths of the problems below (checked in _problem):
# the unicycle's turn command is ~0.1 ± 0.2, Astrobee's forces ~0.064 ± 0.01 N, torque ~1e-4 N·m.
LIMITS = {"unicycle": [[-0.15, 0.2]], "astrobee": [[-0.06, 0.07], [None, 0.004], [-1e-4, None]]}


def _problem(name: str, seed: int, feedback: str = "linear"):
    """(system, policy, noise, weights) with limits that clip between 10 % and 90 % of the controls."""
    if name == "unicycle":
        system = Unicycle(steps=STEPS, noise_scale=(0.05, 0.05, 0.1), control_limits=LIMITS[name]).to(F64)
        v_scale, gain_scale, push = 0.1, 0.2, 0.0
    else:
        system = Astrobee(steps=STEPS, velocity_noise=3e-3, rate_noise=3e-3, control_limits=LIMITS[name]).to(F64)
        v_scale, gain_scale, push = torch.tensor([0.01, 0.01, 1e-4], dtype=F64), 0.01, torch.tensor([0.064, 0, 0])
    g = torch.Generator().manual_seed(seed)
    m, n = system.control_dim, system.state_dim
    sign = torch.where(torch.arange(STEPS) < STEPS // 2, 1.0, -1.0).to(F64)[:, None]
    v = v_scale * torch.randn(STEPS, m, generator=g, dtype=F64) + sign * push
    free = Policy(v, torch.zeros(STEPS + 1, n, dtype=F64), system.horizon)
    with torch.no_grad():  # x_ref: the noise-free rollout of v, so x − x_ref comes from the noise
        reference = simulate(system, free, torch.zeros(STEPS, 1, system.noise_dim, dtype=F64),
                             keep_states=True).states[:, 0]
    gain = gain_scale * torch.randn(m, n, generator=g, dtype=F64)
    if feedback == "linear":
        policy = Policy(v, reference, system.horizon, gain=gain)
    else:  # a gain schedule (4 segments, linear in time): the engines map ∂/∂Λ(t_k) to its knots
        module = TimeVaryingFeedback(n, m, system.horizon, segments=4, interpolation="linear", dtype=F64)
        with torch.no_grad():
            module.gains.copy_(gain + 0.3 * gain_scale * torch.randn(module.gains.shape, generator=g, dtype=F64))
        policy = Policy(v, reference, system.horizon, feedback=module)
    noise = NoiseSource.for_system(system, seed).increments(0, N_PATHS, dtype=F64)
    weights = 0.1 + torch.rand(N_PATHS, generator=g, dtype=F64)
    with torch.no_grad():
        clipped = 1.0 - simulate_masks(system, policy, noise).mean()
    assert 0.1 < float(clipped) < 0.9, f"the limits clip {float(clipped):.0%} of the controls: not a mixed test"
    return system, policy, noise, weights


def simulate_masks(system, policy, noise):
    """∂sat/∂u at every step and path (S, N, m), from the policy's unclipped outputs."""
    rollout = simulate(system, policy, noise, keep_states=True)
    return torch.stack([system.saturation_mask(policy(k, rollout.states[k])) for k in range(system.steps)])


def _relative(a, b) -> float:
    diff = math.sqrt(sum(float((x - y).square().sum()) for x, y in zip(a, b)))
    return diff / math.sqrt(sum(float(y.square().sum()) for y in b))


CASES = [("unicycle", 1, "linear"), ("astrobee", 2, "linear"), ("unicycle", 3, "schedule"),
         ("astrobee", 4, "schedule")]


# ----- the limits as data ----------------------------------------------------
def test_limits_are_checked_in_one_line():
    """Pairs per control with null for an open side; the wrong count, lower >= upper, NaN or a
    string are refused in one line that names the entry."""
    limits = check_control_limits([[-1, 2], [None, 0.5], [0, None]], 3)
    assert limits.tolist() == [[-1.0, 2.0], [-math.inf, 0.5], [0.0, math.inf]]
    assert check_control_limits(None, 2) is None
    for bad, says in (([[-1, 1]], "got 1 entry"), ([[1, 1], [0, 1]], "entry 0 is [1, 1]"),
                      ([[0, 1], [float("nan"), 1]], "entry 1"), ([[0, "1"], [0, 1]], "entry 0"),
                      ([[0, 1, 2], [0, 1]], "entry 0"), (3.0, "got 3.0")):
        with pytest.raises(ValueError, match="control_limits must be 2 pairs") as error:
            check_control_limits(bad, 2)
        assert says in str(error.value) and "\n" not in str(error.value)
    with pytest.raises(ValueError, match="control_limits must be 1 pair "):
        Unicycle(control_limits=[[0.5, -0.5]])


def test_saturation_is_the_projection_onto_the_box():
    """sat(u) is the nearest point of the box (per entry: inside unchanged, outside the nearer
    bound), and its mask is 1 exactly where u lies in the box."""
    limits = check_control_limits([[-1, 2], [None, 0.5]], 2)
    u = torch.tensor([[-3.0, 0.7], [0.4, -9.0], [2.0, 0.5]], dtype=F64)
    assert saturate(u, limits).tolist() == [[-1.0, 0.5], [0.4, -9.0], [2.0, 0.5]]
    assert saturation_mask(u, limits).tolist() == [[0.0, 0.0], [1.0, 1.0], [1.0, 1.0]]
    assert saturate(u, None) is u


# ----- the simulators --------------------------------------------------------
@pytest.mark.parametrize("name,seed,feedback", CASES[:2])
def test_simulators_apply_the_clipped_control(name, seed, feedback):
    """simulate's controls lie in the box and equal the clipped policy output; the fast rollout
    gives the same costs and collisions; without limits the costs differ (the clip acts)."""
    system, policy, noise, _ = _problem(name, seed, feedback)
    with torch.no_grad():
        rollout = simulate(system, policy, noise, keep_states=True)
        limits = system.control_limits
        assert bool(((rollout.controls >= limits[:, 0]) & (rollout.controls <= limits[:, 1])).all())
        for k in (0, STEPS // 2, STEPS - 1):
            raw = policy(k, rollout.states[k])
            assert torch.equal(rollout.controls[k], torch.maximum(torch.minimum(raw, limits[:, 1]), limits[:, 0]))
        fast = fast_rollout(system, policy, noise)
        torch.testing.assert_close(fast.costs, rollout.costs, rtol=1e-12, atol=0.0)
        assert torch.equal(fast.collided, rollout.collided)
        free = type(system)(steps=STEPS).to(F64)
        free.load_state_dict({k: v for k, v in system.state_dict().items() if k != "control_limits"}, strict=False)
        assert not torch.allclose(simulate(free, policy, noise).costs, rollout.costs)


# ----- the engines -----------------------------------------------------------
@pytest.mark.parametrize("name,seed,feedback", CASES)
def test_engines_agree_through_the_clip(name, seed, feedback):
    """Adjoint and pathwise equal reverse mode (autograd through torch.clamp) to 1e-8 relative
    in float64, for a constant gain and a gain schedule, with the limits binding on part of the paths."""
    system, policy, noise, weights = _problem(name, seed, feedback)
    _, reverse = reverse_gradient(system, policy, noise, weights)
    assert all(float(g.abs().max()) > 0 for g in reverse)
    for engine in (adjoint_gradient, pathwise_gradient):
        rollout, grads = engine(system, policy, noise, weights)
        assert _relative(grads, reverse) < ENGINE_RTOL, engine.__name__


@pytest.mark.parametrize("name,seed,feedback", CASES[:2])
def test_gradient_matches_central_differences(name, seed, feedback):
    """Known answer: the adjoint's ∂(Σ w J)/∂v_k and ∂/∂Λ_ij equal central differences in float64
    at entries whose ±h moves no control across a bound (the clip is smooth there)."""
    system, policy, noise, weights = _problem(name, seed, feedback)
    _, (grad_v, grad_gain) = adjoint_gradient(system, policy, noise, weights)
    v0, gain0 = policy.feedforward.detach().clone(), policy.gain.detach().clone()

    def probe(v, gain):
        p = Policy(v, policy.reference, policy.horizon, gain=gain)
        with torch.no_grad():
            return float((weights * simulate(system, p, noise).costs).sum()), simulate_masks(system, p, noise)

    base_masks = simulate_masks(system, policy, noise)
    checked = 0
    entries = [("v", (k, j)) for k in (2, STEPS // 3, STEPS // 2) for j in range(system.control_dim)]
    entries += [("gain", (i, j)) for i in range(system.control_dim) for j in range(system.state_dim)][:4]
    for which, index in entries:
        base = v0 if which == "v" else gain0
        h = 1e-6 * max(1.0, float(base[index].abs()))
        if which == "gain":
            h = 1e-6 * float(gain0.abs().max())
        values, same = [], True
        for sign in (1.0, -1.0):
            moved = base.clone()
            moved[index] += sign * h
            value, masks = probe(moved, gain0) if which == "v" else probe(v0, moved)
            values.append(value)
            same &= torch.equal(masks, base_masks)
        if not same:
            continue
        fd = (values[0] - values[1]) / (2 * h)
        exact = float((grad_v if which == "v" else grad_gain)[index])
        scale = abs(values[0]) * 1e-16 / h + 1e-6 * abs(exact)  # rounding of F over h, plus h² truncation
        assert abs(fd - exact) <= 50 * scale + 1e-9, (which, index, fd, exact)
        checked += 1
    assert checked >= 6, f"only {checked} entries kept their saturation pattern under ±h"


def test_a_saturated_control_passes_only_the_penalty():
    """Known answer: with v far outside the box at every step, every control is clipped on every
    path, so J depends on (v, Λ) only through the penalty: ∂/∂v = Σw·2 c_v Δt v and
    ∂/∂Λ = Σw·2 c_λ Λ exactly, in every engine."""
    system, policy, noise, weights = _problem("unicycle", 1)
    with torch.no_grad():
        policy.feedforward.fill_(5.0)   # the box is [-0.15, 0.2]: |Λ δ| stays far below 4.8
    total = weights.sum()
    expected_v = total * 2 * system.feedforward_weight * system.dt * policy.feedforward.detach()
    expected_gain = total * 2 * system.gain_weight * policy.gain.detach()
    for engine in (adjoint_gradient, pathwise_gradient, reverse_gradient):
        _, (grad_v, grad_gain) = engine(system, policy, noise, weights)
        torch.testing.assert_close(grad_v, expected_v, rtol=1e-12, atol=0.0)
        torch.testing.assert_close(grad_gain, expected_gain, rtol=1e-12, atol=0.0)


# ----- export ----------------------------------------------------------------
def test_export_applies_and_states_the_limits(tmp_path):
    """policy.pt2 returns the simulator's clipped control, and policy.npz holds the limits and a
    formula that clips; a policy exported without limits does not clip."""
    system, policy, noise, _ = _problem("astrobee", 2)
    export_policy(policy, tmp_path / "limited", control_limits=system.control_limits, system=system.name)
    export_policy(policy, tmp_path / "free", control_limits=None)
    with torch.no_grad():
        rollout = simulate(system, policy, noise, keep_states=True)
    k = STEPS // 2
    t = torch.full((N_PATHS,), k * system.dt, dtype=F64)
    limited = torch.export.load(str(tmp_path / "limited" / "policy.pt2")).module()
    free = torch.export.load(str(tmp_path / "free" / "policy.pt2")).module()
    torch.testing.assert_close(limited(t, rollout.states[k]), rollout.controls[k], rtol=1e-12, atol=0.0)
    assert not torch.allclose(free(t, rollout.states[k]), rollout.controls[k])
    arrays = np.load(tmp_path / "limited" / "policy.npz")
    np.testing.assert_array_equal(arrays["control_limits"], system.control_limits.numpy())
    assert str(arrays["formula"]).startswith("u(t, x) = clip(")
    lower, upper = arrays["control_limits"][:, 0], arrays["control_limits"][:, 1]
    deviation = rollout.states[k].numpy() - arrays["reference"][k]
    by_hand = np.clip(arrays["feedforward"][k] + deviation @ arrays["gain"].T, lower, upper)
    np.testing.assert_allclose(by_hand, rollout.controls[k].numpy(), rtol=1e-12, atol=0.0)
    assert "control_limits" not in np.load(tmp_path / "free" / "policy.npz")


# ----- the command line ------------------------------------------------------
def test_train_evaluate_export_with_limits_on_the_command_line(tmp_path):
    """`train system.control_limits=...` records the limits in its checkpoint and log, `evaluate`
    rebuilds the limited system from the checkpoint, `export` writes and states them; a bad pair, or a count
    that is not the system's m, is refused in one line naming the key."""
    from cli_driver import run_cases

    run = tmp_path / "run"
    tiny = ["system.steps=20", "scenarios.n_paths=64", "algorithm.iterations=3", "logging.progress=false",
            "logging.figure_every=null", "logging.checkpoint_every=0", "reference.iterations=20"]
    cases = [{"id": "train", "args": ["train", *tiny, "system.control_limits=[[-0.3,0.3]]", f"output_dir={run}"]},
             {"id": "evaluate", "args": ["evaluate", f"checkpoint={run}", "n_paths=2000",
                                         f"output_dir={tmp_path / 'eval'}"]},
             {"id": "export", "args": ["export", f"checkpoint={run}", f"output_dir={tmp_path / 'export'}"]},
             {"id": "bad", "args": ["train", *tiny, "system.control_limits=[[0.3,-0.3]]",
                                    f"output_dir={tmp_path / 'bad'}"]},
             {"id": "count", "args": ["train", *tiny, "system=astrobee", "system.control_limits=[[-1,1]]",
                                      f"output_dir={tmp_path / 'count'}"]}]
    results = run_cases(cases, tmp_path)
    for name in ("train", "evaluate", "export"):
        assert results[name]["code"] in (0, None), results[name]["stderr"][-2000:]
    from risk_control.io.checkpoint import load_checkpoint

    record = load_checkpoint(run / "checkpoints" / "final.pt")
    assert record["control_limits"] == [[-0.3, 0.3]]  # the config's numbers (float64), whatever the run's dtype
    logs = [path.read_text() for path in (tmp_path / "outputs").rglob("train.log")]   # Hydra's run folders
    assert any("control limits: ω in [-0.3, 0.3]" in text for text in logs)
    arrays = np.load(tmp_path / "export" / "policy.npz")
    np.testing.assert_allclose(arrays["control_limits"], [[-0.3, 0.3]], rtol=1e-7)
    assert "clipped into the control limits (u0 in [-0.3, 0.3])" in results["export"]["stderr"]
    for name, key in (("bad", "system.control_limits=[[0.3, -0.3]]"), ("count", "system.control_limits=[[-1, 1]]")):
        lines = results[name]["stderr"].strip().splitlines()
        assert results[name]["code"] == 1 and len(lines) == 1, results[name]["stderr"]
        assert key in lines[0] and "pair" in lines[0], lines[0]


# ----- the reference solve in the box ---------------------------------------------
@pytest.mark.parametrize("name", ["unicycle", "astrobee"])
def test_the_reference_solve_stays_in_a_binding_box_at_a_kkt_point(name, tmp_path):
    """With limits at 70 % of the unconstrained reference's peak |u| (Astrobee: its two forces), the
    Newton solve converges by its first-order test inside the box, with controls at the bounds;
    autograd's ∇F there satisfies the KKT conditions to the solve's tolerance (1e-6 of the last
    stage's initial gradient: ≈ 0 on the free controls, ≤ 0 at an upper bound, ≥ 0 at a lower one,
    with multipliers beyond it), and no feasible perturbation lowers F: a local minimum in the box.
    A feedback around that reference, simulated and exported, never leaves the box either."""
    from risk_control.simulation.reference import reference_cost, solve_reference

    make = (lambda **kw: Unicycle(steps=40, **kw)) if name == "unicycle" else (lambda **kw: Astrobee(steps=40, **kw))
    free = solve_reference(make())
    peak = free.feedforward.abs().max(0).values
    bounded = range(1) if name == "unicycle" else range(2)
    limits = [[-0.7 * float(peak[i]), 0.7 * float(peak[i])] if i in bounded else [None, None]
              for i in range(peak.numel())]
    system = make(control_limits=limits)
    solved = solve_reference(system)
    assert solved.converged and solved.gradient_norm <= 1e-6 * solved.initial_gradient_norm
    v = solved.feedforward
    lo, hi = system.control_limits[:, 0], system.control_limits[:, 1]
    assert bool(((v >= lo) & (v <= hi)).all())
    at_low, at_high = (v - lo).abs() <= 1e-10, (v - hi).abs() <= 1e-10
    assert int((at_low | at_high).sum()) > 0, "the box binds"
    w = v.detach().clone().requires_grad_(True)
    cost = reference_cost(system, w)[0]
    grad = torch.autograd.grad(cost, w)[0]
    tol = 1e-6 * solved.initial_gradient_norm   # the solve's own first-order test, here from autograd
    free_entries = ~(at_low | at_high)
    assert float(grad[free_entries].norm()) <= tol
    assert bool((grad[at_high] <= tol).all()) and bool((grad[at_low] >= -tol).all())
    assert float(grad[at_low | at_high].abs().max()) > tol   # multipliers beyond the tolerance: the box acts
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for _ in range(5):
            step = 1e-3 * peak * torch.randn(v.shape, generator=g, dtype=v.dtype)
            trial = torch.maximum(torch.minimum(v + step, hi), lo)
            assert float(reference_cost(system, trial)[0]) >= float(cost) - 1e-12 * abs(float(cost))
    assert float(cost) >= float(reference_cost(make(), free.feedforward)[0])   # the box costs something
    gain = 0.3 * torch.randn(v.shape[1], system.state_dim, generator=g, dtype=v.dtype) * peak[:, None]
    policy = Policy(v, solved.states, system.horizon, gain=gain)
    noise = NoiseSource.for_system(system, 0).increments(0, 64, dtype=F64)
    with torch.no_grad():
        controls = simulate(system, policy, noise, keep_states=True)
    assert bool(((controls.controls >= lo) & (controls.controls <= hi)).all())
    assert bool(((controls.controls == lo) | (controls.controls == hi)).any())
    export_policy(policy, tmp_path, control_limits=system.control_limits, system=system.name)
    exported = torch.export.load(str(tmp_path / "policy.pt2")).module()
    for k in range(0, system.steps, 7):
        u = exported(torch.full((64,), k * system.dt, dtype=F64), controls.states[k])
        assert bool(((u >= lo) & (u <= hi)).all()), k
