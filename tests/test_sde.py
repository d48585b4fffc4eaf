"""Tests of risk_control.simulation.sde: convergence orders against exact SDE solutions, the
(seed, path)-keyed noise, batch/chunk invariance, dtypes, memory and input checks.

Known answers: geometric Brownian motion and Ornstein–Uhlenbeck have closed-form
solutions (Kloeden & Platen §4.4); Euler–Maruyama has strong order 1/2 and Milstein
strong order 1 on diagonal noise (K&P Thms 10.2.2, 10.3.5).
"""
import math
import re
import subprocess
import sys
import textwrap
import threading

import numpy as np
import pytest
import torch

from problems import grazing_unicycle
from risk_control.policy import Policy
from risk_control.simulation import BLOCK, NoiseSource, block_seed, chunk_bounds, simulate
from risk_control.systems import Obstacles, System

F64 = torch.float64
# sde.simulate starts from x0.expand(N, n); torch.func.jvp (the Milstein derivative)
# refuses such a stride-0 tensor, so Milstein on diagonal noise fails at step 0.


class _Scalar(System):
    """A 1-D test SDE: no obstacles, no running cost, g(X_T) = X_T so rollout.terminal reads X_T."""

    state_dim = control_dim = noise_dim = 1

    def __init__(self, steps: int, horizon: float = 1.0, x0: float = 1.0):
        far = Obstacles([(0.0, 0.0, 1.0)], y_max=1.0)  # unused: collides/costs are overridden
        super().__init__(horizon=horizon, steps=steps, x0=(x0,), goal=(0.0,), obstacles=far,
                         obstacle_weight=0.0, goal_weight=0.0)

    def running_cost(self, t, x, u, x_ref):
        return x.new_zeros(x.shape[0])

    def terminal_cost(self, x, x_ref):
        return x[..., 0]

    def collides(self, x):
        return torch.zeros(x.shape[:-1], dtype=torch.bool)


class GeometricBrownian(_Scalar):
    """dX = μ X dt + s X dW (diagonal, state-dependent noise); the control is ignored."""

    noise_type = "diagonal"

    def __init__(self, steps, mu, s):
        super().__init__(steps)
        self.mu, self.s = mu, s

    def drift(self, t, x, u):
        return self.mu * x

    def diffusion(self, t, x):
        return self.s * x


class ConstantDiagonal(GeometricBrownian):
    """dX = μ X dt + s dW declared as *diagonal* noise: the Milstein correction is exactly 0."""

    def diffusion(self, t, x):
        return self.s * torch.ones_like(x)


class OrnsteinUhlenbeck(_Scalar):
    """dX = −θ X dt + s dW (additive)."""

    noise_type = "additive"

    def __init__(self, steps, theta, s, horizon, x0):
        super().__init__(steps, horizon, x0)
        self.theta = theta
        self.register_buffer("sigma", torch.full((1, 1), float(s), dtype=F64))

    def drift(self, t, x, u):
        return -self.theta * x

    def diffusion(self, t, x):
        return self.sigma


class GeneralNoise(OrnsteinUhlenbeck):
    """The same OU process, declared with general (N, n, d) noise."""

    noise_type = "general"

    def diffusion(self, t, x):
        return self.sigma.expand(x.shape[0], 1, 1)


def _zero_policy(system, dtype=F64):
    return Policy.zeros(system.steps, system.control_dim, system.state_dim, system.horizon, dtype=dtype)


# ------------------------------------------------------------------ convergence
@pytest.mark.parametrize("scheme, order", [
    ("euler", 0.5),
    ("milstein", 1.0),
])
def test_strong_order_on_geometric_brownian_motion(scheme, order):
    """E|X_T − X_T^exact| ∝ Δt^order on GBM, with X_T^exact = x0 exp((μ − s²/2)T + s W_T)
    built from the same Brownian increments (fine increments summed to coarse ones)."""
    mu, s, n_paths = 0.5, 0.5, 2000  # mild coefficients: the errors stay in the asymptotic regime
    fine_steps = 2 ** 9
    fine = NoiseSource(0, fine_steps, 1, 1.0 / fine_steps).increments(0, n_paths)
    exact = torch.exp((mu - s * s / 2) + s * fine.sum(0)[:, 0])  # T = 1, x0 = 1
    dts, errors = [], []
    for j in range(4, 10):  # 16 .. 512 steps
        steps = 2 ** j
        noise = fine.reshape(steps, fine_steps // steps, n_paths, 1).sum(1)
        system = GeometricBrownian(steps, mu, s)
        with torch.no_grad():
            terminal = simulate(system, _zero_policy(system), noise, scheme=scheme).terminal
        dts.append(1.0 / steps)
        errors.append(float((terminal - exact).abs().mean()))
    slope = np.polyfit(np.log(dts), np.log(errors), 1)[0]
    # ±0.15: with 2000 paths the Monte-Carlo spread of the fitted slope is ~0.02 (seen
    # 0.49 and 0.99); 0.15 still tells order 1/2 from order 1 apart.
    assert abs(slope - order) < 0.15, (slope, errors)


def test_weak_mean_on_ornstein_uhlenbeck():
    """The sample mean of X_T on OU lies in its 99% interval around x0 e^{−θT}; so does the
    sample variance around s²(1 − e^{−2θT})/(2θ)."""
    theta, s, horizon, x0, steps, n_paths = 0.5, 0.5, 1.0, 1.0, 200, 10000
    system = OrnsteinUhlenbeck(steps, theta, s, horizon, x0)
    noise = NoiseSource.for_system(system, 7).increments(0, n_paths)
    with torch.no_grad():
        xt = simulate(system, _zero_policy(system), noise).terminal
    mean = x0 * math.exp(-theta * horizon)
    var = s * s * (1 - math.exp(-2 * theta * horizon)) / (2 * theta)
    z99 = 2.576  # two-sided 99% normal quantile
    half_width = z99 * math.sqrt(var / n_paths)
    # Euler's mean is exactly x0 (1 − θΔt)^S; its O(Δt) bias ≈ x0 e^{−θT} θ² T Δt / 2
    # ≈ 3.8e-4 at Δt = 5e-3, under a tenth of the 1.0e-2 half-width, so it cannot move the test.
    bias = abs(x0 * (1 - theta * system.dt) ** steps - mean)
    assert bias < 0.1 * half_width
    assert abs(float(xt.mean()) - mean) < half_width
    # sample variance of a Gaussian has standard error var·sqrt(2/N)
    assert abs(float(xt.var()) - var) < z99 * var * math.sqrt(2 / n_paths)


# ------------------------------------------------------------------ noise keying
def test_increments_are_keyed_by_path_index():
    """increments(a, b) is exactly increments(0, M)[:, a:b], across block boundaries and for
    both dtypes; a path's noise never depends on the range it was drawn in."""
    steps, dim, dt = 4, 2, 0.01
    source = NoiseSource(11, steps, dim, dt)
    m = 3 * BLOCK + 100
    g = torch.Generator().manual_seed(0)
    pairs = [(0, m), (0, BLOCK), (BLOCK, 2 * BLOCK), (BLOCK - 1, BLOCK + 1), (2 * BLOCK - 3, 3 * BLOCK + 5),
             (3 * BLOCK, m), (5, 5)]
    pairs += [tuple(sorted(torch.randint(0, m + 1, (2,), generator=g).tolist())) for _ in range(6)]
    for dtype in (torch.float32, F64):
        full = source.increments(0, m, dtype=dtype)
        assert full.shape == (steps, m, dim) and full.dtype == dtype
        for a, b in pairs:
            assert torch.equal(source.increments(a, b, dtype=dtype), full[:, a:b]), (a, b)
        chunked = torch.cat([dw for _, _, dw in source.chunks(m, 700, dtype=dtype)], dim=1)
        assert torch.equal(chunked, full)


def test_increments_are_the_keyed_block_draws_scaled_by_sqrt_dt():
    """Known answer: paths b·BLOCK .. (b+1)·BLOCK are √dt · randn((S, BLOCK, d)) from a generator
    seeded with block_seed(seed, b), sliced; the one-pass drawing changes no bit of that."""
    steps, dim, dt, seed = 3, 2, 0.04, 5
    source = NoiseSource(seed, steps, dim, dt)
    for dtype in (torch.float32, F64):
        blocks = [torch.randn((steps, BLOCK, dim), dtype=dtype,
                              generator=torch.Generator().manual_seed(block_seed(seed, b))) * math.sqrt(dt)
                  for b in range(3)]
        expected = torch.cat(blocks, dim=1)
        for a, b in [(0, 3 * BLOCK), (7, 2 * BLOCK + 9), (BLOCK, BLOCK + 1)]:
            assert torch.equal(source.increments(a, b, dtype=dtype), expected[:, a:b]), (dtype, a, b)


@pytest.mark.parametrize("offset", [0, BLOCK - 3])
def test_prefetched_chunks_equal_the_plain_ones_and_stop_cleanly(offset):
    """chunks(prefetch=True) yields exactly the chunks of chunks(prefetch=False), paths
    offset .. offset + n, and an early exit leaves no worker thread behind."""
    source = NoiseSource(3, 4, 2, 0.1)
    n = 2 * BLOCK + 50
    plain = list(source.chunks(n, 600, offset=offset))
    fetched = list(source.chunks(n, 600, offset=offset, prefetch=True))
    assert [(lo, hi) for lo, hi, _ in fetched] == [(lo, hi) for lo, hi, _ in plain]
    assert all(torch.equal(a[2], b[2]) for a, b in zip(plain, fetched))
    assert torch.equal(torch.cat([dw for *_, dw in fetched], 1), source.increments(offset, offset + n))
    stream = source.chunks(n, 600, prefetch=True)
    next(stream)
    stream.close()  # what a break or an exception in the caller's loop does
    assert not [t for t in threading.enumerate() if t.name.startswith("noise")]


def test_increments_write_into_a_given_buffer_and_refuse_a_wrong_one():
    """increments(out=) fills and returns that tensor with the increments it would allocate;
    a buffer of another shape, dtype or layout is refused in one line naming what it expected."""
    source = NoiseSource(2, 5, 3, 0.2)
    out = torch.full((5, 40, 3), math.nan, dtype=torch.float32)
    assert source.increments(10, 50, dtype=torch.float32, out=out) is out
    assert torch.equal(out, source.increments(10, 50, dtype=torch.float32))
    for bad in (torch.empty(5, 41, 3), torch.empty(5, 40, 3, dtype=F64), torch.empty(5, 3, 40).transpose(1, 2)):
        with pytest.raises(ValueError, match=r"^out: a contiguous torch.float32 tensor of shape \(5, 40, 3\) "
                                             r"expected, got a .*$"):
            source.increments(10, 50, dtype=torch.float32, out=bad)


def test_increments_differ_across_seeds_and_blocks():
    """Different seeds, and different blocks of one seed, give (uncorrelated) different noise."""
    a = NoiseSource(0, 8, 3, 1.0).increments(0, BLOCK).flatten()
    b = NoiseSource(1, 8, 3, 1.0).increments(0, BLOCK).flatten()
    c = NoiseSource(0, 8, 3, 1.0).increments(BLOCK, 2 * BLOCK).flatten()
    for other in (b, c):
        assert not torch.equal(a, other)
        corr = float(torch.corrcoef(torch.stack([a, other]))[0, 1])
        assert abs(corr) < 5 / math.sqrt(a.numel())  # 5 standard errors of a null correlation


def test_increments_have_brownian_moments():
    """ΔW has mean 0 and variance Δt (5-standard-error bounds over ~25k draws)."""
    dt = 0.04
    dw = NoiseSource(3, 4, 2, dt).increments(0, 3 * BLOCK + 100)
    z = dw.flatten() / math.sqrt(dt)
    n = z.numel()
    assert abs(float(z.mean())) < 5 / math.sqrt(n)  # SE of a standard-normal mean is 1/√n
    assert abs(float(z.var()) - 1.0) < 5 * math.sqrt(2 / n)  # SE of its variance is √(2/n)


# ------------------------------------------------------------------ batch invariance
def _grazing_unicycle(dtype):
    """The unicycle preset with one disc tangent to the straight nominal path (y = 0), so
    about half the noisy paths collide and the collision flags carry information."""
    return grazing_unicycle(noise_scale=None, gain=(0.0, -0.5, -1.0), dtype=dtype)


@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_chunking_does_not_change_results(dtype):
    """N paths simulated in one block or in chunks of 1, 7, 1000, 1024, 1500 give the same
    costs (1e-6 relative) and the same collision flags."""
    system, policy = _grazing_unicycle(dtype)
    n_paths = 1500
    source = NoiseSource.for_system(system, 5)
    noise = source.increments(0, n_paths, dtype=dtype)
    with torch.no_grad():
        whole = simulate(system, policy, noise)
        assert 0.2 < float(whole.collided.double().mean()) < 0.8  # flags are informative

        def check(costs, collided, sl=slice(None)):
            torch.testing.assert_close(costs, whole.costs[sl], rtol=1e-6, atol=0.0)
            assert torch.equal(collided, whole.collided[sl])

        for chunk in (1000, 1024, 1500):
            parts = [simulate(system, policy, noise[:, a:a + chunk]) for a in range(0, n_paths, chunk)]
            check(torch.cat([p.costs for p in parts]), torch.cat([p.collided for p in parts]))
        for chunk in (1000, 1024):  # noise drawn per chunk from the source, not sliced
            parts = [simulate(system, policy, dw) for _, _, dw in source.chunks(n_paths, chunk, dtype=dtype)]
            check(torch.cat([p.costs for p in parts]), torch.cat([p.collided for p in parts]))
        # small chunks (a whole sweep would take 200+ simulate calls) on a window that
        # straddles the block boundary at 1024; chunks of 1 draw their noise alone
        lo, hi = BLOCK - 21, BLOCK + 21
        parts = [simulate(system, policy, noise[:, a:a + 7]) for a in range(lo, hi, 7)]
        check(torch.cat([p.costs for p in parts]), torch.cat([p.collided for p in parts]), slice(lo, hi))
        ones = range(BLOCK - 5, BLOCK + 5)
        parts = [simulate(system, policy, source.increments(i, i + 1, dtype=dtype)) for i in ones]
        check(torch.cat([p.costs for p in parts]), torch.cat([p.collided for p in parts]), slice(ones.start, ones.stop))


# ------------------------------------------------------------------ dtypes, schemes
@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_dtype_is_preserved(dtype):
    """float32 and float64 both simulate, and every returned tensor keeps the dtype."""
    system, policy = _grazing_unicycle(dtype)
    noise = NoiseSource.for_system(system, 0).increments(0, 16, dtype=dtype)
    r = simulate(system, policy, noise, keep_states=True)
    for t in (r.costs, r.running, r.terminal, r.states, r.controls):
        assert t.dtype == dtype and torch.isfinite(t).all()
    assert r.collided.dtype == torch.bool
    assert r.states.shape == (system.steps + 1, 16, 3) and r.controls.shape == (system.steps, 16, 1)
    assert torch.equal(r.states[0], system.x0.expand(16, 3))


def test_milstein_equals_euler_for_additive_noise():
    """With additive noise ∂σ = 0, so Milstein and Euler give bitwise the same rollout."""
    system, policy = _grazing_unicycle(F64)
    noise = NoiseSource.for_system(system, 1).increments(0, 64)
    with torch.no_grad():
        e = simulate(system, policy, noise, scheme="euler", keep_states=True)
        m = simulate(system, policy, noise, scheme="milstein", keep_states=True)
    assert torch.equal(e.states, m.states) and torch.equal(e.costs, m.costs)


def test_milstein_equals_euler_for_constant_diagonal_noise():
    """Diagonal noise with σ independent of x: the Milstein correction ½σσ'(ΔW² − Δt) is 0,
    so the diagonal Milstein code path reproduces Euler exactly."""
    system = ConstantDiagonal(32, mu=0.3, s=0.4)
    noise = NoiseSource.for_system(system, 2).increments(0, 100)
    with torch.no_grad():
        e = simulate(system, _zero_policy(system), noise, scheme="euler", keep_states=True)
        m = simulate(system, _zero_policy(system), noise, scheme="milstein", keep_states=True)
    assert torch.equal(e.states, m.states)


# ------------------------------------------------------------------ memory
_MEMORY_PROBE = textwrap.dedent("""
    import torch
    from risk_control.policy import Policy
    from risk_control.simulation import NoiseSource, simulate
    from risk_control.systems import Unicycle

    def status(key):
        for line in open("/proc/self/status"):
            if line.startswith(key):
                return int(line.split()[1]) * 1024

    system = Unicycle(steps=20).to(torch.float32)
    policy = Policy.zeros(20, 1, 3, system.horizon, dtype=torch.float32)
    noise = NoiseSource.for_system(system, 0).increments(0, 200_000, dtype=torch.float32)
    size = noise.numel() * noise.element_size()
    with torch.no_grad():
        simulate(system, policy, noise[:, :1000])  # warm up the allocator
        # without states first: the high-water mark only rises, so this order measures both
        for keep in (False, True):
            before = status("VmRSS:")
            rollout = simulate(system, policy, noise, keep_states=keep)
            assert (rollout.states is None) != keep
            print((status("VmHWM:") - before) / size)
            del rollout
""")


def test_memory_is_bounded_without_states():
    """Under no_grad and keep_states=False, simulate holds no (S+1, N, n) trajectory: a
    2·10^5-path, 20-step unicycle run grows peak RSS by under 2.5× the noise tensor, while
    the same run keeping states exceeds that (so the probe can tell).

    Accounting (unicycle: n = d = 3, so a trajectory is as big as the noise): the additive
    shocks σΔW are precomputed (1×), per-step (N, ·) temporaries stay ≲ 1× for S = 20
    (measured 1.0–1.9× in all); keeping states adds the list and its stack (measured 3.8–4.4×)."""
    out = subprocess.run([sys.executable, "-c", _MEMORY_PROBE], capture_output=True, text=True,
                         check=True, timeout=120)  # a fresh process: its high-water mark is ours alone
    without, with_states = map(float, out.stdout.split()[-2:])
    assert without < 2.5
    assert with_states > 2.5


# ------------------------------------------------------------------ bad input
def test_bad_input_raises_value_error_naming_the_value():
    """Wrong noise shape, dtype mismatch, Milstein on general noise, an unknown scheme and a
    negative seed each raise ValueError whose message names the offending value."""
    system, policy = _grazing_unicycle(F64)
    good = NoiseSource.for_system(system, 0).increments(0, 4)
    with pytest.raises(ValueError, match=re.escape("(201, 4, 3)")):
        simulate(system, policy, torch.zeros(201, 4, 3, dtype=F64))
    with pytest.raises(ValueError, match=re.escape("(200, 4, 2)")):
        simulate(system, policy, good[..., :2])
    with pytest.raises(ValueError, match="float32"):
        simulate(system, policy, good.float())
    with pytest.raises(ValueError, match="rk4"):
        simulate(system, policy, good, scheme="rk4")
    general = GeneralNoise(10, 1.0, 0.5, 1.0, 1.0)
    with pytest.raises(ValueError, match="general"):
        simulate(general, _zero_policy(general), torch.zeros(10, 4, 1, dtype=F64), scheme="milstein")
    with pytest.raises(ValueError, match="seed=-1"):
        NoiseSource(-1, 10, 1, 0.1)
    with pytest.raises(ValueError, match=re.escape("[5, 3)")):
        NoiseSource(0, 10, 1, 0.1).increments(5, 3)


def test_general_noise_matches_additive():
    """The same OU process declared as general noise simulates exactly as the additive one
    (σ ΔW by matrix product vs. the precomputed shocks) to rounding."""
    additive = OrnsteinUhlenbeck(50, 1.0, 0.5, 1.0, 1.0)
    general = GeneralNoise(50, 1.0, 0.5, 1.0, 1.0)
    noise = NoiseSource.for_system(additive, 4).increments(0, 200)
    with torch.no_grad():
        a = simulate(additive, _zero_policy(additive), noise).terminal
        g = simulate(general, _zero_policy(general), noise).terminal
    torch.testing.assert_close(a, g, rtol=1e-12, atol=1e-14)


def test_chunk_bounds_cut_the_paths_in_order():
    """chunk_bounds cuts [0, n) into consecutive chunks of the given size, the last one shorter, and
    refuses a size that is not a positive integer."""
    assert chunk_bounds(5, 2) == [(0, 2), (2, 4), (4, 5)] and chunk_bounds(4, 4) == [(0, 4)]
    assert chunk_bounds(0, 3) == [] and chunk_bounds(3, 10) == [(0, 3)]
    for bad in (0, -1, 2.5, True):
        with pytest.raises(ValueError, match="chunk_size=.* must be a positive integer"):
            chunk_bounds(5, bad)
