"""The deterministic reference problem (σ = 0, λ = 0) that gives v_ref and x_ref (docs/method.md §5).

    min_v F(v) = c_v ∫|v|² dt + w_obs ∫ P(p) dt + w_goal |x(T) − x_goal|²_G

The problem is non-convex: descent from v = 0 can end behind an obstacle, and each way past
the discs has its own local minimum. Both solvers continue on the obstacle weight (obstacles
off first, then raised), and both end with the first-order test ‖∇F‖ ≤ rtol × ‖∇F‖ at the
start of the last stage, reported in the :class:`Reference` (an iteration cap is not an
answer: it is reported as not converged).

- ``solver="lbfgs"``: L-BFGS per stage from v = 0.
- ``solver="newton"`` (the default): the stagewise Newton method of :mod:`risk_control.simulation.newton`,
  from several starts at once: v = 0, and one start per way past the discs that lie across
  the straight line from the start to the goal (each passed on its left or its right), whose
  first stage also pulls the position towards a piecewise-linear guide path through that gap.
  A stage before the last stops at 1e-3 or 1/``LEAD_SHARE`` of the budget: it only leads. In
  the last, a start whose cost is ``BEHIND`` (25 %) above the best collision-free one's after
  a few iterations stops, and so does every start above the cost of one that has converged
  (a descent only lowers the cost). It returns the lowest-cost collision-free start that
  passed the test; every start's final cost is kept (:attr:`Reference.start_costs`).
"""
from __future__ import annotations

import copy
import itertools
import math
import dataclasses
import warnings
from dataclasses import dataclass, field
from typing import Sequence

import torch
from torch import Tensor

from ..systems.base import System
from .newton import newton_solve

SOLVERS = ("lbfgs", "newton")
GUIDE_WEIGHT = 100.0     # the guide's pull in the first stage, per m² and second
LEAD_SHARE = 8           # a stage before the last stops at 1e-3 or an eighth of the budget
BEHIND = 0.25            # last stage: a start this far above the best collision-free one's cost stops
MAX_GUIDED_DISCS = 4     # at most 2^4 guided starts: beyond, only the discs nearest the line


class ReferenceWarning(UserWarning):
    """The reference solve did not pass its first-order test."""


@dataclass
class Reference:
    """feedforward: v_ref (S, m); states: x_ref (S+1, n); figures of the solution's quality and
    of the solve: its final gradient norm ‖∇F‖ and the value it is measured against (‖∇F‖ at
    the start of the last stage), Newton iterations, the solver, whether it converged, and the
    final costs of every start (NaN: the start did not converge or collides)."""

    feedforward: Tensor
    states: Tensor
    cost: float
    miss_distance: float      # |p(T) − p_goal| (the whole state without obstacles)
    min_clearance: float      # min over time and discs of distance / radius (> 1: no contact)
    min_wall_gap: float       # min over time of y_max − |p_y| (> 0: inside the corridor)
    collision_free: bool
    gradient_norm: float = math.nan
    initial_gradient_norm: float = math.nan
    iterations: int = 0
    solver: str = ""
    converged: bool = False
    start: str = "open loop"
    start_names: list = field(default_factory=list)    # every start, in the order solved
    start_costs: list = field(default_factory=list)    # its final cost
    start_valid: list = field(default_factory=list)    # whether it converged, collision-free

    def record(self) -> dict:
        """The solve as checkpoints and the cache store it: v_ref, x_ref (float64, CPU) and the
        figures, under the field names (:data:`RECORD_KEYS`)."""
        out = {"feedforward": self.feedforward.detach().cpu().double(), "states": self.states.detach().cpu().double()}
        for f in dataclasses.fields(self)[2:]:
            value = getattr(self, f.name)
            out[f.name] = list(value) if isinstance(value, list) else value
        return out

    @classmethod
    def from_record(cls, record: dict) -> "Reference":
        """The solve a :meth:`record` (a checkpoint's or the cache's ``reference``) holds; keys that
        an older record lacks take the field's default."""
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: (list(v) if isinstance(v, list) else v) for k, v in record.items() if k in names})

    def summary(self) -> str:
        return (f"reference: cost {self.cost:.4g}, terminal miss {self.miss_distance:.3g} m, "
                f"min clearance {self.min_clearance:.3f} r, min wall gap {self.min_wall_gap:.3f} m, "
                f"{'collision-free' if self.collision_free else 'COLLIDES'}; {self.solver} "
                f"{'converged' if self.converged else 'NOT CONVERGED'} in {self.iterations} iterations "
                f"(‖∇F‖ {self.gradient_norm:.2e}, {self.gradient_norm / self.initial_gradient_norm:.1e} "
                f"of the last stage's start), start {self.start!r}")

    def starts_summary(self) -> str:
        """One line: every start's final cost, marked where it did not converge or collides."""
        return starts_line(self.record())


def starts_line(record: dict) -> str | None:
    """One line of a record's starts and their final costs (None for a single start): the
    chosen one marked, and those that did not converge or collide marked rejected."""
    names = list(record.get("start_names", []))
    if len(names) < 2:
        return None
    parts = [f"{name} {cost:.4g}{' (chosen)' if name == record.get('start') else ''}{'' if ok else ' (rejected)'}"
             for name, cost, ok in zip(names, record.get("start_costs", []), record.get("start_valid", []))]
    return "reference starts (final cost): " + "; ".join(parts)


RECORD_KEYS = tuple(f.name for f in dataclasses.fields(Reference))  # the keys of Reference.record()


def deterministic_states(system: System, feedforward: Tensor) -> Tensor:
    """States (S+1, n) of the noiseless system under the open-loop control v (S, m)."""
    x = system.x0
    states = [x]
    for k in range(system.steps):
        x = x + system.drift(k * system.dt, x[None], feedforward[k][None])[0] * system.dt
        states.append(x)
    return torch.stack(states)


def reference_cost(system: System, feedforward: Tensor, obstacle_scale: float = 1.0) -> tuple[Tensor, Tensor]:
    """(cost, states) of the reference problem, with the obstacle term scaled by ``obstacle_scale``."""
    states = deterministic_states(system, feedforward)
    dt = system.dt
    running = system.reference_running_cost(states[:-1]).sum() * dt
    cost = (system.feedforward_weight * dt * feedforward.square().sum()
            + obstacle_scale * running + system.reference_terminal_cost(states[-1]))
    return cost, states




def _guides(system: System) -> list[tuple[str, Tensor]]:
    """Guide paths (S, 2) for the starts past the discs: one per choice of side for each disc
    whose penalty region crosses the straight segment from the start to the goal position.
    A guide is piecewise linear through a point beside each such disc, just outside its
    penalty region (inside the corridor), traversed at constant speed over [0, T]."""
    obstacles = system.obstacles
    if obstacles is None:
        return []
    start = system.position(system.x0).double().cpu()
    goal = system.position(system.goal).double().cpu()
    length = float((goal - start).norm())
    if length == 0.0:
        return []
    along_dir = (goal - start) / length
    normal = torch.stack([-along_dir[1], along_dir[0]])
    centers = obstacles.centers.double().cpu()
    reach = obstacles.effective_radii.double().cpu() * math.sqrt(obstacles.margin)
    along, across = (centers - start) @ along_dir, (centers - start) @ normal
    crossing = [j for j in range(len(reach))
                if 0.0 < float(along[j]) < length and abs(float(across[j])) < float(reach[j])]
    crossing = sorted(crossing, key=lambda j: abs(float(across[j])) / float(reach[j]))[:MAX_GUIDED_DISCS]
    crossing.sort(key=lambda j: float(along[j]))
    bound = obstacles.y_max - obstacles.wall_offset
    times = torch.arange(system.steps, dtype=torch.float64) * (system.dt / system.horizon)
    out = []
    for sides in itertools.product((1.0, -1.0), repeat=len(crossing)):
        points = [start]
        for side, j in zip(sides, crossing):
            point = centers[j] + side * normal * float(reach[j]) * 1.05
            points.append(torch.stack([point[0], point[1].clamp(-bound, bound)]))
        points.append(goal)
        knots = torch.stack(points)
        arc = torch.cat([torch.zeros(1, dtype=torch.float64), (knots[1:] - knots[:-1]).norm(dim=1).cumsum(0)])
        where = times * arc[-1]
        seg = torch.searchsorted(arc, where, right=True).clamp(1, len(arc) - 1)
        frac = ((where - arc[seg - 1]) / (arc[seg] - arc[seg - 1]).clamp_min(1e-300))[:, None]
        guide = knots[seg - 1] + frac * (knots[seg] - knots[seg - 1])
        name = "past " + ", ".join(f"{'left' if side > 0 else 'right'} of disc {j}" for side, j in zip(sides, crossing))
        out.append((name, guide))
    return out


def reference_figures(system: System, v: Tensor) -> tuple[float, Tensor, float, float, float, bool]:
    """(cost, states, terminal miss, min clearance, min wall gap, collision-free) of controls v (S, m)."""
    with torch.no_grad():
        cost, states = reference_cost(system, v)
        if system.obstacles is None:
            miss = float((states[-1] - system.goal).norm())
            clearance = wall = math.inf
        else:
            pos = system.position(states)
            miss = float((pos[-1] - system.goal[list(system.position_indices)]).norm())
            clearance = float(system.obstacles.clearance(pos).min())
            wall = float(system.obstacles.wall_gap(pos).min())
        free = not bool(system.collides(states).any())
    return float(cost), states, miss, clearance, wall, free


def _start_figures(system: System, v: Tensor) -> list[tuple[float, Tensor, float, float, float, bool]]:
    """:func:`reference_figures` of each start v (B, S, m), from one batched rollout."""
    dt = system.dt
    with torch.no_grad():
        x = system.x0.expand(len(v), -1)
        states = [x]
        for k in range(system.steps):
            x = x + system.drift(k * dt, x, v[:, k]) * dt
            states.append(x)
        states = torch.stack(states, dim=1)
        running = system.reference_running_cost(states[:, :-1]).sum(-1) * dt
        cost = system.feedforward_weight * dt * v.square().sum((1, 2)) + running + system.reference_terminal_cost(
            states[:, -1])
        if system.obstacles is None:
            miss = (states[:, -1] - system.goal).norm(dim=-1)
            clearance = wall = torch.full_like(miss, math.inf)
        else:
            pos = system.position(states)
            miss = (pos[:, -1] - system.goal[list(system.position_indices)]).norm(dim=-1)
            clearance = system.obstacles.clearance(pos).min(-1).values
            wall = system.obstacles.wall_gap(pos).min(-1).values
        free = ~system.collides(states).any(-1)
    return [(float(cost[b]), states[b], float(miss[b]), float(clearance[b]), float(wall[b]), bool(free[b]))
            for b in range(len(v))]


def _gradient_norm(system: System, v: Tensor, scale: float) -> float:
    """‖∇F(v)‖ of the reference problem with the obstacle weight scaled by ``scale``."""
    with torch.enable_grad():
        w = v.detach().clone().requires_grad_(True)
        cost, _ = reference_cost(system, w, scale)
        return float(torch.autograd.grad(cost, w)[0].norm())


def _lbfgs(system: System, v: Tensor, continuation: Sequence[float], iterations: int,
           tolerance: float) -> tuple[Tensor, float, float, int]:
    """L-BFGS per continuation stage from v: (v, ‖∇F‖ at the end, at the last stage's start, iterations)."""
    v = v.detach().clone().requires_grad_(True)
    total, start = 0, math.nan
    for index, scale in enumerate(continuation):
        if index == len(continuation) - 1:
            start = _gradient_norm(system, v, scale)
        opt = torch.optim.LBFGS([v], lr=1.0, max_iter=iterations, tolerance_grad=tolerance,
                                tolerance_change=tolerance * 1e-2, history_size=50, line_search_fn="strong_wolfe")

        def closure(scale=scale):
            opt.zero_grad()
            cost, _ = reference_cost(system, v, scale)
            cost.backward()
            return cost

        opt.step(closure)
        total += int(opt.state[opt._params[0]].get("n_iter", 0))
    return v.detach(), _gradient_norm(system, v, continuation[-1]), start, total


def _newton(system: System, first: Tensor, continuation: Sequence[float], iterations: int, rtol: float,
            guided: bool, start_name: str):
    """Stagewise Newton from ``first`` and (``guided``) the guide starts, all at once: the final
    controls (B, S, m), the last stage's :class:`~risk_control.simulation.newton.NewtonResult`,
    iterations per start and the starts' names."""
    guides = _guides(system) if guided else []
    names = [start_name] + [name for name, _ in guides]
    shape = tuple(first.shape)
    guide = torch.stack([torch.zeros(system.steps, 2, dtype=torch.float64)] + [g for _, g in guides])
    pull = torch.tensor([0.0] + [GUIDE_WEIGHT] * len(guides), dtype=torch.float64)
    v = first.expand(len(names), *shape).clone()
    c_v, dt = system.feedforward_weight, system.dt
    total = 0
    for index, scale in enumerate(continuation):
        last = index == len(continuation) - 1
        weight = pull if index == 0 else torch.zeros_like(pull)

        def stage(x, rows, scale=scale, weight=weight):
            cost = scale * system.reference_running_cost(x)
            if bool((weight[rows] > 0).any()):
                miss = system.position(x) - guide[rows][:, :, None]
                cost = cost + weight[rows][:, None, None] * miss.square().sum(-1)
            return dt * cost

        result = newton_solve(system, v, stage, system.reference_terminal_cost, dt * c_v, rtol=rtol if last else 1e-3,
                              max_iterations=iterations if last else max(1, iterations // LEAD_SHARE),
                              beaten_stop=last, margin=BEHIND if last else None,
                              admissible=lambda states: ~system.collides(states).any(-1))
        v = result.controls
        total = total + result.iterations
    return v, result, total, names


def solve_reference(system: System, *, continuation: Sequence[float] = (0.0, 0.1, 1.0),
                    iterations: int = 100, initial_feedforward: Tensor | None = None,
                    tolerance: float = 1e-10, solver: str = "newton", rtol: float = 1e-6,
                    guided: bool = True) -> Reference:
    """Solve the reference problem (module docstring); v_ref and x_ref come back in the system's
    dtype and device, with the first-order test: converged when ‖∇F‖ ≤ ``rtol`` × ‖∇F‖ at the
    start of the last stage.

    ``continuation``: the obstacle weight's scale at each stage, ending at 1. ``iterations``: the
    budget per stage. ``solver``:

    - ``"newton"`` (the default, as in the trainer): stagewise Newton
      (:mod:`risk_control.simulation.newton`) in float64 on the CPU, from v = 0 (or
      ``initial_feedforward``) and (``guided``) one start per way past the discs; it stops at the
      test and returns the lowest-cost collision-free start that passed it. A system with
      ``control_limits`` is solved in its box, the test on the projected gradient.
    - ``"lbfgs"``: L-BFGS from v = 0 (or ``initial_feedforward``) in the system's dtype,
      ``tolerance`` its gradient tolerance. It often ends at the iteration cap (Astrobee:
      docs/method.md §5); the test then reports it as not converged.

    A solve that does not pass the test warns (:class:`ReferenceWarning`)."""
    continuation = [float(c) for c in continuation]
    if not continuation or continuation[-1] != 1.0 or min(continuation) < 0:
        raise ValueError(f"continuation={continuation} must be scales >= 0 ending at 1.0 (the real obstacle weight)")
    if not (isinstance(iterations, int) and iterations >= 1):
        raise ValueError(f"iterations={iterations!r} must be a positive integer")
    if not 0.0 < rtol < 1.0:
        raise ValueError(f"rtol={rtol} must be in (0, 1)")
    if solver not in SOLVERS:
        raise ValueError(f"solver={solver!r}; expected one of {SOLVERS}")
    if solver == "lbfgs" and system.control_limits is not None:
        raise ValueError("solver='lbfgs' does not see control_limits; solver='newton' solves in their box")
    shape = (system.steps, system.control_dim)
    if initial_feedforward is not None and tuple(initial_feedforward.shape) != shape:
        raise ValueError(f"initial_feedforward has shape {tuple(initial_feedforward.shape)}; expected {shape}")
    start_name = "open loop" if initial_feedforward is None else "given start"
    if solver == "lbfgs":
        first = (torch.zeros(shape, dtype=system.dtype, device=system.device) if initial_feedforward is None
                 else initial_feedforward.detach().clone().to(system.x0))
        v, gnorm, g0, total = _lbfgs(system, first, continuation, iterations, tolerance)
        cost, states, miss, clearance, wall, free = reference_figures(system, v)
        converged = gnorm <= rtol * g0
        ref = Reference(v, states, cost, miss, clearance, wall, free, gradient_norm=gnorm,
                        initial_gradient_norm=g0, iterations=total, solver="L-BFGS", converged=converged,
                        start=start_name, start_names=[start_name], start_costs=[cost],
                        start_valid=[bool(converged and free)])
    else:
        solver_system = copy.deepcopy(system).to(device="cpu", dtype=torch.float64)
        first = torch.zeros(shape, dtype=torch.float64) if initial_feedforward is None \
            else initial_feedforward.detach().to(device="cpu", dtype=torch.float64)
        v, result, total, names = _newton(solver_system, first, continuation, iterations, rtol, guided, start_name)
        figures = _start_figures(solver_system, v)
        valid = [bool(result.converged[b]) and figures[b][5] for b in range(len(names))]
        costs = [f[0] for f in figures]
        best = min(range(len(names)), key=lambda b: (not valid[b], not figures[b][5], costs[b]))
        cost, states, miss, clearance, wall, free = figures[best]
        ref = Reference(v[best].to(device=system.device, dtype=system.dtype),
                        states.to(device=system.device, dtype=system.dtype), cost, miss, clearance, wall, free,
                        gradient_norm=float(result.gradient_norm[best]),
                        initial_gradient_norm=float(result.initial_gradient_norm[best]),
                        iterations=int(total[best]), solver="stagewise Newton",
                        converged=bool(result.converged[best]), start=names[best], start_names=names,
                        start_costs=costs, start_valid=valid)
    if not math.isfinite(ref.cost):
        raise RuntimeError(f"reference solve diverged: cost {ref.cost}")
    if not ref.converged:
        warnings.warn(f"reference solve of {system.name} did not converge: {ref.solver} ended with "
                      f"‖∇F‖ = {ref.gradient_norm:.3g} after {ref.iterations} iterations, above {rtol:g} of "
                      f"{ref.initial_gradient_norm:.3g} at the last stage's start", ReferenceWarning, stacklevel=2)
    return ref
