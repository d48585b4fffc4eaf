"""The compiled engine: the Euler scheme compiled in blocks of steps, differentiated by autograd.

At small N the eager engines are bound by launching some fifty small kernels per step, not by
arithmetic (docs/performance.md). This engine hands :data:`BLOCK` consecutive steps of exactly
what :func:`~risk_control.simulation.sde.simulate` computes to ``torch.compile``::

    u_k     = sat(v_k + K_λ(t_k, x_k − x_ref_k))
    x_{k+1} = (x_k + b(t_k, x_k, u_k) Δt) + σ(t_k, x_k) ΔW_k
    J       = Σ_k f(t_k, x_k, u_k) Δt + g(x_S) + c_v Δt Σ_k |v_k|² + c_λ |λ|²

Inductor fuses a block into a few C++ kernels, and AOTAutograd derives their fused backward,
so the rollout and its reverse pass make one call per block instead of ~50 launches per step.
The block is written with the system's own ``drift``, ``running_cost``, ``diffusion``,
``collides`` and ``saturate`` and the policy's feedback: a user's ``System`` needs no extra
method. Where a system's ``drift_columns`` is valid (:func:`~risk_control.simulation.sweep.fast_method`)
the drift comes from it: a control-affine ``drift`` multiplies an (N, n, m) batch of fields, and
inductor leaves a batched product unfused. A feedback with a gain schedule enters as Λ(t_k)
(its map to λ is one eager autograd step, as in the adjoint engine), written as a sum of
products, which inductor fuses; any other feedback module is traced as it is.

The compile is paid once per process for each (system class, N, dtype, feedback kind, block
length) and logged (:func:`take_compile_notes`). Inductor caches the compiled code on disk (the
trainer puts it in the reference cache's folder, ``inductor/``: :func:`cache_compiled_code`), so
a later process loads it in seconds. The time ``t`` reaches the system's methods as a 0-dim
tensor, a graph input rather than a constant, so one graph serves every block; a method that
needs a Python float (``math.sin(t)``) still works, through a graph break, only slower. The eager
engines stay the reference: this one agrees with them to rounding (tests/test_compiled_engine.py).
May import the simulation and the foundations.
"""
from __future__ import annotations

import os
import time
from pathlib import Path

import torch
from torch import Tensor

from ..feedback import grads_or_zeros
from ..policy import Policy
from ..simulation import Rollout, check_inputs
from ..simulation.scheme import additive_diffusions, diffusion_term, euler_step
from ..simulation.sweep import fast_method
from ..systems.base import System, stack_components

__all__ = ["BLOCK", "cache_compiled_code", "compiled_gradient", "take_compile_notes"]

BLOCK = 10                 # steps per compiled graph: longer blocks compile for longer, shorter ones call more often
_RECOMPILE_LIMIT = 64      # graphs kept per process (dynamo's default, 8, would silently fall back to eager)
_compiled = None           # the compiled block, built at first use (importing torch._dynamo costs seconds)
_seen: set[tuple] = set()  # the graph keys compiled in this process
_notes: list[str] = []     # one line per compile, for the trainer's log
# inductor's cache folder as the user set it before importing risk_control (torch sets the variable
# itself once any of its compilers runs, e.g. inside the reference solve's torch.func calls)
_USER_CACHE = os.environ.get("TORCHINDUCTOR_CACHE_DIR")


def _matvec(matrix: Tensor, vectors: Tensor) -> Tensor:
    """A v for A (a, b) and each row v of ``vectors`` (N, b), as Σ_j A_ij v_j: elementwise, so that
    inductor fuses it into the step (a matrix product would be a separate call)."""
    return (vectors.unsqueeze(-2) * matrix).sum(-1)


def _steps(system: System, feedback: torch.nn.Module | None, x: Tensor, feedforward: Tensor, gains: Tensor | None,
           sigmas: Tensor | None, noise: Tensor, references: Tensor, t0: Tensor, scheme: str,
           columns: bool) -> tuple[Tensor, Tensor, Tensor]:
    """K = ``len(feedforward)`` steps from x (N, n) at time t0 (a 0-dim tensor): x at the end, Σ f
    over the steps, and a collision at any of the states after the first.

    ``gains``: Λ(t_k) per step (K, m, n) or one Λ (m, n); without them the policy's ``feedback``
    module is called. ``noise``: ΔW (K, N, d). ``sigmas``: σ(t_k) (K, n, d) for additive noise (σ ΔW
    is then fused into the step), else None and the scheme's diffusion term. ``columns``: the drift
    from the system's ``drift_columns`` (no batched matrix product, which inductor leaves unfused)."""
    dt = system.dt
    running = x.new_zeros(x.shape[0])
    hit = torch.zeros(x.shape[0], dtype=torch.bool, device=x.device)
    for j in range(feedforward.shape[0]):
        t = t0 + j * dt
        deviation = x - references[j]
        if gains is None:
            term = feedback(t, deviation)
        else:
            term = _matvec(gains if gains.dim() == 2 else gains[j], deviation)
        u = system.saturate(feedforward[j] + term)
        running = running + system.running_cost(t, x, u, references[j])
        noise_term = (_matvec(sigmas[j], noise[j]) if sigmas is not None
                      else diffusion_term(system, t, x, noise[j], scheme, dt))
        drift = stack_components(*system.drift_columns(t, x, u)) if columns else system.drift(t, x, u)
        x = euler_step(x, drift, dt, noise_term)
        hit = hit | system.collides(x)
    return x, running, hit


def _compiled_steps():
    global _compiled
    if _compiled is None:
        _compiled = torch.compile(_steps, dynamic=False)
    return _compiled


def cache_compiled_code(folder: Path | None) -> None:
    """Keep inductor's compiled code in ``folder`` (the trainer passes its reference cache's
    ``inductor/``), unless the user chose inductor's folder before importing risk_control;
    None keeps torch's own folder. Call it before the first compile."""
    if folder is not None and _USER_CACHE is None:
        os.environ["TORCHINDUCTOR_CACHE_DIR"] = str(folder)


def take_compile_notes() -> list[str]:
    """The compile lines since the last call (one per graph compiled in this process)."""
    lines = list(_notes)
    _notes.clear()
    return lines


def compiled_gradient(system: System, policy: Policy, noise: Tensor, weights: Tensor,
                      scheme: str = "euler") -> tuple[Rollout, tuple[Tensor, ...]]:
    """The rollout of ``noise`` (S, N, d) and ∂/∂(v, λ) of Σ_i weights_i J_i (shaped like
    ``policy.params()``), from the compiled blocks (module docstring)."""
    check_inputs(system, policy, noise, scheme)
    n_paths = noise.shape[1]
    if weights.shape != (n_paths,):
        raise ValueError(f"weights must have shape ({n_paths},), got {tuple(weights.shape)}")
    began = time.perf_counter()
    with torch.enable_grad():   # also when called under no_grad: the gradient is the point
        x, running, collided, new = _blocks(system, policy, noise, scheme)
        running = running * system.dt
        terminal = system.terminal_cost(x, policy.reference[-1])
        costs = running + terminal + policy.regularization(system.feedforward_weight, system.gain_weight)
        grads = grads_or_zeros((weights.detach().to(costs) * costs).sum(), policy.params(), None)
    if new:   # the forward graphs compile at their first call, their backward ones in grads_or_zeros
        _seen.update(new)
        _notes.append(f"compiled engine: {len(new)} graph(s) for {type(system).__qualname__} (N={n_paths}, "
                      f"{x.dtype}), compiled and run in {time.perf_counter() - began:.1f} s")
    return Rollout(costs.detach(), running.detach(), terminal.detach(), collided), tuple(grads)


def _blocks(system: System, policy: Policy, noise: Tensor, scheme: str) -> tuple[Tensor, Tensor, Tensor, set]:
    """The compiled blocks over the grid: x_S (N, n), Σ_k f_k (N,) and the collisions (N,), with
    autograd's graph back to the policy, and the keys of the graphs this process had not run yet."""
    steps, n_paths, _ = noise.shape
    gains = policy.gain_schedule()          # Λ(t_k) as a function of λ (autograd maps it back)
    x = system.x0.expand(n_paths, system.state_dim).clone()
    x.requires_grad_(True)                  # every block then has the same signature: one graph
    # σ(t_k) for additive noise, evaluated once per step, never per path
    sigmas = additive_diffusions(system, x.detach()) if system.noise_type == "additive" else None
    columns = fast_method(system, "drift_columns") is not None   # where valid: not overridden below it
    run, block_length = _compiled_steps(), BLOCK
    running, collided, new = x.new_zeros(n_paths), system.collides(x.detach()), set()
    # each block's first time, made on the device once (a tensor per block would copy one number per block)
    starts = torch.arange(0, steps, block_length, dtype=x.dtype, device=x.device) * system.dt
    with torch._dynamo.config.patch(recompile_limit=_RECOMPILE_LIMIT):
        for i, k0 in enumerate(range(0, steps, block_length)):
            block = slice(k0, min(k0 + block_length, steps))
            new.add((type(system).__qualname__, n_paths, x.dtype, x.device, block.stop - block.start,
                     None if gains is None else gains.dim(), type(policy.feedback).__qualname__, scheme))
            x, block_running, hit = run(
                system, None if gains is not None else policy.feedback, x, policy.feedforward[block],
                None if gains is None else (gains if gains.dim() == 2 else gains[block]),
                None if sigmas is None else sigmas[block], noise[block], policy.reference[block],
                starts[i], scheme, columns)
            running = running + block_running
            collided = collided | hit
    return x, running, collided, new - _seen
