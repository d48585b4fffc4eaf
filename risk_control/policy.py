"""The policy ``u(t, x) = v(t) + K_λ(t, x − x_ref(t))`` and the inner product of U (docs/method.md §1)."""
from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor, nn

from .checks import is_real
from .feedback import LinearFeedback, check_feedback, gain_schedule, penalty_scale


class Policy(nn.Module):
    """Feedforward ``v`` (S, m), piecewise constant on the grid, plus a feedback module ``K_λ``.

    Its parameters are v (``feedforward``) and λ, the feedback's parameters
    (:mod:`risk_control.feedback`; by default a :class:`~risk_control.feedback.LinearFeedback`
    Λ (m, n), zero or ``gain``). The reference trajectory ``x_ref`` (S+1, n) is a buffer. U
    carries ``⟨(v1,λ1),(v2,λ2)⟩_U = ∫ v1·v2 dt + λ1·λ2``, so on the grid the v-part is
    weighted by Δt and the Riesz gradient of ``v_k`` is ``(∂L/∂v_k) / Δt``. Tuples of
    "(v, λ)" below run over :meth:`params`: v first, then the feedback's parameters in order.
    """

    def __init__(self, feedforward: Tensor, reference: Tensor, horizon: float, gain: Tensor | None = None,
                 feedback: nn.Module | None = None):
        super().__init__()
        if feedforward.dim() != 2:
            raise ValueError(f"feedforward must be (S, m), got shape {tuple(feedforward.shape)}")
        steps, m = feedforward.shape
        if reference.dim() != 2 or reference.shape[0] != steps + 1:
            raise ValueError(f"reference must be (S+1, n) = ({steps + 1}, n), got shape {tuple(reference.shape)}")
        n = reference.shape[1]
        if not horizon > 0:
            raise ValueError(f"horizon={horizon} must be > 0")
        if feedback is not None and gain is not None:
            raise ValueError("pass gain (a LinearFeedback's Λ) or feedback, not both")
        self.feedforward = nn.Parameter(feedforward.detach().clone())
        if feedback is None:
            gain = None if gain is None else gain.detach().to(feedforward)
            feedback = LinearFeedback(n, m, horizon, gain=gain, dtype=feedforward.dtype).to(feedforward.device)
        check_feedback(feedback, n, m, feedforward)
        self.feedback = feedback
        self.register_buffer("reference", reference.detach().clone().to(feedforward))
        self.horizon = float(horizon)

    @classmethod
    def zeros(cls, steps: int, control_dim: int, state_dim: int, horizon: float,
              dtype: torch.dtype = torch.float64, device: torch.device | str = "cpu") -> "Policy":
        """v = 0, Λ = 0, x_ref = 0."""
        return cls(torch.zeros(steps, control_dim, dtype=dtype, device=device),
                   torch.zeros(steps + 1, state_dim, dtype=dtype, device=device), horizon)

    @classmethod
    def from_state(cls, state: dict, horizon: float, dtype: torch.dtype | None = None,
                   device: torch.device | str | None = None, feedback: nn.Module | None = None) -> "Policy":
        """The policy a ``state_dict()`` (a checkpoint's ``policy``) holds, in ``dtype`` on ``device``;
        ``feedback`` is a module of the saved kind (default: linear), whose state is loaded too."""
        state = upgrade_state(state)
        move = lambda t: t.to(dtype=dtype or t.dtype, device=device or t.device)  # noqa: E731
        feedforward = move(state["feedforward"])
        if feedback is None:
            policy = cls(feedforward, move(state["reference"]), horizon, gain=move(state["feedback.gain"]))
        else:
            policy = cls(feedforward, move(state["reference"]), horizon,
                         feedback=feedback.to(dtype=feedforward.dtype, device=feedforward.device))
        policy.load_state_dict(state)
        return policy

    def load_state_dict(self, state_dict, strict: bool = True, assign: bool = False):
        """As nn.Module's, reading a format-2 state (a top-level ``gain``) as the linear feedback's."""
        return super().load_state_dict(upgrade_state(state_dict), strict=strict, assign=assign)

    @property
    def gain(self) -> Tensor:
        """The linear feedback's Λ (m, n)."""
        gain = getattr(self.feedback, "gain", None)
        if not isinstance(gain, Tensor):
            raise AttributeError(f"policy.gain: the feedback {type(self.feedback).__name__} has no constant gain "
                                 "matrix; see policy.feedback")
        return gain

    def params(self) -> tuple[Tensor, ...]:
        """(v, λ...): the feedforward, then the feedback's parameters, in a fixed order."""
        return (self.feedforward, *self.feedback.parameters())

    def feedback_params(self) -> tuple[Tensor, ...]:
        return tuple(self.feedback.parameters())

    def gain_schedule(self) -> Tensor | None:
        """Λ(t_k) at the grid times t_0..t_{S−1} (S, m, n), or (m, n) for a constant gain, where
        the feedback is linear in the deviation and says so (:mod:`risk_control.feedback`); else None."""
        return gain_schedule(self.feedback, [k * self.dt for k in range(self.steps)])

    @property
    def steps(self) -> int:
        return self.feedforward.shape[0]

    @property
    def dt(self) -> float:
        return self.horizon / self.steps

    def forward(self, k: int, x: Tensor) -> Tensor:
        """u at grid step k for states x (N, n); returns (N, m)."""
        return self.feedforward[k] + self.feedback(k * self.dt, x - self.reference[k])

    def feedback_penalty(self) -> Tensor:
        """penalty_scale · |λ|² (the feedback's parameters; c_λ multiplies it)."""
        total = sum(p.square().sum() for p in self.feedback.parameters())
        scale = penalty_scale(self.feedback)
        return total if scale == 1.0 else scale * total

    def regularization(self, feedforward_weight: float, gain_weight: float) -> Tensor:
        """``c_v ∫|v|² dt + c_λ |λ|²`` (a scalar, the same for every path; |λ|² weighted by the
        feedback's ``penalty_scale``)."""
        return feedforward_weight * self.dt * self.feedforward.square().sum() + gain_weight * self.feedback_penalty()

    def parameter_groups(self, lr_feedforward: float | None = None, lr_gain: float | None = None) -> list[dict]:
        """Optimizer parameter groups ``[{v}, {λ}]``, each with its own ``lr`` where given (None:
        the optimizer's). v and λ have unrelated scales (Astrobee: a U-gradient ~10^6 on v), so
        one step size rarely suits both; ``lr_feedforward=0`` freezes v."""
        groups = []
        for params, lr, name in (([self.feedforward], lr_feedforward, "lr_feedforward"),
                                 (list(self.feedback_params()), lr_gain, "lr_gain")):
            group: dict = {"params": params}
            if lr is not None:
                if not is_real(lr) or lr < 0:
                    raise ValueError(f"{name}={lr!r}; expected a finite number >= 0 or None")
                group["lr"] = float(lr)
            groups.append(group)
        return groups

    def gain_profile(self) -> Tensor:
        """∂u/∂x along x_ref at the grid times t_0..t_{S−1}, (S, m, n), detached: Λ(t_k) for a
        feedback linear in δ, else the Jacobian of K(t_k, ·) at δ = 0 (what the figures show)."""
        with torch.no_grad():
            schedule = self.gain_schedule()
        if schedule is not None:
            schedule = schedule.detach()
            return schedule.expand(self.steps, *schedule.shape) if schedule.dim() == 2 else schedule
        zero = self.feedforward.new_zeros(self.reference.shape[1])
        return torch.stack([torch.func.jacrev(lambda d, t=k * self.dt: self.feedback(t, d[None])[0])(zero)
                            for k in range(self.steps)]).detach()

    # ----- the U inner product ---------------------------------------------
    def inner(self, a: Sequence[Tensor], b: Sequence[Tensor]) -> Tensor:
        """⟨a, b⟩_U for tuples (v, λ...) shaped like :meth:`params`."""
        total = self.dt * (a[0] * b[0]).sum()
        for x, y in zip(a[1:], b[1:]):
            total = total + (x * y).sum()
        return total

    def norm(self, a: Sequence[Tensor]) -> Tensor:
        return self.inner(a, a).sqrt()

    def riesz(self, euclidean: Sequence[Tensor]) -> tuple[Tensor, ...]:
        """Riesz representative in U of a derivative given as ∂L/∂(v_k, λ...)."""
        return (euclidean[0] / self.dt, *euclidean[1:])

    def flat_parameters(self) -> tuple[Tensor, ...]:
        """Detached copies of (v, λ...)."""
        return tuple(p.detach().clone() for p in self.params())


def upgrade_state(state: dict) -> dict:
    """A policy state in this version's keys: format 2's top-level ``gain`` is the linear feedback's."""
    if "gain" in state and "feedback.gain" not in state:
        state = {("feedback.gain" if key == "gain" else key): value for key, value in state.items()}
    return state
