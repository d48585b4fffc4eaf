"""Disc obstacles in a straight corridor: the smooth penalty P and the collision test (SPEC §5)."""
from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor, nn


class Obstacles(nn.Module):
    """Discs ``(c_x, c_y, r)`` inside the corridor ``|p_y| <= y_max``.

    The radii already include the robot's own radius. ``inflation`` scales every
    radius by ``1 + inflation`` (``0.1`` is "obstacles +10%") for the collision
    test and the penalty alike.

    Penalty, C¹ with Lipschitz gradient::

        P(p) = Σ_j relu(m_o − |p − c_j|²/r_j²)² + w_wall relu(|p_y| − (y_max − δ))²
    """

    def __init__(
        self,
        discs: Sequence[Sequence[float]],
        y_max: float,
        margin: float = 1.2,
        wall_weight: float = 100.0,
        wall_offset: float = 0.1,
        inflation: float = 0.0,
    ):
        super().__init__()
        discs_t = torch.as_tensor(discs, dtype=torch.float64).reshape(-1, 3)
        if (discs_t[:, 2] <= 0).any():
            raise ValueError(f"Obstacles: every radius must be > 0, got radii {discs_t[:, 2].tolist()}")
        if not y_max > 0:
            raise ValueError(f"Obstacles: y_max={y_max} must be > 0")
        if not margin > 1:
            raise ValueError(f"Obstacles: margin={margin} must be > 1 (the penalty must start outside the disc)")
        if not inflation > -1:
            raise ValueError(f"Obstacles: inflation={inflation} must be > -1")
        self.register_buffer("centers", discs_t[:, :2].clone())
        self.register_buffer("radii", discs_t[:, 2].clone())
        self.y_max = float(y_max)
        self.margin = float(margin)
        self.wall_weight = float(wall_weight)
        self.wall_offset = float(wall_offset)
        self.inflation = float(inflation)

    def inflated(self, inflation: float) -> "Obstacles":
        """A copy with radii scaled by ``1 + inflation`` (relative to the base radii)."""
        discs = torch.cat([self.centers, self.radii[:, None]], dim=1).cpu().tolist()
        out = Obstacles(discs, self.y_max, self.margin, self.wall_weight, self.wall_offset, inflation)
        return out.to(device=self.centers.device, dtype=self.centers.dtype)

    @property
    def effective_radii(self) -> Tensor:
        return self.radii * (1.0 + self.inflation)

    def _normalised_sq_distance(self, position: Tensor) -> Tensor:
        """``|p − c_j|²/r_j²`` of shape (..., J) for positions (..., 2)."""
        diff = position[..., None, :] - self.centers
        return (diff * diff).sum(-1) / self.effective_radii**2

    def potential(self, position: Tensor) -> Tensor:
        """P(p) of shape (...,) for positions (..., 2)."""
        d2 = self._normalised_sq_distance(position)
        discs = torch.relu(self.margin - d2).square().sum(-1)
        wall = torch.relu(position[..., 1].abs() - (self.y_max - self.wall_offset)).square()
        return discs + self.wall_weight * wall

    def collides(self, position: Tensor) -> Tensor:
        """Bool (...,): inside a disc (distance < radius) or outside the corridor."""
        inside = (self._normalised_sq_distance(position) < 1.0).any(-1)
        return inside | (position[..., 1].abs() > self.y_max)

    def clearance(self, position: Tensor) -> Tensor:
        """Smallest ``distance / radius`` over the discs, shape (...,): > 1 is collision-free."""
        return self._normalised_sq_distance(position).min(-1).values.sqrt()

    def wall_gap(self, position: Tensor) -> Tensor:
        """``y_max − |p_y|`` of shape (...,): > 0 is inside the corridor."""
        return self.y_max - position[..., 1].abs()

    def extra_repr(self) -> str:
        return f"n_discs={self.radii.numel()}, y_max={self.y_max}, margin={self.margin}, inflation={self.inflation}"
