"""The arrays that a refactoring must leave bitwise equal: rollouts, the three engines' gradients,
the risk measures' duals, an evaluation and short training runs, at small fixed sizes.

``python tests/bitwise_arrays.py --save`` writes them to ``tests/data/bitwise_arrays.npz``
together with the machine's signature (CPU model, torch version); ``tests/test_bitwise.py``
recomputes them and compares them bit for bit on a machine of the same signature, and to
rounding (1e-9 relative in float64) on another, where the CPU's vector units may round otherwise.
"""
from __future__ import annotations

import hashlib
import json
import platform
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

FILE = Path(__file__).resolve().parent / "data" / "bitwise_arrays.npz"


def signature() -> str:
    """The CPU (model name, family, model number and a digest of its feature flags: one
    "AMD EPYC" name covers generations whose vector units round differently) and the torch and
    NumPy versions: what decides the rounding of the arrays."""
    keys = {"model name": "cpu", "cpu family": "family", "model": "model", "flags": "flags"}
    cpu: dict[str, str] = {}
    try:
        block = Path("/proc/cpuinfo").read_text().split("\n\n")[0]   # the first processor's
        for line in block.splitlines():
            key, _, value = (part.strip() for part in line.partition(":"))
            cpu.setdefault(keys.get(key, ""), value)
        cpu.pop("", None)
    except OSError:
        pass
    cpu.setdefault("cpu", platform.processor() or platform.machine())
    if "flags" in cpu:
        cpu["flags"] = hashlib.sha256(" ".join(sorted(cpu["flags"].split())).encode()).hexdigest()[:16]
    return json.dumps({**cpu, "torch": torch.__version__, "numpy": np.__version__})


def _policies(system, feedforward, states):
    from risk_control.feedback import MLPFeedback, TimeVaryingFeedback
    from risk_control.policy import Policy

    n, m = states.shape[1], feedforward.shape[1]
    gen = torch.Generator().manual_seed(3)
    linear = Policy(feedforward, states, system.horizon,
                    gain=0.1 * torch.randn(m, n, generator=gen, dtype=torch.float64))
    varying = Policy(feedforward, states, system.horizon,
                     feedback=TimeVaryingFeedback(n, m, system.horizon, segments=4, dtype=torch.float64))
    with torch.no_grad():
        for p in varying.feedback.parameters():
            p.copy_(0.05 * torch.randn(p.shape, generator=gen, dtype=torch.float64))
    torch.manual_seed(5)
    mlp = Policy(feedforward, states, system.horizon,
                 feedback=MLPFeedback(n, m, system.horizon, hidden=8, depth=1, dtype=torch.float64))
    return {"linear": linear, "varying": varying, "mlp": mlp}


def compute() -> dict[str, np.ndarray]:
    from risk_control import CVaR, Expectation, MeanCVaR, MeanUpperSemideviation, WorstCase
    from risk_control.engines import EAGER_ENGINES, weighted_gradient
    from risk_control.evaluation import evaluate_policy
    from risk_control.simulation import NoiseSource, simulate
    from risk_control.systems import Astrobee, Unicycle

    torch.set_num_threads(1)
    out: dict[str, np.ndarray] = {}
    for name, system in (("unicycle", Unicycle(steps=40)), ("astrobee", Astrobee(steps=40))):
        s, m, n = system.steps, system.control_dim, system.state_dim
        t = torch.linspace(0, 1, s + 1, dtype=torch.float64)[:, None]
        states = system.x0.to(torch.float64)[None] * (1 - t)
        feedforward = 0.1 * torch.sin(torch.arange(s * m, dtype=torch.float64)).reshape(s, m)
        noise = NoiseSource.for_system(system, seed=11).increments(0, 32).to(torch.float64)
        for kind, policy in _policies(system, feedforward, states).items():
            for scheme in ("euler", "milstein") if kind == "linear" else ("euler",):
                roll = simulate(system, policy, noise, scheme=scheme)
                out[f"{name}/{kind}/{scheme}/costs"] = roll.costs.detach().numpy()
            weights = torch.linspace(0.5, 1.5, 32, dtype=torch.float64)
            engines = EAGER_ENGINES if kind == "linear" else ("adjoint",)
            for engine in engines:
                for p in policy.params():
                    p.grad = None
                weighted_gradient(system, policy, noise, weights, engine=engine)
                out[f"{name}/{kind}/{engine}/grad"] = np.concatenate(
                    [p.grad.detach().numpy().ravel() for p in policy.params()])
    costs = torch.cos(torch.arange(101, dtype=torch.float64) * 1.7) ** 2 * 10
    for measure in (Expectation(), CVaR(0.05), WorstCase(), MeanCVaR(0.5, 0.1), MeanUpperSemideviation(0.5)):
        label = type(measure).__name__
        out[f"risk/{label}/value"] = np.array(float(measure.value(costs)))
        out[f"risk/{label}/project"] = measure.project(costs / 10).numpy()
        out[f"risk/{label}/argmax"] = measure.argmax(costs).numpy()
    system = Unicycle(steps=40)
    s, m, n = system.steps, system.control_dim, system.state_dim
    policy = _policies(system, torch.zeros(s, m, dtype=torch.float64),
                       torch.zeros(s + 1, n, dtype=torch.float64))["linear"]
    result = evaluate_policy(system, policy, n_paths=3000, seed=7, chunk_size=1000, risk=CVaR(0.1), workers=1)
    out["evaluation/costs"] = result.costs.numpy()
    out["evaluation/summary"] = np.array([result.collision_rate.estimate, result.collision_rate.low,
                                          result.collision_rate.high, result.cvar_05.estimate, result.risk.estimate,
                                          result.mean_cost.low, result.mean_cost.high])
    out.update(_training())
    return out


def _training() -> dict[str, np.ndarray]:
    from risk_control import compose_train, load_checkpoint, train

    out = {}
    with tempfile.TemporaryDirectory() as folder:
        for label, extra in (("gda", []), ("ru", ["algorithm.method=ru"]), ("mlp", ["policy=mlp", "policy.hidden=8"])):
            cfg = compose_train(["scenarios.n_paths=64", "algorithm.iterations=6", "logging.progress=false",
                                 "system.steps=40", "reference.cache=false", "reference.iterations=20",
                                 "logging.num_threads=1",
                                 f"output_dir={folder}/{label}", *extra])
            result = train(cfg)
            ckpt = load_checkpoint(result.checkpoint)
            for key, value in sorted(ckpt["policy"].items()):
                out[f"train/{label}/policy/{key}"] = value.detach().numpy()
            out[f"train/{label}/zeta"] = ckpt["zeta"].detach().numpy()
            for key in ("risk", "grad_norm", "step_norm"):
                out[f"train/{label}/history/{key}"] = np.asarray(ckpt["history"][key], dtype=np.float64)
    return out


if __name__ == "__main__":
    arrays = compute()
    print(f"{len(arrays)} arrays")
    if "--save" in sys.argv:
        np.savez(FILE, __signature__=np.array(signature()), **arrays)
        print(f"wrote {FILE}")
