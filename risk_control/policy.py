"""The feedback policy ``u(t, x) = v(t) + Λ (x − x_ref(t))`` and the inner product of U (docs/method.md §1)."""
from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor, nn

from .checks import is_real


class Policy(nn.Module):
    """Feedforward ``v`` (S, m), piecewise constant on the grid, plus a linear feedback gain ``Λ`` (m, n).

    Its parameters are exactly ``(feedforward, gain)`` = (v, λ = vec Λ). The reference
    trajectory ``x_ref`` (S+1, n) is a buffer. U carries
    ``⟨(v1,λ1),(v2,λ2)⟩_U = ∫ v1·v2 dt + λ1·λ2``, so on the grid the v-part is
    weighted by Δt and the Riesz gradient of ``v_k`` is ``(∂L/∂v_k) / Δt``.
    """

    def __init__(self, feedforward: Tensor, reference: Tensor, horizon: float, gain: Tensor | None = None):
        super().__init__()
        if feedforward.dim() != 2:
            raise ValueError(f"feedforward must be (S, m), got shape {tuple(feedforward.shape)}")
        steps, m = feedforward.shape
        if reference.dim() != 2 or reference.shape[0] != steps + 1:
            raise ValueError(f"reference must be (S+1, n) = ({steps + 1}, n), got shape {tuple(reference.shape)}")
        n = reference.shape[1]
        if gain is None:
            gain = feedforward.new_zeros(m, n)
        if gain.shape != (m, n):
            raise ValueError(f"gain must be (m, n) = ({m}, {n}), got shape {tuple(gain.shape)}")
        if not horizon > 0:
            raise ValueError(f"horizon={horizon} must be > 0")
        self.feedforward = nn.Parameter(feedforward.detach().clone())
        self.gain = nn.Parameter(gain.detach().clone().to(feedforward))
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
                   device: torch.device | str | None = None) -> "Policy":
        """The policy a ``state_dict()`` (a checkpoint's ``policy``) holds, in ``dtype`` on ``device``."""
        move = lambda t: t.to(dtype=dtype or t.dtype, device=device or t.device)  # noqa: E731
        return cls(move(state["feedforward"]), move(state["reference"]), horizon, gain=move(state["gain"]))

    @property
    def steps(self) -> int:
        return self.feedforward.shape[0]

    @property
    def dt(self) -> float:
        return self.horizon / self.steps

    def forward(self, k: int, x: Tensor) -> Tensor:
        """u at grid step k for states x (N, n); returns (N, m)."""
        return self.feedforward[k] + (x - self.reference[k]) @ self.gain.T

    def regularization(self, feedforward_weight: float, gain_weight: float) -> Tensor:
        """``c_v ∫|v|² dt + c_λ |λ|²`` (a scalar, the same for every path)."""
        return feedforward_weight * self.dt * self.feedforward.square().sum() + gain_weight * self.gain.square().sum()

    def parameter_groups(self, lr_feedforward: float | None = None, lr_gain: float | None = None) -> list[dict]:
        """Optimizer parameter groups ``[{v}, {λ}]``, each with its own ``lr`` where given (None:
        the optimizer's). v and λ have unrelated scales (Astrobee: a U-gradient ~10^6 on v), so
        one step size rarely suits both; ``lr_feedforward=0`` freezes v."""
        groups = []
        for param, lr, name in ((self.feedforward, lr_feedforward, "lr_feedforward"), (self.gain, lr_gain, "lr_gain")):
            group: dict = {"params": [param]}
            if lr is not None:
                if not is_real(lr) or lr < 0:
                    raise ValueError(f"{name}={lr!r}; expected a finite number >= 0 or None")
                group["lr"] = float(lr)
            groups.append(group)
        return groups

    # ----- the U inner product ---------------------------------------------
    def inner(self, a: Sequence[Tensor], b: Sequence[Tensor]) -> Tensor:
        """⟨a, b⟩_U for pairs (v, λ) shaped like (feedforward, gain)."""
        return self.dt * (a[0] * b[0]).sum() + (a[1] * b[1]).sum()

    def norm(self, a: Sequence[Tensor]) -> Tensor:
        return self.inner(a, a).sqrt()

    def riesz(self, euclidean: Sequence[Tensor]) -> tuple[Tensor, Tensor]:
        """Riesz representative in U of a derivative given as ∂L/∂(v_k, λ)."""
        return euclidean[0] / self.dt, euclidean[1]

    def flat_parameters(self) -> tuple[Tensor, Tensor]:
        """Detached copies of (v, λ)."""
        return self.feedforward.detach().clone(), self.gain.detach().clone()
