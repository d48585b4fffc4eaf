"""Tests of risk_control.evaluation and risk_control.figures.

Known answers come from closed forms (the Wilson and the zero-hit Clopper–Pearson
intervals), a printed Student-t table, scipy's quantiles, closed forms for Exp(1) costs, from direct simulation on
the same keyed noise, and from a hand-written collision test on the stored states.
"""
import json
import math
from statistics import NormalDist
import subprocess
import sys
import textwrap
import threading

import numpy as np
import pytest
import torch
from scipy import stats

from risk_control.figures.costs import cost_density_figure, cost_tail_figure, gradient_norm_figure
from risk_control.figures.policy import policy_figure
from risk_control.figures.paths import trajectories_figure
from risk_control.evaluation import (TABLE_ROWS, EvaluationResult, chunk_rollouts, collision_interval, evaluate_policy,
                                     format_collision, inflation_sweep, inflation_table, markdown_table,
                                     mean_interval, risk_interval, sample_trajectories, simulation_threads,
                                     student_t_quantile, tail_trajectories)
from risk_control.policy import Policy
from risk_control.risk import CVaR, Expectation, MeanUpperSemideviation
from risk_control.simulation import NoiseSource, fast_rollout, simulate
from risk_control.systems import Unicycle

F64 = torch.float64
REPS = 200  # coverage repetitions
# If the true coverage is 95 %, the number of covers in 200 repetitions is Binomial(200, 0.95):
# mean 190, sd 3.1; P(covers < 180) = stats.binom.cdf(179, 200, 0.95) = 0.0012. So a floor of
# 90 % fails a correct interval about once in a thousand seeds, and catches one whose real
# coverage is ≤ 87 % (e.g. a normal quantile where Student's t is due) most of the time.
COVERAGE_FLOOR = 0.90


@pytest.fixture(autouse=True)
def one_thread():
    """Small tensors: one thread avoids OpenMP spin-waits on a shared 2-core machine."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _setup(dtype=F64):
    """A 20-step unicycle with big noise and two discs near a straight reference line along
    y = 0, under a stabilising gain: a collision rate of about 50 %, so every count is informative."""
    system = Unicycle(steps=20, noise_scale=(0.1, 0.1, 0.2), discs=((5.0, 0.6, 0.5), (7.5, -0.7, 0.5))).to(dtype)
    steps = system.steps
    reference = torch.zeros(steps + 1, 3, dtype=dtype)
    reference[:, 0] = torch.linspace(0, 10, steps + 1, dtype=dtype)
    gain = torch.tensor([[0.0, -0.5, -1.0]], dtype=dtype)
    return system, Policy(torch.zeros(steps, 1, dtype=dtype), reference, system.horizon, gain)


# ------------------------------------------------------------------ collision interval
@pytest.mark.parametrize("hits,n", [(1, 10), (7, 1000), (50, 100), (99, 100), (3530, 10**6)])
@pytest.mark.parametrize("confidence", [0.95, 0.9])
def test_collision_interval_is_wilson(hits, n, confidence):
    """0 < hits < n: the Wilson score interval, against its closed form
    (p̂ + z²/2n ± z √(p̂(1−p̂)/n + z²/4n²)) / (1 + z²/n), z the normal quantile of the stdlib."""
    z = NormalDist().inv_cdf(0.5 + confidence / 2)
    p = hits / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    got = collision_interval(hits, n, confidence)
    assert got.estimate == hits / n
    assert got.low == pytest.approx(centre - half, rel=1e-9)
    assert got.high == pytest.approx(centre + half, rel=1e-9)
    assert got.confidence == confidence


@pytest.mark.parametrize("n", [1, 100, 10**6])
def test_collision_interval_zero_and_all_hits_are_exact(n):
    """hits = 0 and hits = n: the two-sided Clopper–Pearson bounds, whose closed form at 0 hits is
    1 − (α/2)^{1/n}; at 10^6 paths the upper end is ≈ −ln(0.025)/n = 3.689/n, not the one-sided
    rule of three 3/n."""
    zero = collision_interval(0, n)
    assert (zero.estimate, zero.low) == (0.0, 0.0)
    assert zero.high == pytest.approx(1 - 0.025 ** (1 / n), rel=1e-9)
    if n == 10**6:
        assert zero.high * n == pytest.approx(-math.log(0.025), rel=1e-5)  # 3.6889
    full = collision_interval(n, n)
    assert (full.estimate, full.high) == (1.0, 1.0)
    assert full.low == pytest.approx(0.025 ** (1 / n), rel=1e-9)


@pytest.mark.parametrize("hits,n,confidence", [(-1, 10, 0.95), (11, 10, 0.95), (0, 0, 0.95), (1.5, 10, 0.95),
                                               (True, 10, 0.95), (1, 10, 1.0), (1, 10, 0.0), (1, 10, "0.9")])
def test_collision_interval_rejects_bad_inputs(hits, n, confidence):
    """Counts must be integers with 0 <= hits <= n, n > 0, and confidence in (0, 1)."""
    with pytest.raises(ValueError):
        collision_interval(hits, n, confidence)


def test_collision_formatting():
    """Three significant digits in percent; zero hits show the exact upper bound (n = 10^6)."""
    assert format_collision(collision_interval(3530, 10**6)) == "0.353 % [0.342, 0.365]"
    assert format_collision(collision_interval(0, 10**6)) == "0 % [0, 0.000369]"  # 100·3.689e-6


# ------------------------------------------------------------------------ t quantile
# two-sided 95 % and 99 % critical values of Student's t (printed tables, e.g. NIST/SEMATECH
# e-Handbook 1.3.6.7.2), and the normal limit
T_TABLE = {1: (12.706, 63.657), 2: (4.303, 9.925), 5: (2.571, 4.032), 10: (2.228, 3.169),
           19: (2.093, 2.861), 30: (2.042, 2.750), 100: (1.984, 2.626)}


@pytest.mark.parametrize("df", sorted(T_TABLE))
def test_student_t_quantile_matches_the_printed_table(df):
    """The 0.975 and 0.995 quantiles agree with a printed t table to its 3 decimals, and the
    quantile is odd in p − 1/2."""
    for p, expected in zip((0.975, 0.995), T_TABLE[df]):
        assert student_t_quantile(p, df) == pytest.approx(expected, abs=6e-4)
        assert student_t_quantile(1 - p, df) == pytest.approx(-student_t_quantile(p, df), rel=1e-12)


def test_student_t_quantile_rejects_bad_inputs():
    for p, df in ((0.0, 3), (1.0, 3), (0.5, 0), (0.5, 2.5)):
        with pytest.raises(ValueError):
            student_t_quantile(p, df)


# --------------------------------------------------------------------------- coverage
def _exp_samples(n, seed):
    """REPS independent Exp(1) samples of size n, (REPS, n) float64."""
    return torch.empty(REPS, n, dtype=F64).exponential_(1.0, generator=torch.Generator().manual_seed(seed))


def test_mean_interval_coverage_and_width():
    """The normal interval covers E[Exp(1)] = 1 at ≥ 90 % of 200 repetitions at nominal 95 %,
    and its mean half-width is 1.96·sd/√n with sd = 1 (within 5 %: the sd estimate at n = 2000
    is accurate to about 2 %, and averaging 200 of them shrinks that further)."""
    n = 2000
    intervals = [mean_interval(x) for x in _exp_samples(n, 0)]
    covered = np.mean([iv.low <= 1.0 <= iv.high for iv in intervals])
    assert covered >= COVERAGE_FLOOR
    half = np.mean([(iv.high - iv.low) / 2 for iv in intervals])
    assert half == pytest.approx(1.959964 / math.sqrt(n), rel=0.05)


# ρ of Exp(1) in closed form. CVaR_α: VaR = ln(1/α), and by memorylessness E[Z | Z > VaR] = 1 + VaR.
# Semideviation: E(Z − 1)+ = P(Z > 1)·1 = 1/e.
KNOWN = [(Expectation(), 1.0), (CVaR(0.05), 1.0 + math.log(20.0)), (CVaR(0.2), 1.0 + math.log(5.0)),
         (MeanUpperSemideviation(0.5), 1.0 + 0.5 / math.e)]


@pytest.mark.parametrize("risk,true_value", KNOWN, ids=[repr(r) for r, _ in KNOWN])
def test_risk_interval_coverage(risk, true_value):
    """Sectioning covers the true ρ of Exp(1) in ≥ 90 % of 200 repetitions at nominal 95 %
    (n = 20000, 20 sections of 1000, so CVaR_0.05 has 50 tail samples per section)."""
    intervals = [risk_interval(x, risk) for x in _exp_samples(20000, 1)]
    covered = np.mean([iv.low <= true_value <= iv.high for iv in intervals])
    assert covered >= COVERAGE_FLOOR


def test_risk_interval_cvar_width_matches_asymptotic_variance():
    """For CVaR_α of Exp(1), n·Var(estimator) → Var((Z − VaR)+)/α² = (2α − α²)/α² = 2/α − 1
    (Hong et al. 2014; (Z − VaR)+ is 0 w.p. 1 − α and Exp(1) w.p. α). The mean half-width over
    200 repetitions is t_{19,0.975}·E[S]/√20 ≈ 2.093·sd: within 10 % (E[S] is 1.3 % below sd for
    19 df; the rest is the spread of 200 estimates of S, each about 16 % in relative sd)."""
    n, alpha = 20000, 0.05
    half = np.mean([(iv.high - iv.low) / 2 for iv in (risk_interval(x, CVaR(alpha)) for x in _exp_samples(n, 2))])
    assert half == pytest.approx(stats.t.ppf(0.975, 19) * math.sqrt((2 / alpha - 1) / n), rel=0.10)


def test_risk_interval_for_expectation_is_the_batch_means_t_interval():
    """For the mean, sections of equal size average to the overall mean, so sectioning is the
    classical batch-means t-interval; a remainder (n = 1003) enters the estimate only."""
    x = torch.empty(1003, dtype=F64).exponential_(generator=torch.Generator().manual_seed(3))
    got = risk_interval(x, Expectation(), confidence=0.9, batches=10)
    means = x[:1000].reshape(10, 100).mean(1).numpy()
    estimate = x.mean().item()
    half = stats.t.ppf(0.95, 9) * math.sqrt(((means - estimate) ** 2).sum() / 9 / 10)
    assert got.estimate == pytest.approx(estimate, rel=1e-14)
    assert (got.low, got.high) == pytest.approx((estimate - half, estimate + half), rel=1e-12)


@pytest.mark.parametrize("costs,batches", [(torch.ones(5, dtype=F64), 20), (torch.ones(100, dtype=F64), 1),
                                           (torch.tensor([1.0, math.nan] * 50, dtype=F64), 20),
                                           (torch.ones(10, 10, dtype=F64), 2), (torch.ones(100, dtype=torch.int64), 2)])
def test_interval_functions_reject_bad_inputs(costs, batches):
    """Too few costs for the sections, < 2 sections, non-finite, not 1-D, not floating: ValueError."""
    with pytest.raises(ValueError):
        risk_interval(costs, CVaR(0.1), batches=batches)
    if costs.ndim != 1 or not costs.is_floating_point() or not torch.isfinite(costs).all():
        with pytest.raises(ValueError):
            mean_interval(costs)


# ------------------------------------------------------------------------- evaluation
def test_evaluate_policy_is_chunk_independent_and_matches_simulate():
    """Chunks of 100, 1000 and all paths give the same result, equal to one `simulate` call on
    the same keyed noise; `start` selects paths start..start+n of the stream."""
    system, policy = _setup()
    n, seed = 3000, 11
    results = [evaluate_policy(system, policy, n_paths=n, seed=seed, chunk_size=c) for c in (100, 1000, n)]
    with torch.no_grad():
        direct = simulate(system, policy, NoiseSource.for_system(system, seed).increments(0, n))
    assert 0.2 < direct.collided.double().mean() < 0.8  # the setup is informative (about 50 %)
    for res in results:
        assert res.collisions == int(direct.collided.sum())
        torch.testing.assert_close(res.costs, direct.costs.float(), rtol=1e-6, atol=0)
        for key in ("collision_rate", "mean_cost", "risk", "cvar_05"):
            assert getattr(res, key).to_dict() == pytest.approx(getattr(results[0], key).to_dict(), rel=1e-12)
        assert res.quantiles == pytest.approx(results[0].quantiles, rel=1e-12)
    assert results[0].mean_cost.estimate == pytest.approx(direct.costs.mean().item(), rel=1e-12)
    assert results[0].cvar_05.estimate == pytest.approx(CVaR(0.05).value(direct.costs).item(), rel=1e-12)
    assert results[0].quantiles["q99"] == pytest.approx(np.quantile(direct.costs.numpy(), 0.99), rel=1e-12)
    shifted = evaluate_policy(system, policy, n_paths=1000, seed=seed, chunk_size=300, start=2000)
    torch.testing.assert_close(shifted.costs, direct.costs[2000:].float(), rtol=1e-6, atol=0)


@pytest.mark.parametrize("workers", [1, 2, 3])
def test_chunk_rollouts_give_each_path_the_same_rollout_whatever_the_workers(workers):
    """Workers that each draw and sweep their own chunks (into reused buffers, a shorter last
    chunk included) yield the chunks in order, and every path's cost and collision flag are
    bit for bit those of one sweep over all the paths at once; both agree with `simulate`."""
    system, policy = _setup()
    n, seed, start = 2500, 7, 300
    noise = NoiseSource.for_system(system, seed).increments(start, start + n)
    with torch.no_grad():
        whole = fast_rollout(system, policy, noise, chunk_size=n)
        direct = simulate(system, policy, noise)
    torch.set_num_threads(2)  # shared among the workers inside, given back after
    chunks = list(chunk_rollouts(system, policy, n_paths=n, seed=seed, chunk_size=700, start=start, workers=workers))
    assert torch.get_num_threads() == 2
    assert [(lo, hi) for lo, hi, _ in chunks] == [(0, 700), (700, 1400), (1400, 2100), (2100, 2500)]
    assert torch.equal(torch.cat([r.costs for *_, r in chunks]), whole.costs)
    assert torch.equal(torch.cat([r.collided for *_, r in chunks]), whole.collided)
    assert 0.2 < whole.collided.double().mean() < 0.8 and torch.equal(whole.collided, direct.collided)
    torch.testing.assert_close(whole.costs, direct.costs, rtol=1e-12, atol=0)
    result = evaluate_policy(system, policy, n_paths=n, seed=seed, chunk_size=700, start=start, workers=workers)
    assert result.collisions == int(whole.collided.sum()) and torch.equal(result.costs, whole.costs.float())


@pytest.mark.parametrize("workers", [1, 2])
def test_chunk_rollouts_reuse_one_noise_buffer_per_worker(monkeypatch, workers):
    """The full chunks are drawn into at most ``workers`` buffers in all (no fresh allocation per
    chunk), a shorter last chunk into a tensor of its own; the costs are those of one sweep over
    the same paths' increments."""
    import risk_control.evaluation.paths as paths  # the module whose workers call fast_rollout
    system, policy = _setup()
    source, seen, held, real = NoiseSource.for_system(system, 2), [], [], paths.fast_rollout

    def record(system, policy, dw, **kw):
        seen.append((dw.shape[1], dw.data_ptr()))
        held.append(dw)  # kept alive: a fresh tensor per chunk could not land where a freed one was
        return real(system, policy, dw, **kw)

    monkeypatch.setattr(paths, "fast_rollout", record)
    torch.set_num_threads(2)
    rollouts = list(chunk_rollouts(system, policy, n_paths=3250, seed=2, chunk_size=500, start=40, workers=workers))
    full = {pointer for size, pointer in seen if size == 500}
    assert sorted(size for size, *_ in seen) == [250] + [500] * 6 and 1 <= len(full) <= workers
    with torch.no_grad():
        whole = real(system, policy, source.increments(40, 3290), chunk_size=3250)
    assert torch.equal(torch.cat([r.costs for *_, r in rollouts]), whole.costs)


def test_chunk_rollouts_stopped_early_leave_no_worker_behind(monkeypatch):
    """A consumer that stops after one chunk (a break, an error, Ctrl-C) ends the workers, and
    torch's thread count is given back; an error inside a worker reaches the caller as itself."""
    system, policy = _setup()
    torch.set_num_threads(2)
    stream = chunk_rollouts(system, policy, n_paths=5000, seed=1, chunk_size=500, workers=2)
    next(stream)
    assert torch.get_num_threads() == 1  # one each for the two workers while they run
    stream.close()
    assert torch.get_num_threads() == 2
    assert not [t for t in threading.enumerate() if t.name.startswith("evaluate")]
    import risk_control.evaluation.paths as paths  # the module whose workers call fast_rollout
    calls, real = [], paths.fast_rollout

    def fails_third(*args, **kw):
        calls.append(threading.current_thread().name)
        if len(calls) == 3:
            raise RuntimeError("inside a worker")
        return real(*args, **kw)

    monkeypatch.setattr(paths, "fast_rollout", fails_third)
    with pytest.raises(RuntimeError, match="inside a worker"):
        evaluate_policy(system, policy, n_paths=5000, seed=1, chunk_size=500, workers=2)
    assert all(name.startswith("evaluate") for name in calls) and len(calls) < 10  # the rest were cancelled
    assert not [t for t in threading.enumerate() if t.name.startswith("evaluate")]
    assert torch.get_num_threads() == 2


@pytest.mark.parametrize("workers", [0, -1, 1.5, "2"])
def test_chunk_rollouts_refuse_a_bad_worker_count(workers):
    """workers must be a positive integer: one line naming it."""
    system, policy = _setup()
    with pytest.raises(ValueError, match=r"^workers=.* must be a positive integer$"):
        evaluate_policy(system, policy, n_paths=100, seed=1, workers=workers)


@pytest.mark.parametrize("chunk_size", [0, -5, 2.5])
def test_chunk_rollouts_refuse_a_bad_chunk_size(chunk_size):
    """Called directly (evaluate_policy checks its own), chunk_rollouts names a bad chunk_size in one line."""
    system, policy = _setup()
    with pytest.raises(ValueError, match=r"^chunk_size=.* must be a positive integer$"):
        next(chunk_rollouts(system, policy, n_paths=100, seed=1, chunk_size=chunk_size))


def test_evaluation_result_to_dict_is_json_ready():
    """to_dict survives json round trip, has no costs; keep_costs=False stores none; the
    stored costs are float32 on the CPU; the default risk is the expectation."""
    system, policy = _setup()
    res = evaluate_policy(system, policy, n_paths=400, seed=1, chunk_size=128, risk=CVaR(0.2))
    back = json.loads(json.dumps(res.to_dict()))
    assert "costs" not in back and back["collisions"] == res.collisions
    assert back["risk_name"] == "CVaR(alpha=0.2)" and back["risk"]["estimate"] == res.risk.estimate
    assert set(back["quantiles"]) == {"q50", "q90", "q95", "q99", "q999"}
    assert res.costs.dtype == torch.float32 and res.costs.device.type == "cpu" and res.costs.shape == (400,)
    lean = evaluate_policy(system, policy, n_paths=400, seed=1, keep_costs=False)
    assert lean.costs is None and lean.risk_name == "Expectation()"
    assert lean.risk.estimate == pytest.approx(lean.mean_cost.estimate, rel=1e-12)


@pytest.mark.parametrize("kw", [{"n_paths": 1}, {"chunk_size": 0}, {"start": -1}, {"n_paths": 10.0}])
def test_evaluate_policy_rejects_bad_inputs(kw):
    """n_paths >= 2 (an interval needs two samples), chunk_size > 0, start >= 0, integers."""
    system, policy = _setup()
    with pytest.raises(ValueError):
        evaluate_policy(system, policy, seed=0, **({"n_paths": 100} | kw))


def test_chunked_evaluation_memory_is_bounded():
    """2·10^5 paths in chunks of 4096: the peak resident memory grows by much less than the
    48 MB that the full noise (S=20, N=2·10^5, d=3, float32) would take alone, in a fresh
    process (ru_maxrss is the process's peak, so a warm-up run sets the baseline)."""
    script = textwrap.dedent("""
        import resource, torch
        from risk_control.evaluation import evaluate_policy
        from risk_control.policy import Policy
        from risk_control.systems import Unicycle
        torch.set_num_threads(1)
        system = Unicycle(steps=20).float()
        policy = Policy(torch.zeros(20, 1), torch.zeros(21, 3), system.horizon)
        evaluate_policy(system, policy, n_paths=8192, seed=0, chunk_size=4096)
        before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        res = evaluate_policy(system, policy, n_paths=200_000, seed=0, chunk_size=4096)
        print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before, res.n_paths)
    """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True, timeout=300)
    grown_kb, n_paths = map(int, out.stdout.split())
    assert n_paths == 200_000
    # the costs (float64 + sorted copy + float32) are ≈ 4 MB; 16 MB leaves room for the allocator
    assert grown_kb < 16 * 1024, f"peak RSS grew by {grown_kb} kB"


def _collides_by_hand(states, discs, y_max, inflation):
    """Any grid time inside a disc of radius r(1+p), or |y| > y_max: (N,) bool, from the states."""
    p = states[..., :2]
    hit = p[..., 1].abs() > y_max
    for cx, cy, r in discs:
        hit |= ((p[..., 0] - cx) ** 2 + (p[..., 1] - cy) ** 2).sqrt() < r * (1 + inflation)
    return hit.any(0)


def test_inflation_sweep_uses_common_noise_and_is_monotone():
    """With common random numbers the states are the same at every inflation, and an inflated disc
    contains the smaller one: the collision sets are nested path by path, so the counts are
    non-decreasing. Each count equals a hand-made collision test on the stored states."""
    system, policy = _setup()
    inflations = (0.0, 0.05, 0.10, 0.15, 0.20)
    sweep = inflation_sweep(system, policy, inflations, n_paths=2000, seed=4, chunk_size=700)
    states = sample_trajectories(system, policy, n=2000, seed=4)
    discs = ((5.0, 0.6, 0.5), (7.5, -0.7, 0.5))  # as in _setup
    flags = [_collides_by_hand(states, discs, 1.5, p) for p in inflations]
    assert [r.inflation for r in sweep] == pytest.approx(list(inflations))
    assert {r.seed for r in sweep} == {4}
    assert [r.collisions for r in sweep] == [int(f.sum()) for f in flags]
    for small, big in zip(flags, flags[1:]):
        assert not (small & ~big).any()
    counts = [r.collisions for r in sweep]
    assert counts == sorted(counts) and counts[-1] > counts[0]
    assert system.obstacles.inflation == 0.0  # the sweep did not touch the original system


def test_sample_trajectories_are_the_simulated_states():
    """States (S+1, n, 3) equal to simulate(keep_states=True) on paths 0..n−1 of the seed."""
    system, policy = _setup()
    states = sample_trajectories(system, policy, n=7, seed=9)
    direct = simulate(system, policy, NoiseSource.for_system(system, 9).increments(0, 7), keep_states=True)
    assert states.shape == (21, 7, 3) and not states.requires_grad
    torch.testing.assert_close(states, direct.states.detach(), rtol=0, atol=0)


# ----------------------------------------------------------------------------- tables
def test_markdown_tables_have_one_column_per_label():
    """markdown_table: a header cell per label and the rows of TABLE_ROWS; inflation_table:
    rows +0% .. +20% in order, a "–" where a label lacks an inflation."""
    system, policy = _setup()
    sweep = inflation_sweep(system, policy, n_paths=200, seed=2)
    table = markdown_table({"alpha=1": sweep[0], "alpha=0.05": sweep[-1]}).splitlines()
    assert table[0] == "|  | alpha=1 | alpha=0.05 |"
    assert [line.split(" | ")[0].lstrip("| ") for line in table[2:]] == list(TABLE_ROWS)
    assert all(line.count(" | ") == 2 for line in table[2:])
    assert "+20%" in table[2 + TABLE_ROWS.index("obstacles")]
    rows = inflation_table({"a": sweep, "b": sweep[:2]}).splitlines()
    assert rows[0] == "| obstacles | a | b |"
    assert [r.split(" | ")[0] for r in rows[2:]] == ["| +0%", "| +5%", "| +10%", "| +15%", "| +20%"]
    assert rows[-1].endswith(" | – |") and format_collision(sweep[-1].collision_rate) in rows[-1]
    with pytest.raises(ValueError):
        markdown_table({})


# ---------------------------------------------------------------------------- figures
def _png(fig, path):
    fig.savefig(path, dpi=80)
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 1000
    return data


def _path_lines(ax, colour):
    return [line for line in ax.lines if line.get_color() == colour and line.get_linestyle() == "-"]


def test_trajectories_figure(tmp_path):
    """A light sample of 100 paths (colliding ones red, an × at each one's first contact), the
    reference, the discs at true and inflated radius, metre axis labels, axes cropped to the
    corridor, and a note of the terminal miss that matches the paths; it saves as a PNG."""
    system, policy = _setup()
    inflated = system.with_obstacles(system.obstacles.inflated(0.2))
    states = sample_trajectories(inflated, policy, n=150, seed=3)
    fig = trajectories_figure(inflated, states, policy.reference, title="100 paths")
    ax = fig.axes[0]
    touching = inflated.collides(states[:, :100])  # (S+1, 100)
    hit = touching.any(0)
    assert len(_path_lines(ax, "tab:red")) == int(hit.sum()) and 0 < int(hit.sum()) < 100
    assert len(_path_lines(ax, "tab:blue")) == 100 - int(hit.sum())
    (crosses,) = [line for line in ax.lines if line.get_marker() == "x"]
    first = [int(torch.nonzero(touching[:, i])[0]) for i in torch.nonzero(hit).flatten().tolist()]
    expected = torch.stack([inflated.position(states[t, i]) for t, i in zip(first, torch.nonzero(hit).flatten())])
    assert np.allclose(np.column_stack(crosses.get_data()), expected.numpy())
    assert len(ax.patches) == 2 * 2  # two discs, each at the true and the inflated radius
    assert "[m]" in ax.get_xlabel() and "[m]" in ax.get_ylabel() and ax.get_title() == "100 paths"
    assert ax.get_ylim() == pytest.approx((-1.06 * inflated.obstacles.y_max, 1.06 * inflated.obstacles.y_max))
    end = inflated.position(states[-1, :100])
    miss = float((end - torch.tensor(inflated.position(inflated.goal).tolist(), dtype=F64)).norm(dim=-1).mean())
    (note,) = ax.texts
    assert f"paths' mean {miss:.2f} m" in note.get_text() and "g = 0" in note.get_text()
    _png(fig, tmp_path / "trajectories.png")
    with pytest.raises(ValueError):
        trajectories_figure(system, states[..., :2])


def test_tail_trajectories_are_the_costliest_paths_drawn_on_top(tmp_path):
    """tail_trajectories returns the paths of the k largest costs, worst first: the same states
    as those paths in a plain sample of every path; the figure draws them in orange (red where
    they collide) above the sample."""
    system, policy = _setup()
    n = 400
    result = evaluate_policy(system, policy, n_paths=n, seed=5, chunk_size=128)
    tail, label = tail_trajectories(system, policy, result.costs, seed=5, alpha=0.05, limit=12)
    worst = torch.topk(result.costs, 12).indices
    everything = sample_trajectories(system, policy, n=n, seed=5)
    assert torch.allclose(tail, everything[:, worst], atol=1e-12)
    assert label == "the 12 costliest of the 20 in the 5 % tail of 400 paths"
    assert tail_trajectories(system, policy, result.costs, seed=5, alpha=0.02)[1] == "the 8 costliest of 400 paths"
    fig = trajectories_figure(system, everything[:, :50], policy.reference, tail=tail, tail_label=label)
    ax = fig.axes[0]
    hit, sample_hit = system.collides(tail).any(0), system.collides(everything[:, :50]).any(0)
    assert len(_path_lines(ax, "tab:orange")) == int((~hit).sum())
    assert len(_path_lines(ax, "tab:red")) == int(hit.sum()) + int(sample_hit.sum())
    on_top = _path_lines(ax, "tab:orange") + _path_lines(ax, "tab:red")
    assert min(line.get_zorder() for line in on_top) > max(line.get_zorder() for line in _path_lines(ax, "tab:blue"))
    texts = [t.get_text() for t in fig.legends[0].get_texts()]
    if (~hit).any():  # an orange line is drawn: the tail's entry names it
        assert any(t.startswith(label) for t in texts)
    else:  # every tail path collides, so is red: no orange entry, the red one names the tail
        assert any(t.endswith(f"all of {label}") for t in texts) and not any(t.startswith(label) for t in texts)
    _png(fig, tmp_path / "tail.png")


def test_cost_tail_figure_is_the_empirical_survival_function(tmp_path):
    """On costs 1, 2, ..., 100 the curve is P(J > c) = (100 − c)/100 at each sample c, on log
    axes; the VaR_0.05 marker sits at (95, 0.05) and the CVaR_0.05 line at 98 (the mean of
    96..100 plus the 95 at weight 0: the closed form of CVaR); bad input raises."""
    costs = {"a": torch.arange(1.0, 101.0, dtype=F64), "b": torch.arange(1.0, 101.0, dtype=F64) * 2}
    fig = cost_tail_figure(costs, alpha=0.05, title="tail")
    ax = fig.axes[0]
    assert ax.get_xscale() == "log" and ax.get_yscale() == "log" and ax.get_ylabel() == "P(J > c)"
    curve = ax.lines[0]
    x, y = curve.get_data()
    assert np.allclose(y, (100 - x) / 100)
    var = [line for line in ax.lines if line.get_marker() == "o"]
    assert [tuple(np.ravel(v.get_data())) for v in var] == [(95.0, 0.05), (190.0, 0.05)]
    cvar = [line for line in ax.lines if line.get_linestyle() == "--"]
    assert [line.get_xdata()[0] for line in cvar] == pytest.approx([98.0, 196.0])
    assert cvar[0].get_xdata()[0] == pytest.approx(CVaR(0.05).value(costs["a"]).item())
    _png(fig, tmp_path / "tail.png")
    for bad in ({}, {"a": torch.tensor([0.0, 1.0])}):
        with pytest.raises(ValueError):
            cost_tail_figure(bad)
    with pytest.raises(ValueError, match="alpha=1.5"):
        cost_tail_figure(costs, alpha=1.5)


def test_policy_figure_draws_v_and_the_gain(tmp_path):
    """One step line of v per control and policy, v_ref dotted, and the gain Λ as an image
    holding exactly its entries, on one colour scale symmetric about 0."""
    system, policy = _setup()
    other = Policy(torch.full((system.steps, 1), 0.3, dtype=F64), policy.reference, system.horizon,
                   2 * policy.gain.detach())
    fig = policy_figure({"p": policy, "q": other}, system.horizon, v_ref=torch.zeros(system.steps, 1),
                        control_names=system.control_names, state_names=system.state_names)
    v_axis = fig.axes[0]
    assert len(v_axis.lines) == 3 and v_axis.lines[-1].get_linestyle() == ":"
    assert np.allclose(v_axis.lines[1].get_ydata()[:-1], 0.3)
    images = [ax.images[0] for ax in fig.axes if ax.images]
    assert [np.asarray(im.get_array()).tolist() for im in images] == [policy.gain.tolist(), other.gain.tolist()]
    assert images[0].get_clim() == pytest.approx((-2.0, 2.0))  # max |Λ| over both: 2 × 1.0
    assert [t.get_text() for t in fig.axes[1].get_xticklabels()] == list(system.state_names)
    _png(fig, tmp_path / "policy.png")


def test_cost_density_figure(tmp_path):
    """One curve and one dashed CVaR_0.05 line per label; each curve is a density of log10 J
    (integrates to ≈ 1 over the plotted grid); non-positive costs with log_x raise."""
    gen = torch.Generator().manual_seed(0)
    costs = {f"alpha={a}": 1.0 + a * torch.empty(5000, dtype=F64).exponential_(generator=gen)
             for a in (1.0, 0.2, 0.05)}
    fig = cost_density_figure(costs, title="densities")
    ax = fig.axes[0]
    curves = [line for line in ax.lines if line.get_linestyle() == "-"]
    dashed = [line for line in ax.lines if line.get_linestyle() == "--"]
    assert len(curves) == 3 and len(dashed) == 3
    for line, c in zip(dashed, costs.values()):
        assert line.get_xdata()[0] == pytest.approx(CVaR(0.05).value(c).item())
    for line in curves:
        x, y = line.get_data()
        assert np.trapezoid(y, np.log10(x)) == pytest.approx(1.0, abs=0.02)  # KDE mass beyond the pad
    _png(fig, tmp_path / "density.png")
    cost_density_figure({"a": np.array([0.5, 1.0, 2.0])}, log_x=False, log_y=True)
    with pytest.raises(ValueError):
        cost_density_figure({"a": torch.tensor([0.0, 1.0])})
    with pytest.raises(ValueError):
        cost_density_figure({})


def test_gradient_norm_figure(tmp_path):
    """One line per γ on a log y axis; negative or non-finite norms raise."""
    histories = {f"γ = {g}": list(np.geomspace(10.0, 1e-3 * (1 + g), 50)) for g in (0.0, 0.1, 0.5)}
    fig = gradient_norm_figure(histories, title="gradient norm")
    ax = fig.axes[0]
    assert len(ax.lines) == 3 and ax.get_yscale() == "log" and ax.get_xlabel() == "iteration"
    assert [t.get_text() for t in ax.get_legend().get_texts()] == list(histories)
    _png(fig, tmp_path / "grad.png")
    for bad in ([1.0, -1.0], [1.0, math.nan], []):
        with pytest.raises(ValueError):
            gradient_norm_figure({"γ = 0": bad})


def test_simulation_threads_share_the_cpu_threads_among_the_workers_and_restore_the_count():
    """Inside, each of the workers gets torch's threads // workers (never fewer than 1); after,
    even on an error, the count it had; on a CUDA device nothing changes."""
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        with simulation_threads("cpu"):
            assert torch.get_num_threads() == 1
        assert torch.get_num_threads() == 2
        with pytest.raises(RuntimeError, match="inside"):
            with simulation_threads("cpu"):
                raise RuntimeError("inside")
        assert torch.get_num_threads() == 2
        torch.set_num_threads(4)
        with simulation_threads("cpu", workers=2):
            assert torch.get_num_threads() == 2
        with simulation_threads("cpu", workers=3):
            assert torch.get_num_threads() == 1
        torch.set_num_threads(1)
        with simulation_threads("cpu"):
            assert torch.get_num_threads() == 1
        torch.set_num_threads(2)
        with simulation_threads("cuda"):
            assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_a_result_survives_its_json_round_trip():
    """from_dict(to_dict(r)) gives r back, field for field, without the costs: what the study's
    stage files store and read when a study resumes."""
    import json

    system, policy = _setup()
    result = evaluate_policy(system, policy, n_paths=400, seed=3, chunk_size=128, risk=CVaR(0.1))
    back = EvaluationResult.from_dict(json.loads(json.dumps(result.to_dict())))
    assert back.to_dict() == result.to_dict() and back.costs is None
    assert back.collision_rate == result.collision_rate and back.quantiles == result.quantiles
