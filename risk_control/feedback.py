"""Feedback modules K_λ(t, δ), δ = x − x_ref(t): the λ-part of the policy u = v(t) + K_λ(t, δ).

A feedback is any ``nn.Module`` whose ``forward(t, deviation)`` maps a time ``t`` (a float, in
seconds) and deviations (N, n) to controls (N, m); its parameters are λ. Three are built in:

* :class:`LinearFeedback`: one constant matrix Λ (m, n), K = Λ δ (the paper's runs, the default);
* :class:`TimeVaryingFeedback`: a matrix Λ(t), piecewise constant on M equal segments of
  [0, T] or linearly interpolated between M + 1 knots, K = Λ(t) δ;
* :class:`MLPFeedback`: a small network on (t/T, δ) that gives a gain matrix G(t, δ), with
  K = ``scale · tanh(G δ)``, so K is bounded and Lipschitz (the paper's assumptions on K_λ) and
  K(t, 0) = 0.

A module that is linear in δ can say so with ``gain_schedule(times) -> Tensor``: the matrix
Λ(t_k) at each given time, (S, m, n), or one (m, n) matrix when it is constant, differentiable
in λ. Every engine then uses it as the analytic derivative of K in δ (and maps ∂/∂Λ(t_k) to
∂/∂λ by one autograd call), and the forward sweep applies it with one fused matrix product per
step. A module without it is differentiated by autograd per step, so a user's own module works
with no other change. ``penalty_scale`` (default 1) weighs the module's parameters in the
regularisation c_λ · penalty_scale · |λ|², and ``step_scale`` (default 1) multiplies the steps the
trainer takes on the parameters of a module without a gain schedule. This module is a
foundation: it imports only torch.
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import Tensor, nn

__all__ = ["LinearFeedback", "TimeVaryingFeedback", "MLPFeedback", "LINEAR_NODE", "INTERPOLATIONS",
           "gain_schedule", "penalty_scale", "check_feedback", "grads_or_zeros"]

INTERPOLATIONS = ("constant", "linear")


def _positive_int(name: str, value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name}={value!r}; expected an integer >= 1")
    return value


def _dims(state_dim: object, control_dim: object, horizon: object) -> tuple[int, int, float]:
    n, m = _positive_int("state_dim", state_dim), _positive_int("control_dim", control_dim)
    if isinstance(horizon, bool) or not isinstance(horizon, (int, float)) or not horizon > 0 \
            or not math.isfinite(horizon):
        raise ValueError(f"horizon={horizon!r}; expected a finite number > 0")
    return n, m, float(horizon)


class LinearFeedback(nn.Module):
    """K(t, δ) = Λ δ with one constant Λ (m, n), zero unless ``gain`` is given."""

    def __init__(self, state_dim: int, control_dim: int, horizon: float = 1.0, gain: Tensor | None = None,
                 dtype: torch.dtype = torch.float64):
        super().__init__()
        n, m, _ = _dims(state_dim, control_dim, horizon)
        if gain is None:
            gain = torch.zeros(m, n, dtype=dtype)
        if tuple(gain.shape) != (m, n):
            raise ValueError(f"gain must be (m, n) = ({m}, {n}), got shape {tuple(gain.shape)}")
        self.gain = nn.Parameter(gain.detach().clone())

    def forward(self, t: float, deviation: Tensor) -> Tensor:
        return deviation @ self.gain.T

    def gain_schedule(self, times: Sequence[float]) -> Tensor:
        return self.gain


class TimeVaryingFeedback(nn.Module):
    """K(t, δ) = Λ(t) δ, Λ(t) piecewise constant on ``segments`` equal parts of [0, T]
    (``interpolation="constant"``: parameters ``gains`` (M, m, n)), or linear between M + 1
    equally spaced knots (``"linear"``: ``gains`` (M + 1, m, n)). All zero at the start.

    ``penalty_scale`` defaults to 1 / (number of matrices), so c_λ|λ|² is c_λ times the mean
    |Λ_j|²: a constant profile costs what the same :class:`LinearFeedback` gain costs.
    """

    def __init__(self, state_dim: int, control_dim: int, horizon: float, segments: int = 10,
                 interpolation: str = "constant", penalty_scale: float | None = None,
                 dtype: torch.dtype = torch.float64):
        super().__init__()
        n, m, self.horizon = _dims(state_dim, control_dim, horizon)
        self.segments = _positive_int("segments", segments)
        if interpolation not in INTERPOLATIONS:
            raise ValueError(f"interpolation={interpolation!r}; expected one of {', '.join(INTERPOLATIONS)}")
        self.interpolation = interpolation
        count = self.segments + (interpolation == "linear")
        self.gains = nn.Parameter(torch.zeros(count, m, n, dtype=dtype))
        self.penalty_scale = _scale("penalty_scale", 1.0 / count if penalty_scale is None else penalty_scale)

    def _weights(self, t: float) -> tuple[int, float]:
        """(j, w): Λ(t) = (1 − w) Λ_j + w Λ_{j+1} (w = 0 for piecewise constant)."""
        s = t / self.horizon * self.segments + 1e-9  # the grid's k·Δt lands a rounding short of a knot
        j = min(max(int(math.floor(s)), 0), self.segments - 1)
        return j, (min(max(s - 1e-9 - j, 0.0), 1.0) if self.interpolation == "linear" else 0.0)

    def matrix(self, t: float) -> Tensor:
        j, w = self._weights(t)
        if self.interpolation == "constant":
            return self.gains[j]
        return torch.lerp(self.gains[j], self.gains[j + 1], w)

    def forward(self, t: float, deviation: Tensor) -> Tensor:
        return deviation @ self.matrix(t).T

    def gain_schedule(self, times: Sequence[float]) -> Tensor:
        return torch.stack([self.matrix(t) for t in times])


class MLPFeedback(nn.Module):
    """K(t, δ) = scale · tanh(G(t/T, δ) δ): a network G with ``depth`` hidden layers of ``hidden``
    tanh units gives a state- and time-dependent gain matrix (m, n).

    So K(t, 0) = 0: the network never shifts the control along the reference, which stays v's
    job (a constant shift of 0.1 rad/s already steers the unicycle into a wall); near x_ref, K is
    the time-varying gain G(t, 0). The output layer starts at zero, so K ≡ 0 at the start as a zero
    gain is; |K_i| < ``scale`` (a number, or one per control), and K is smooth and Lipschitz in δ.
    ``penalty_scale`` defaults to 0.01: a light weight decay, as the hidden layer's random start
    alone has |λ|² ≈ 6. ``step_scale``: the trainer steps the weights by η × 0.1, as a
    network's weights take smaller steps than a gain's entries.
    """

    step_scale = 0.1

    def __init__(self, state_dim: int, control_dim: int, horizon: float, hidden: int = 16, depth: int = 1,
                 scale: float | Sequence[float] = 1.0, penalty_scale: float = 0.01, seed: int = 0,
                 dtype: torch.dtype = torch.float64):
        super().__init__()
        n, m, self.horizon = _dims(state_dim, control_dim, horizon)
        hidden, depth = _positive_int("hidden", hidden), _positive_int("depth", depth)
        scales = [scale] * m if isinstance(scale, (int, float)) and not isinstance(scale, bool) else list(scale)
        if len(scales) != m or not all(isinstance(s, (int, float)) and not isinstance(s, bool) and s > 0
                                       and math.isfinite(s) for s in scales):
            raise ValueError(f"scale={scale!r}; expected a number > 0 or {m} of them (one per control)")
        self.penalty_scale = _scale("penalty_scale", penalty_scale)
        self.shape = (m, n)
        generator = torch.Generator().manual_seed(int(seed))
        layers: list[nn.Module] = []
        width = n + 1
        for _ in range(depth):
            layer = nn.Linear(width, hidden, dtype=dtype)
            bound = 1.0 / math.sqrt(width)
            with torch.no_grad():  # a fixed seed: the same start on every rank and every run
                layer.weight.uniform_(-bound, bound, generator=generator)
                layer.bias.uniform_(-bound, bound, generator=generator)
            layers += [layer, nn.Tanh()]
            width = hidden
        out = nn.Linear(width, m * n, dtype=dtype)
        nn.init.zeros_(out.weight)
        nn.init.zeros_(out.bias)
        self.net = nn.Sequential(*layers, out)
        self.register_buffer("scale", torch.tensor(scales, dtype=dtype))

    def gain(self, t: float | Tensor, deviation: Tensor) -> Tensor:
        """G(t/T, δ): (N, m, n)."""
        if isinstance(t, Tensor):
            phase = (t / self.horizon).to(deviation).reshape(-1, 1).expand(deviation.shape[0], 1)
        else:
            phase = deviation.new_full((deviation.shape[0], 1), t / self.horizon)
        return self.net(torch.cat([phase, deviation], dim=1)).reshape(-1, *self.shape)

    def forward(self, t: float | Tensor, deviation: Tensor) -> Tensor:
        """K at time ``t`` (a float, or one time per path (N,), as an exported law takes it)."""
        return self.scale * torch.tanh((self.gain(t, deviation) @ deviation.unsqueeze(-1)).squeeze(-1))


def _scale(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or value < 0 or not math.isfinite(value):
        raise ValueError(f"{name}={value!r}; expected a finite number >= 0")
    return float(value)


# The config node of the default feedback, and of a config written before the policy group existed.
LINEAR_NODE = {"_target_": "risk_control.feedback.LinearFeedback"}


def gain_schedule(feedback: nn.Module, times: Sequence[float]) -> Tensor | None:
    """Λ(t_k) (S, m, n), or (m, n) when constant, where the module is linear in δ and says so; else None."""
    method = getattr(feedback, "gain_schedule", None)
    return None if method is None else method(times)


def grads_or_zeros(outputs, inputs: Sequence[Tensor], cotangents) -> list[Tensor]:
    """``torch.autograd.grad`` of ``outputs`` (with ``cotangents``) in each of ``inputs``, zeros for
    an input they do not reach (a feedback parameter a path never uses, say)."""
    grads = torch.autograd.grad(outputs, tuple(inputs), cotangents, allow_unused=True)
    return [torch.zeros_like(x) if g is None else g for x, g in zip(inputs, grads)]


def penalty_scale(feedback: nn.Module) -> float:
    return float(getattr(feedback, "penalty_scale", 1.0))


def check_feedback(feedback: object, state_dim: int, control_dim: int, like: Tensor) -> None:
    """Raise ValueError (one line) unless ``feedback`` is an nn.Module mapping (t, (2, n)) to (2, m)."""
    if not isinstance(feedback, nn.Module):
        raise ValueError(f"feedback={feedback!r}; expected an nn.Module K(t, deviation (N, n)) -> (N, m)")
    with torch.no_grad():
        out = feedback(0.0, like.new_zeros(2, state_dim))
    if not isinstance(out, Tensor) or tuple(out.shape) != (2, control_dim):
        shape = tuple(out.shape) if isinstance(out, Tensor) else type(out).__name__
        raise ValueError(f"feedback {type(feedback).__name__} maps (t, deviation (2, {state_dim})) to {shape}; "
                         f"expected (2, {control_dim})")
    for name, param in feedback.named_parameters():
        if param.dtype != like.dtype or param.device != like.device:
            raise ValueError(f"feedback parameter {name} is {param.dtype} on {param.device}; the policy is "
                             f"{like.dtype} on {like.device}")
