"""Tests of risk_control.policy: the parameters (v, Λ), the feedback law, the U inner
product and the mesh independence of a GDA step taken with the Riesz gradient (docs/method.md §1)."""
import math

import pytest
import torch

from risk_control.algorithms.gda import GDA
from risk_control.engines import weighted_gradient
from risk_control.policy import Policy
from risk_control.risk import Expectation
from risk_control.simulation import NoiseSource
from risk_control.simulation.reference import deterministic_states
from risk_control.systems import Unicycle

F64 = torch.float64


def _random_policy(steps=7, m=2, n=3, horizon=2.5, seed=0):
    g = torch.Generator().manual_seed(seed)
    return Policy(torch.randn(steps, m, generator=g, dtype=F64), torch.randn(steps + 1, n, generator=g, dtype=F64),
                  horizon, torch.randn(m, n, generator=g, dtype=F64))


def test_parameters_are_exactly_feedforward_and_gain():
    """named_parameters is exactly [feedforward (S, m), the linear feedback's gain (m, n)]; the
    reference is a buffer."""
    policy = _random_policy()
    assert [(name, tuple(p.shape)) for name, p in policy.named_parameters()] == [
        ("feedforward", (7, 2)), ("feedback.gain", (2, 3))]
    assert policy.params() == (policy.feedforward, policy.gain)
    assert [name for name, _ in policy.named_buffers()] == ["reference"]
    assert policy.steps == 7 and policy.dt == pytest.approx(2.5 / 7)
    zero = Policy(torch.zeros(7, 2, dtype=F64), torch.zeros(8, 3, dtype=F64), 2.5)
    assert torch.equal(zero.gain, torch.zeros(2, 3, dtype=F64))  # default gain Λ = 0


def test_forward_is_feedforward_plus_linear_feedback():
    """forward(k, x) = v_k + Λ (x − x_ref_k), checked entry by entry with explicit loops."""
    policy = _random_policy()
    x = torch.randn(5, 3, generator=torch.Generator().manual_seed(1), dtype=F64)
    v, gain, ref = policy.feedforward.detach(), policy.gain.detach(), policy.reference
    for k in (0, 3, 6):
        u = policy(k, x).detach()
        assert u.shape == (5, 2)
        for i in range(5):
            for a in range(2):
                manual = v[k, a] + sum(gain[a, j] * (x[i, j] - ref[k, j]) for j in range(3))
                assert float(u[i, a]) == pytest.approx(float(manual), rel=1e-13, abs=1e-13)


def test_inner_product_of_u():
    """⟨a, b⟩_U = Δt Σ_k v1_k·v2_k + λ1·λ2, computed by hand; norm² = ⟨a, a⟩."""
    policy = _random_policy()
    g = torch.Generator().manual_seed(2)
    a = (torch.randn(7, 2, generator=g, dtype=F64), torch.randn(2, 3, generator=g, dtype=F64))
    b = (torch.randn(7, 2, generator=g, dtype=F64), torch.randn(2, 3, generator=g, dtype=F64))
    dt = 2.5 / 7
    manual = dt * sum(float(a[0][k] @ b[0][k]) for k in range(7)) + sum(
        float(a[1][i, j] * b[1][i, j]) for i in range(2) for j in range(3))
    assert float(policy.inner(a, b)) == pytest.approx(manual, rel=1e-13)
    assert float(policy.norm(a)) ** 2 == pytest.approx(float(policy.inner(a, a)), rel=1e-13)


@pytest.mark.parametrize("steps", [1, 10, 37, 200])
def test_norm_of_constant_feedforward_is_mesh_independent(steps):
    """A constant v ≡ c on [0, T] has ‖(c, 0)‖_U = |c| √T whatever S."""
    horizon, c = 6.0, torch.tensor([3.0, -4.0], dtype=F64)  # |c| = 5
    policy = Policy.zeros(steps, 2, 3, horizon)
    u = (c.expand(steps, 2), torch.zeros(2, 3, dtype=F64))
    assert float(policy.norm(u)) == pytest.approx(5.0 * math.sqrt(horizon), rel=1e-13)


def test_riesz_divides_only_the_feedforward_part_by_dt():
    """riesz((∂v, ∂λ)) = (∂v / Δt, ∂λ); and ⟨riesz(d), w⟩_U = Euclidean d·w (its defining property)."""
    policy = _random_policy()
    g = torch.Generator().manual_seed(3)
    d = (torch.randn(7, 2, generator=g, dtype=F64), torch.randn(2, 3, generator=g, dtype=F64))
    w = (torch.randn(7, 2, generator=g, dtype=F64), torch.randn(2, 3, generator=g, dtype=F64))
    rv, rl = policy.riesz(d)
    torch.testing.assert_close(rv, d[0] * 7 / 2.5, rtol=1e-14, atol=0)
    assert torch.equal(rl, d[1])
    euclid = float((d[0] * w[0]).sum() + (d[1] * w[1]).sum())
    assert float(policy.inner((rv, rl), w)) == pytest.approx(euclid, rel=1e-12)


# ------------------------------------------------------------------ mesh independence
HORIZON = 10.0
COARSEST = 20   # v_0 is piecewise constant on 20 intervals: the same function on every grid
GRIDS = (40, 80, 160)
N_PATHS = 32
# The unicycle's gradient is ~6e5 (w_obs = 50 obstacles, felt over a 10 s horizon);
# η = 2e-7 moves v by ~0.13 rad/s in one step: visible, and still a small step.
ETA = 2e-7


def _iterate(steps: int, n_steps: int, riesz: bool):
    """v after ``n_steps`` SGD steps of the expectation problem on an S-step grid: through the
    GDA (Riesz gradient) or with the raw Euclidean gradient. Returns (v_0, v_n) as (S,)."""
    system = Unicycle(steps=steps)
    start = 0.3 * torch.sin(2 * math.pi * torch.arange(COARSEST, dtype=F64) / COARSEST)
    feedforward = start.repeat_interleave(steps // COARSEST)[:, None]
    # x_ref is the Euler solution of the noiseless start: a grid function that converges at O(Δt)
    policy = Policy(feedforward, deterministic_states(system, feedforward), HORIZON)
    # the same Brownian paths on every grid: the finest increments summed in groups
    fine = NoiseSource(3, GRIDS[-1], 3, HORIZON / GRIDS[-1]).increments(0, N_PATHS)
    noise = fine.reshape(steps, GRIDS[-1] // steps, N_PATHS, 3).sum(1)
    optimizer = torch.optim.SGD(policy.parameters(), lr=ETA)
    gda = GDA(policy, optimizer, Expectation(), N_PATHS, beta=0.0)
    ones = torch.ones(N_PATHS, dtype=F64)
    for _ in range(n_steps):
        if riesz:
            gda.step(lambda w: weighted_gradient(system, policy, noise, w))
        else:
            optimizer.zero_grad()
            weighted_gradient(system, policy, noise, ones)
            optimizer.step()
    return feedforward[:, 0], policy.feedforward.detach()[:, 0]


def _grid_distance(coarse, fine):
    """max_t |coarse(t) − fine(t)| for piecewise-constant functions on nested grids."""
    return float((coarse.repeat_interleave(fine.numel() // coarse.numel()) - fine).abs().max())


@pytest.mark.parametrize("n_steps", [1, 3])
def test_riesz_step_is_mesh_independent(n_steps):
    """With the same η, GDA iterates v_n(t) on S = 40, 80, 160 agree to O(Δt): their distance
    shrinks ~2× per refinement (asserted > 1.5×; seen 1.95 and 1.68), and the step
    max|v_n − v_0| is the same on every grid to 10% (seen 1–6%)."""
    runs = {s: _iterate(s, n_steps, riesz=True) for s in GRIDS}
    err = [_grid_distance(runs[a][1], runs[b][1]) for a, b in zip(GRIDS, GRIDS[1:])]
    assert err[0] > 1.5 * err[1], err
    step = [float((v - v0).abs().max()) for v0, v in runs.values()]
    assert step[0] > 0.05  # the step is not vanishing: the comparison has content
    for a, b in zip(step, step[1:]):
        assert a / b == pytest.approx(1.0, abs=0.1), step


def test_raw_gradient_step_scales_with_dt():
    """Contrast: the raw Euclidean gradient ∂L/∂v_k = Δt · (Riesz gradient), so a plain step
    with the same η halves each time S doubles (ratio 2 ± 0.2; seen 1.89 and 1.95)."""
    step = [float((v - v0).abs().max()) for v0, v in (_iterate(s, 1, riesz=False) for s in GRIDS)]
    for a, b in zip(step, step[1:]):
        assert a / b == pytest.approx(2.0, abs=0.2), step


def test_bad_shapes_raise():
    """Mismatched feedforward / reference / gain shapes and a non-positive horizon raise ValueError."""
    v, ref = torch.zeros(5, 2, dtype=F64), torch.zeros(6, 3, dtype=F64)
    with pytest.raises(ValueError, match=r"\(5,\)"):
        Policy(torch.zeros(5, dtype=F64), ref, 1.0)
    with pytest.raises(ValueError, match=r"\(5, 3\)"):
        Policy(v, torch.zeros(5, 3, dtype=F64), 1.0)
    with pytest.raises(ValueError, match=r"\(3, 2\)"):
        Policy(v, ref, 1.0, torch.zeros(3, 2, dtype=F64))
    with pytest.raises(ValueError, match="horizon=0"):
        Policy(v, ref, 0.0)
