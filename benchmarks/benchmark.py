"""Throughput and memory of risk_control against torchsde and a plain autograd loop (System B, float32).

    python benchmarks/benchmark.py --out results.json          # the full run (minutes)
    python benchmarks/benchmark.py --quick                     # a smoke run (about a minute)
    python benchmarks/benchmark.py --sections evaluation       # the evaluation alone
    python benchmarks/benchmark.py --sections reference        # the reference solvers alone
    python benchmarks/benchmark.py --sections small_n --threads 1  # the project against JAX at small N
    python benchmarks/benchmark.py --sections runs             # whole runs, as a user starts them

One run measures, interleaved on the same machine and the same work (the package's Astrobee,
S = 200, a tracking policy with a nonzero gain, non-uniform weights):

- training: forward + backward sample-steps/s of (a) the project's adjoint
  engine (with the constant gain, and with a time-varying gain of 10 segments, each equal to
  the constant one, as ``policy=time_varying`` trains) and its autograd ``simulate``;
  (b) ``torchsde.sdeint(method="euler")`` fed our pre-drawn increments, costs from its returned states, backward through
  its output; (c) a per-step autograd loop written the obvious way;
- evaluation: forward-only sample-steps/s over 10^6 fresh paths in chunks,
  noise generation, costs and collision checks included (the project's row runs
  evaluate_policy's chunk_rollouts, with its worker threads), against its ceiling, the
  noise alone drawn as one stream, and the noise alone drawn by the same workers;
- memory: peak RSS per sample-step of one training step, each in a fresh process (3 of them);
- small_n: the adjoint and the compiled engine's gradients against a JAX peer,
  ``jax.jit(jax.value_and_grad(loss))`` over ``jax.lax.scan`` of the same problem
  (benchmarks/jax_peer.py), at N = 256 to 32768, interleaved: per-gradient seconds (min, median,
  max), the compile times apart, and the peer's and the compiled engine's costs checked against
  the adjoint's on the same increments.

The baselines (b) and (c) call the system's own public methods (``drift``, ``diffusion``,
``running_cost``, ``terminal_cost``, ``collides``), as a user who writes the loop by hand does, so
every row simulates the same model: a ratio to (b) or (c) is what the project's engine gains over
that hand-written loop, and (b) against (c) is torchsde's own cost. Timings are medians over
repeats after a warm-up; every method's costs are checked against the adjoint engine's first,
and each evaluation row's collision rate is recorded (the rows that simulate count the same).
"""
from __future__ import annotations

import argparse
import datetime
import importlib.util
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor

# OpenMP reads its wait policy once, at start-up: set it before torch loads. On a shared
# machine libgomp's default spin-waiting lets idle worker threads steal the cores (every
# method then runs several times slower); "passive" makes them sleep.
for _i, _arg in enumerate(sys.argv[1:], 1):
    if _arg.startswith("--omp-wait="):
        os.environ["OMP_WAIT_POLICY"] = _arg.split("=", 1)[1].upper()
    elif _arg == "--omp-wait" and _i + 1 < len(sys.argv):
        os.environ["OMP_WAIT_POLICY"] = sys.argv[_i + 1].upper()

import torch  # noqa: E402

from risk_control import engines  # noqa: E402
from risk_control.io.atomic import atomic_write_text  # noqa: E402
from risk_control.engines import weighted_gradient  # noqa: E402
from risk_control.engines.adjoint import adjoint_gradient  # noqa: E402
from risk_control.evaluation import chunk_rollouts, default_workers, simulation_threads  # noqa: E402
from risk_control.feedback import TimeVaryingFeedback  # noqa: E402
from risk_control.policy import Policy  # noqa: E402
from risk_control.simulation import NoiseSource, simulate  # noqa: E402
from risk_control.systems import Astrobee  # noqa: E402

DTYPE = torch.float32
TRAIN_SEED, EVAL_SEED = 0, 1
SECTIONS = ("training", "evaluation", "memory", "reference", "small_n", "runs")
SMALL_SIZES = (256, 1024, 4096, 32768)  # the small_n section's path counts


# ----- the problem ------------------------------------------------------------
def make_problem(steps: int) -> tuple[Astrobee, Policy]:
    """System B and a tracking policy: a dynamically consistent reference that weaves
    between the discs at 1.2 radii from their centres (inside the penalty margin, as
    docs/method.md §5's trained reference does), its feedforward force, and a PD gain (nonzero,
    slightly perturbed)."""
    system = Astrobee(steps=steps).to(DTYPE)
    s = torch.linspace(0.0, 1.0, steps + 1, dtype=torch.float64)
    px = 6.0 * (3 * s**2 - 2 * s**3)  # rest to rest
    ramp = torch.clamp(torch.minimum(px, 6.0 - px), max=1.0)  # leave and reach y = 0
    # y = −0.29 at x = 1.5 and 4.5, +0.24 at x = 3: 0.54 m = 1.2 r from the discs (1.5, 0.25),
    # (3, −0.3), (4.5, 0.25) of radius 0.45
    py = (-0.265 * torch.cos(2 * torch.pi * (px - 1.5) / 3.0) - 0.025) * ramp
    dt, mass = system.dt, system.mass
    pos = torch.stack([px, py], -1)
    vel = torch.cat([(pos[1:] - pos[:-1]) / dt, torch.zeros(1, 2, dtype=torch.float64)])
    reference = torch.zeros(steps + 1, 6, dtype=torch.float64)
    reference[:, :2], reference[:, 3:5] = pos, vel
    feedforward = torch.zeros(steps, 3, dtype=torch.float64)
    feedforward[:, :2] = mass * (vel[1:] - vel[:-1]) / dt  # θ stays 0: body = world frame
    gain = torch.zeros(3, 6, dtype=torch.float64)
    gain[0, 0] = gain[1, 1] = -0.1  # N/m: a 0.1 rad/s loop on 9.58 kg
    gain[0, 3] = gain[1, 4] = -2.0  # N s/m: damping ratio ≈ 1
    gain[2, 2], gain[2, 5] = -1.6e-3, -3.2e-2  # the same loop on the 0.162 kg m² inertia
    gain += 1e-4 * torch.randn(3, 6, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    return system, Policy(feedforward.to(DTYPE), reference.to(DTYPE), system.horizon, gain=gain.to(DTYPE))


def make_weights(n_paths: int) -> torch.Tensor:
    """Non-uniform ζ-like weights with mean ≈ 1."""
    return 2.0 * torch.rand(n_paths, generator=torch.Generator().manual_seed(2), dtype=DTYPE)


# ----- (c) the plain loop, and what both baselines share --------------------------
# Both baselines step the package's own Astrobee through its public System methods (drift,
# diffusion, running_cost, terminal_cost, collides): the code a user writes by hand around the
# library's model, with autograd recording every step. The project's engines run the same model
# through their own sweeps, so each ratio measures the engine, not a different model.
def penalty(system: Astrobee, feedforward: torch.Tensor, gain: torch.Tensor) -> torch.Tensor:
    """c_v Δt Σ_k |v_k|² + c_λ |Λ|²: the controls' price in every path's cost."""
    return system.feedforward_weight * system.dt * (feedforward**2).sum() + system.gain_weight * (gain**2).sum()


def plain_rollout(system: Astrobee, feedforward, gain, reference, noise):
    """Costs (N,) and collision flags (N,) of u = v_k + Λ (x − x_ref,k) by the per-step
    Euler–Maruyama loop over the system's methods (its noise is additive: σ is (n, d))."""
    dt = system.dt
    x = system.x0.expand(noise.shape[1], -1)
    running, collided = 0.0, system.collides(x)
    for k in range(system.steps):
        t = k * dt
        u = feedforward[k] + (x - reference[k]) @ gain.T
        running = running + system.running_cost(t, x, u, reference[k]) * dt
        x = x + system.drift(t, x, u) * dt + noise[k] @ system.diffusion(t, x).T
        collided = collided | system.collides(x)
    return running + system.terminal_cost(x, reference[-1]) + penalty(system, feedforward, gain), collided


# ----- (b) torchsde -------------------------------------------------------------
def torchsde_rollout(system: Astrobee, policy: Policy, noise: torch.Tensor):
    """Costs (N,) and collisions (N,) from ``torchsde.sdeint`` states (S+1, N, n).

    Time is the step index (dt = 1, the drift scaled by Δt), so torchsde steps exactly on
    the grid; the increments are ours, served by a BrownianMotion-like object. The costs are
    the system's, on all the returned states at once.
    """
    import torchsde

    class PreDrawn(torchsde.BaseBrownian):
        def __init__(self, increments):
            self.increments = increments

        def __call__(self, ta, tb=None, return_U=False, return_A=False):
            k = int(ta)
            if tb is None or int(tb) != k + 1 or float(ta) != k:
                raise ValueError(f"pre-drawn increments serve grid steps only, got ({ta}, {tb})")
            return self.increments[k]

        def __repr__(self):
            return f"PreDrawn{tuple(self.increments.shape)}"

        dtype = property(lambda self: self.increments.dtype)
        device = property(lambda self: self.increments.device)
        shape = property(lambda self: self.increments.shape[1:])
        levy_area_approximation = "none"

    dt = system.dt

    class Model(torch.nn.Module):
        noise_type, sde_type = "additive", "ito"

        def f(self, t, y):
            k = int(t)
            return system.drift(k * dt, y, policy(k, y)) * dt

        def g(self, t, y):
            return system.diffusion(int(t) * dt, y).expand(y.shape[0], -1, -1)

        def g_prod(self, t, y, v):  # torchsde's hook for additive noise: no (N, n, d) bmm
            return v @ system.diffusion(int(t) * dt, y).T

    steps, n_paths, _ = noise.shape
    y0 = system.x0.expand(n_paths, -1)
    ts = torch.arange(steps + 1, dtype=noise.dtype)
    ys = torchsde.sdeint(Model(), y0, ts, method="euler", dt=1.0, bm=PreDrawn(noise))
    reference = policy.reference[:-1, None, :]
    controls = policy.feedforward[:, None, :] + (ys[:-1] - reference) @ policy.gain.T
    running = system.running_cost(0.0, ys[:-1], controls, reference).sum(0) * dt  # Astrobee's f ignores t
    terminal = system.terminal_cost(ys[-1], policy.reference[-1])
    return running + terminal + penalty(system, policy.feedforward, policy.gain), system.collides(ys).any(0)


def time_varying(policy: Policy, segments: int = 10) -> Policy:
    """``policy`` with its gain as a time-varying one: ``segments`` matrices, each equal to it
    (the same closed loop and, with the default penalty scale 1/M, the same costs)."""
    m, n = policy.gain.shape
    feedback = TimeVaryingFeedback(n, m, policy.horizon, segments=segments, dtype=policy.gain.dtype)
    with torch.no_grad():
        feedback.gains.copy_(policy.gain.detach().expand(segments, m, n))
    return Policy(policy.feedforward.detach(), policy.reference, policy.horizon, feedback=feedback)


# ----- the methods, each one training step on (noise, weights) -----------------
def train_step(method: str, system: Astrobee, policy: Policy, noise, weights):
    """One forward + backward; returns the costs (N,) for the agreement check."""
    params = (policy.feedforward, policy.gain)
    n_paths = noise.shape[1]
    if method == "adjoint_tv":
        varying = _TIME_VARYING.setdefault(id(policy), time_varying(policy))
        varying.zero_grad(set_to_none=False)
        return weighted_gradient(system, varying, noise, weights, engine="adjoint").costs
    if method == "adjoint":
        if "adjoint" in engines.ENGINES:  # the registered engine
            policy.zero_grad(set_to_none=False)
            return weighted_gradient(system, policy, noise, weights, engine="adjoint").costs
        rollout, _ = adjoint_gradient(system, policy, noise, weights / n_paths)
        return rollout.costs
    if method in ("autograd", "compiled"):
        policy.zero_grad(set_to_none=False)
        return weighted_gradient(system, policy, noise, weights,
                                 engine="reverse" if method == "autograd" else "compiled").costs
    if method == "torchsde":
        costs, _ = torchsde_rollout(system, policy, noise)
    elif method == "plain":
        costs, _ = plain_rollout(system, policy.feedforward, policy.gain, policy.reference, noise)
    else:
        raise ValueError(f"method={method!r}")
    torch.autograd.grad((weights * costs).sum() / n_paths, params)
    return costs.detach()


_TIME_VARYING: dict[int, Policy] = {}  # the time-varying copy of each policy, built once


def eval_pass(method: str, system: Astrobee, policy: Policy, n_paths: int, chunk: int) -> float:
    """Fresh noise (drawn on the system's device), costs and collisions over n_paths in chunks;
    returns the collision rate."""
    if method == "adjoint":  # what evaluate_policy runs, without its statistics
        hits = sum(int(rollout.collided.sum()) for *_, rollout in
                   chunk_rollouts(system, policy, n_paths=n_paths, seed=EVAL_SEED, chunk_size=chunk))
        return hits / n_paths
    if method in ("noise", "noise_workers"):  # the ceilings: one drawing stream, and evaluate_policy's workers
        draw_noise(system, n_paths, chunk, 1 if method == "noise" else default_workers(system.device))
        return 0.0
    hits = 0
    with torch.no_grad():
        for _, _, dw in NoiseSource.for_system(system, EVAL_SEED).chunks(n_paths, chunk, dtype=DTYPE,
                                                                           device=system.device):
            if method == "autograd":
                collided = simulate(system, policy, dw).collided
            else:
                collided = plain_rollout(system, policy.feedforward, policy.gain, policy.reference, dw)[1]
            hits += int(collided.sum())
    return hits / n_paths


def draw_noise(system: Astrobee, n_paths: int, chunk: int, workers: int) -> None:
    """The increments alone over n_paths in chunks, drawn by ``workers`` threads at once (torch's
    threads shared among them), each chunk into a reused buffer as evaluate_policy draws them."""
    source, draw = NoiseSource.for_system(system, EVAL_SEED), dict(dtype=DTYPE, device=system.device)
    free = [torch.empty(system.steps, chunk, system.noise_dim, **draw) for _ in range(workers)]

    def fill(bounds: tuple[int, int]) -> None:
        lo, hi = bounds
        buffer = free.pop()  # never empty: at most `workers` fills run at once
        source.increments(lo, hi, **draw, out=buffer if hi - lo == chunk else None)
        free.append(buffer)

    with simulation_threads(system.device, workers), ThreadPoolExecutor(workers) as pool:
        list(pool.map(fill, [(lo, min(lo + chunk, n_paths)) for lo in range(0, n_paths, chunk)]))


def interleaved(calls: dict, repeats: int, warmups: dict | None = None) -> dict[str, dict[str, list[float]]]:
    """Wall and process-CPU times of each call: a warm-up (the call itself, or ``warmups``),
    then ``repeats`` interleaved rounds. CPU time is a cross-check on a shared machine."""
    for call in (warmups or calls).values():
        call()
    times = {name: {"wall": [], "cpu": []} for name in calls}
    for _ in range(repeats):
        for name, call in calls.items():
            wall, cpu = time.perf_counter(), time.process_time()
            call()
            times[name]["cpu"].append(time.process_time() - cpu)
            times[name]["wall"].append(time.perf_counter() - wall)
    return times


def _summary(times: dict[str, list[float]], sample_steps: int) -> dict:
    """The median round, and the spread over the rounds: rates from the slowest and the fastest."""
    wall = statistics.median(times["wall"])
    return {"seconds": wall, "rate": sample_steps / wall, "rate_min": sample_steps / max(times["wall"]),
            "rate_max": sample_steps / min(times["wall"]), "cpu_seconds": statistics.median(times["cpu"]),
            "all_seconds": times["wall"]}


def _spread(row: dict) -> str:
    return f"{row['rate_min'] / 1e6:.2f}–{row['rate_max'] / 1e6:.2f}" if "rate_min" in row else "—"


# ----- small N: the adjoint engine against a JAX peer ------------------------------
def _relative(a, b) -> float:
    """‖a − b‖ / ‖b‖ of two arrays (anything numpy reads), in float64."""
    import numpy as np

    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def peer_agreement(peer, system: Astrobee, policy: Policy, noise, weights) -> dict:
    """The JAX peer's costs (max relative, per path) and gradients (relative norm) against the adjoint
    engine's on the same increments and weights."""
    import numpy as np

    costs = train_step("adjoint", system, policy, noise, weights).numpy()
    (_, peer_costs), (grad_v, grad_gain) = peer()
    return {"costs": float(np.max(np.abs(np.asarray(peer_costs, dtype=np.float64) - costs) / np.abs(costs))),
            "grad_feedforward": _relative(grad_v, policy.feedforward.grad.numpy()),
            "grad_gain": _relative(grad_gain, policy.gain.grad.numpy())}


def small_n(system: Astrobee, policy: Policy, sizes, repeats: int) -> dict:
    """At each N: the agreement check, the JAX and the compiled engine's compile times (their first
    calls, outside the rounds), then the adjoint gradient, the compiled engine's and the compiled
    JAX one interleaved, repeats × max(1, 4096 // N) rounds."""
    import jax_peer  # benchmarks/, the script's folder, is on sys.path

    out = {}
    for n_paths in sizes:
        noise = NoiseSource.for_system(system, TRAIN_SEED).increments(0, n_paths, dtype=DTYPE)
        weights = make_weights(n_paths)
        peer = jax_peer.Peer(system, policy, noise, weights)
        compile_seconds = {"jax": peer.compile()}
        began = time.perf_counter()
        compiled_costs = train_step("compiled", system, policy, noise, weights)
        compile_seconds["compiled"] = time.perf_counter() - began
        agreement = peer_agreement(peer, system, policy, noise, weights)   # the adjoint's costs, then the peer's
        adjoint_costs = train_step("adjoint", system, policy, noise, weights)
        agreement["compiled_costs"] = _relative(compiled_costs.numpy(), adjoint_costs.numpy())
        rounds = repeats * max(1, 4096 // n_paths)
        times = interleaved({"adjoint": lambda: train_step("adjoint", system, policy, noise, weights),
                             "compiled": lambda: train_step("compiled", system, policy, noise, weights),
                             "jax": peer}, rounds)
        rows = {m: {**_summary(t, n_paths * system.steps), "seconds_min": min(t["wall"]),
                    "seconds_max": max(t["wall"])} for m, t in times.items()}
        out[n_paths] = {"rounds": rounds, "compile_seconds": compile_seconds, "agreement": agreement,
                        "methods": rows, "ratio": {m: rows[m]["rate"] / rows["jax"]["rate"]
                                                   for m in ("adjoint", "compiled")}}
        print(f"small_n N={n_paths}: adjoint {rows['adjoint']['seconds'] * 1e3:.1f} ms, compiled "
              f"{rows['compiled']['seconds'] * 1e3:.1f} ms (compile {compile_seconds['compiled']:.1f} s), jax "
              f"{rows['jax']['seconds'] * 1e3:.1f} ms (compile {compile_seconds['jax']:.2f} s), agreement "
              + ", ".join(f"{k} {v:.1e}" for k, v in agreement.items()), flush=True)
        noise = peer = None
    return out


def _small_n_lines(small: dict) -> list[str]:
    """The small_n rows: per-gradient milliseconds, the rate, project/JAX (the ratio of the rates:
    above 1, the project is faster) and each compiled row's first call (its compile)."""
    names = {"adjoint": "project: adjoint engine", "compiled": "project: compiled engine",
             "jax": "JAX jit(value_and_grad), lax.scan"}
    lines = [f"small N, forward + backward per gradient ({small['threads']}), JAX {small['jax']}",
             f"  {'N':>6}  {'method':<36}{'min ms':>9}{'median ms':>11}{'max ms':>9}{'M/s':>8}"
             f"{'project/JAX':>13}{'compile s':>11}"]
    for n_paths, entry in small["sizes"].items():
        for method, row in entry["methods"].items():
            ratio, compile_s = entry["ratio"].get(method), entry["compile_seconds"].get(method)
            lines.append(f"  {n_paths:>6}  {names[method]:<36}{row['seconds_min'] * 1e3:>9.1f}"
                         f"{row['seconds'] * 1e3:>11.1f}{row['seconds_max'] * 1e3:>9.1f}{row['rate'] / 1e6:>8.2f}"
                         f"{'' if ratio is None else format(ratio, '.2f') + '×':>13}"
                         f"{'' if compile_s is None else format(compile_s, '.2f'):>11}")
    return lines


# ----- memory: one training step in a fresh process -----------------------------
def _rss_kib(key: str) -> int:
    with open("/proc/self/status") as status:
        return next(int(line.split()[1]) for line in status if line.startswith(key))


def memory_probe(method: str, n_paths: int, steps: int) -> dict:
    """Peak RSS growth of one training step, setup (noise, weights) excluded."""
    system, policy = make_problem(steps)
    noise = NoiseSource.for_system(system, TRAIN_SEED).increments(0, n_paths, dtype=DTYPE)
    weights = make_weights(n_paths)
    try:  # reset the high-water mark (Linux ≥ 4.0) so setup transients do not count
        with open("/proc/self/clear_refs", "w") as refs:
            refs.write("5")
        before = _rss_kib("VmRSS:")
    except OSError:
        import resource

        before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    train_step(method, system, policy, noise, weights)
    peak = _rss_kib("VmHWM:")
    growth = (peak - before) * 1024
    return {"bytes_per_sample_step": growth / (n_paths * steps), "peak_growth_mib": growth / 2**20}


def measure_memory(method: str, n_paths: int, steps: int, threads: int, rounds: int) -> dict:
    """The median of ``rounds`` probes, each in a fresh process, with their range."""
    probes = []
    for _ in range(rounds):
        out = subprocess.run([sys.executable, __file__, "--memory-probe", method, "--probe-paths", str(n_paths),
                              "--steps", str(steps), "--threads", str(threads)],
                             capture_output=True, text=True, check=True)
        probes.append(json.loads(out.stdout.strip().splitlines()[-1])["bytes_per_sample_step"])
    return {"bytes_per_sample_step": statistics.median(probes), "bytes_min": min(probes), "bytes_max": max(probes),
            "rounds": rounds}


# ----- report ---------------------------------------------------------------------
def machine() -> dict:
    cpu = platform.processor()
    try:
        with open("/proc/cpuinfo") as info:
            cpu = next(line.split(":", 1)[1].strip() for line in info if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version()}


def _ratio(value: float, base: float | None, higher_is_better: bool = True) -> str:
    if base is None or value is None or base == 0:
        return "—"
    return f"{(value / base if higher_is_better else base / value):.1f}×"


def table(results: dict) -> str:
    names = {"adjoint": "project: adjoint engine", "adjoint_tv": "project: adjoint, time-varying gain",
             "autograd": "project: simulate + autograd",
             "torchsde": "(b) torchsde.sdeint euler", "plain": "(c) plain autograd loop, System methods"}
    eval_names = {"adjoint": "project: evaluate_policy's chunk_rollouts", "autograd": "project: simulate, no_grad",
                  "plain": "(c) plain loop, no_grad", "noise": "NoiseSource increments alone (a ceiling)",
                  "noise_workers": "the increments alone, by the same workers"}
    lines = [f"{results['machine']['cpu']}, {results['machine']['cores']} cores, {results['threads']} threads, "
             f"OMP_WAIT_POLICY {results['omp_wait_policy']}, torch {results['torch']}, {results['date']}, "
             f"load average {results['load_average_start'][0]:.1f} at start"]
    if results["training"] or results.get("evaluation") or results.get("memory"):   # the columns of those rows
        lines.append(f"{'figure':<48}{'median':>10}{'min–max':>14}{'vs (b)':>9}{'vs (c)':>9}")
    for n_paths, rows in results["training"].items():
        lines.append(f"training, N = {n_paths} (M sample-steps/s, forward + backward)")
        for method, row in rows.items():
            b, c = rows.get("torchsde", {}).get("rate"), rows.get("plain", {}).get("rate")
            constant = rows.get("adjoint", {}).get("rate")
            share = f"  ({row['rate'] / constant:.2f} of the constant gain's rate)" \
                if method == "adjoint_tv" and constant else ""
            lines.append(f"  {names[method]:<46}{row['rate'] / 1e6:>10.2f}{_spread(row):>14}"
                         f"{_ratio(row['rate'], b):>9}{_ratio(row['rate'], c):>9}{share}")
    ev = results.get("evaluation")
    if ev:
        lines.append(f"evaluation, N = {ev['paths']} in chunks of {ev['chunk']}, {ev.get('workers', 1)} worker(s) "
                     "(M sample-steps/s, noise included)")
        noise = ev["methods"].get("noise", {}).get("rate")
        both = ev["methods"].get("noise_workers", {}).get("rate")
        for method, row in ev["methods"].items():
            c = ev["methods"].get("plain", {}).get("rate")
            share = ""
            if noise and not method.startswith("noise"):
                share = f"  ({row['rate'] / noise:.2f} of the noise rate" + \
                    (f", {row['rate'] / both:.2f} of the workers' noise rate)" if both and method == "adjoint" else ")")
            lines.append(f"  {eval_names[method]:<46}{row['rate'] / 1e6:>10.2f}{_spread(row):>14}{'—':>9}"
                         f"{_ratio(row['rate'], c):>9}{share}")
    mem = results.get("memory")
    if mem:
        lines.append(f"training memory, N = {mem['paths']} (peak bytes per sample-step; ratio = saving)")
        for method, row in mem["methods"].items():
            b, c = mem["methods"].get("torchsde", {}).get("bytes_per_sample_step"), \
                mem["methods"].get("plain", {}).get("bytes_per_sample_step")
            v = row["bytes_per_sample_step"]
            spread = f"{row['bytes_min']:.1f}–{row['bytes_max']:.1f}" if "bytes_min" in row else "—"
            lines.append(f"  {names[method]:<46}{v:>10.1f}{spread:>14}{_ratio(v, b, False):>9}"
                         f"{_ratio(v, c, False):>9}")
    if results.get("small_n"):
        lines += _small_n_lines(results["small_n"])
    return "\n".join(lines)


def reference_solves(quick: bool) -> dict:
    """Each reference solver on each preset (no cache): wall time, cost, the first-order test
    (‖∇F‖ relative to its value at the last stage's start), converged, min clearance."""
    import warnings

    from risk_control.simulation.reference import ReferenceWarning, solve_reference
    from risk_control.systems import Astrobee, Unicycle

    out = {}
    for system in (Unicycle(steps=50), Astrobee(steps=50)) if quick else (Unicycle(), Astrobee()):
        for solver in ("lbfgs", "newton"):
            began = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", ReferenceWarning)
                ref = solve_reference(system, solver=solver)
            row = {"seconds": time.perf_counter() - began, "cost": ref.cost, "gradient_norm": ref.gradient_norm,
                   "relative_gradient": ref.gradient_norm / ref.initial_gradient_norm, "iterations": ref.iterations,
                   "converged": ref.converged, "min_clearance": ref.min_clearance, "start": ref.start}
            out[f"{system.name}/{solver}"] = row
            print(f"reference {system.name} {solver}: {row['seconds']:.1f} s, cost {ref.cost:.4g}, "
                  f"|grad F| {ref.gradient_norm:.2e} ({row['relative_gradient']:.1e} of the last stage's start), "
                  f"{'converged' if ref.converged else 'NOT converged'}, {ref.iterations} iterations, "
                  f"clearance {ref.min_clearance:.3f} r", flush=True)
        lbfgs, newton = out[f"{system.name}/lbfgs"], out[f"{system.name}/newton"]
        print(f"reference {system.name}: newton / lbfgs wall time "
              f"{newton['seconds'] / lbfgs['seconds']:.2f}", flush=True)
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="small sizes and few repeats: a smoke run")
    parser.add_argument("--out", default=None, help="write the results as JSON here")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=None, help="timed rounds per figure (default 5, quick 2)")
    parser.add_argument("--eval-paths", type=int, default=None, help="default 10^6 (quick 65536)")
    parser.add_argument("--eval-chunk", type=int, default=65536)
    parser.add_argument("--omp-wait", choices=("active", "passive"), default=None,
                        help="OMP_WAIT_POLICY for this run and its memory probes (default: the environment's)")
    parser.add_argument("--sections", nargs="+", choices=SECTIONS, default=list(SECTIONS),
                        help="what to measure (default: all); e.g. --sections evaluation for the evaluation alone")
    parser.add_argument("--open-loop", action="store_true",
                        help="the policy's gain set to 0, so that noisy paths collide: a check that the evaluation "
                             "rows count the same collisions")
    parser.add_argument("--memory-probe", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--probe-paths", type=int, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if importlib.util.find_spec("torchsde") is None and "training" in args.sections:
        parser.error("torchsde is not installed, and baseline (b) needs it: pip install -e '.[bench]'")
    if importlib.util.find_spec("jax") is None and "small_n" in args.sections:
        parser.error("jax is not installed, and the small_n section's JAX rows need it: pip install -e '.[bench]'")
    if "small_n" in args.sections:  # before anything imports jax: XLA reads its flags once
        import jax_peer

        xla_threads = jax_peer.configure_threads(args.threads)
    torch.set_num_threads(args.threads)
    if args.memory_probe:
        print(json.dumps(memory_probe(args.memory_probe, args.probe_paths, args.steps)))
        return 0
    sizes = (1024, 4096) if args.quick else (4096, 32768)
    repeats = args.repeats or (2 if args.quick else 5)
    eval_paths = args.eval_paths or (65536 if args.quick else 10**6)
    methods = ("adjoint", "adjoint_tv", "autograd", "torchsde", "plain")
    system, policy = make_problem(args.steps)
    if args.open_loop:
        policy = Policy(policy.feedforward, policy.reference, system.horizon, gain=torch.zeros_like(policy.gain))
    results = {"date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
               "machine": machine(), "torch": torch.__version__, "threads": torch.get_num_threads(),
               "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "unset (libgomp spins)"),
               "load_average_start": os.getloadavg(), "steps": args.steps, "dtype": str(DTYPE),
               "open_loop": args.open_loop, "repeats": repeats, "training": {}, "agreement": {}}
    for n_paths in sizes if "training" in args.sections else ():
        noise = NoiseSource.for_system(system, TRAIN_SEED).increments(0, n_paths, dtype=DTYPE)
        weights = make_weights(n_paths)
        reference = train_step("adjoint", system, policy, noise, weights)
        for method in methods[1:]:  # the same work: every method's costs against the adjoint engine's
            costs = train_step(method, system, policy, noise, weights)
            results["agreement"][f"{method}@{n_paths}"] = float(((costs - reference).abs() / reference.abs()).max())
        times = interleaved({m: (lambda m=m: train_step(m, system, policy, noise, weights)) for m in methods}, repeats)
        results["training"][n_paths] = {m: _summary(t, n_paths * args.steps) for m, t in times.items()}
        print(f"training N={n_paths}: " + ", ".join(f"{m} {r['seconds']:.3f}s (cpu {r['cpu_seconds']:.3f}s)"
                                                    for m, r in results["training"][n_paths].items()), flush=True)
        noise = None  # the increments go before the next size is drawn
    if "small_n" in args.sections:
        import jax

        results["small_n"] = {"threads": f"{torch.get_num_threads()} torch thread(s), {xla_threads}",
                              "jax": jax.__version__, "sizes": small_n(system, policy, SMALL_SIZES, repeats)}
    if "evaluation" in args.sections:
        eval_methods = ("adjoint", "autograd", "plain", "noise", "noise_workers")
        rates = {}
        times = interleaved({m: (lambda m=m: rates.__setitem__(m, eval_pass(m, system, policy, eval_paths,
                                                                             args.eval_chunk)))
                             for m in eval_methods}, 2 if args.quick else 3,
                            warmups={m: (lambda m=m: eval_pass(m, system, policy, 4096, 4096)) for m in eval_methods})
        results["evaluation"] = {"paths": eval_paths, "chunk": args.eval_chunk, "collision_rate": rates,
                                 "workers": default_workers(system.device),
                                 "methods": {m: _summary(t, eval_paths * args.steps) for m, t in times.items()}}
        print("evaluation: " + ", ".join(f"{m} {r['seconds']:.2f}s (cpu {r['cpu_seconds']:.2f}s)"
                                         for m, r in results["evaluation"]["methods"].items()), flush=True)
    if "memory" in args.sections:
        mem_paths = sizes[-1]
        results["memory"] = {"paths": mem_paths, "methods": {m: measure_memory(m, mem_paths, args.steps, args.threads,
                                                                               1 if args.quick else 3)
                                                             for m in methods}}
    if "reference" in args.sections:
        results["reference"] = reference_solves(args.quick)
    if "runs" in args.sections:  # whole runs in fresh processes (benchmarks/whole_runs.py)
        import whole_runs

        results["runs"] = whole_runs.whole_runs(args.quick)
        print(whole_runs.table(results["runs"]))
    results["load_average_end"] = os.getloadavg()
    results["table"] = table(results)
    print(results["table"])
    if results["agreement"]:
        print("cost agreement with the adjoint engine (max relative):",
              ", ".join(f"{k} {v:.1e}" for k, v in results["agreement"].items()))
    if args.out:  # atomically: an interrupted write leaves no half file
        atomic_write_text(args.out, json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
