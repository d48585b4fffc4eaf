"""Disc obstacles in a straight corridor: the smooth penalty P and the collision test (docs/method.md §5)."""
from __future__ import annotations

import math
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

    # ----- fast paths for risk_control.engines.adjoint: the same values, fewer and larger ops ----
    # A Python loop over the few discs on (...,) vectors: far cheaper than the
    # (..., J, 2) broadcast, whose reductions run over tiny trailing dimensions.
    # Each |p − c_j|²/r_j² is formed with the same float operations as
    # _normalised_sq_distance, so collision flags agree bit for bit. A disc whose
    # margin circle misses the bounding box of all the points, or a wall that no
    # point nears, adds exactly 0 and is skipped: a bundle of paths is near one
    # disc at a time.
    def discs(self) -> list[tuple[float, float, float]]:
        """Every disc as (c_x, c_y, r²), with the inflated radii: the Python numbers the per-disc loops use.

        Read from the buffers once per (buffer objects, their in-place versions, inflation): the
        per-step loops call this at every time step, and three ``.tolist()`` cost more than the
        loops' arithmetic at a few thousand paths. The key holds the buffers themselves, so an
        id cannot be reused by a new tensor while it is kept.
        """
        versions = (self.centers._version, self.radii._version, self.inflation)
        cached = self.__dict__.get("_discs_cache")   # (centers, radii, versions, discs)
        if cached is None or cached[0] is not self.centers or cached[1] is not self.radii or cached[2] != versions:
            discs = list(zip(self.centers[:, 0].tolist(), self.centers[:, 1].tolist(),
                             (self.effective_radii**2).tolist()))
            cached = self.__dict__["_discs_cache"] = (self.centers, self.radii, versions, discs)
        return cached[3]

    @staticmethod
    def bounding_box(px: Tensor, py: Tensor) -> tuple[float, float, float, float] | None:
        """(x_lo, x_hi, y_lo, y_hi) of the points, or None where there are none or one is not finite."""
        if px.numel() == 0:
            return None
        box = torch.stack([*torch.aminmax(px), *torch.aminmax(py)]).tolist()
        return tuple(box) if all(map(math.isfinite, box)) else None

    @staticmethod
    def near_box(discs: list[tuple[float, float, float]], box: tuple[float, float, float, float], reach: float,
                 slack: float = 1.0) -> list[tuple[float, float, float]]:
        """The discs (c_x, c_y, r²) some point of ``box`` is within d² < reach · r² · slack of."""
        x_lo, x_hi, y_lo, y_hi = box
        return [(cx, cy, r2) for cx, cy, r2 in discs
                if max(x_lo - cx, 0.0, cx - x_hi) ** 2 + max(y_lo - cy, 0.0, cy - y_hi) ** 2 < reach * r2 * slack]

    def _culled(self, px: Tensor, py: Tensor) -> tuple[list[tuple[float, float, float]], bool, bool]:
        """The discs (c_x, c_y, r²) that may touch a point, and whether the wall penalty or the
        corridor test may be nonzero, from the points' bounding box."""
        discs, box = self.discs(), self.bounding_box(px, py)
        if box is None:
            return discs, True, True
        # slack for the rounding of the computed d² and of the thresholds cast to the
        # points' dtype: skip only what is provably zero
        eps = 1024 * torch.finfo(px.dtype).eps
        near = self.near_box(discs, box, self.margin, 1.0 + eps)
        _, _, y_lo, y_hi = box
        height, tol = max(-y_lo, y_hi), eps * max(1.0, abs(self.y_max), abs(self.wall_offset))
        return near, height > self.y_max - self.wall_offset - tol, height > self.y_max - tol

    def potential_terms(self, position: Tensor, with_grad: bool = False) -> tuple[Tensor, Tensor, Tensor | None]:
        """``(potential(p), collides(p), ∇P(p) or None)``: (...,), (...,), (..., 2), one distance pass.

        ∇P takes relu'(0) = 0 and |·|'(0) = 0, as autograd does; it is stored
        component-major, so each component stays a contiguous vector downstream.
        """
        px, py = position[..., 0], position[..., 1]
        potential, inside, grad_x, grad_y = self.coordinate_terms(px, py, with_grad)
        zeros = lambda: torch.zeros_like(px)  # noqa: E731
        potential = zeros() if potential is None else potential
        inside = torch.zeros_like(px, dtype=torch.bool) if inside is None else inside
        if not with_grad:
            return potential, inside, None
        grad_x, grad_y = zeros() if grad_x is None else grad_x, zeros() if grad_y is None else grad_y
        return potential, inside, torch.stack([grad_x, grad_y]).movedim(0, -1)

    def coordinate_terms(self, px: Tensor, py: Tensor, with_grad: bool
               ) -> tuple[Tensor | None, Tensor | None, Tensor | None, Tensor | None]:
        """P, the collision flags, ∂P/∂p_x and ∂P/∂p_y, each (...,) or None where it is zero."""
        near, wall_near, wall_hit = self._culled(px, py)
        potential = inside = grad_x = grad_y = None
        for cx, cy, r2 in near:
            dx, dy = px - cx, py - cy
            d2 = (dx * dx + dy * dy) / r2
            excess = torch.relu(self.margin - d2)
            potential = excess.square() if potential is None else potential.addcmul_(excess, excess)
            inside = d2 < 1.0 if inside is None else inside.logical_or_(d2 < 1.0)
            if with_grad:
                # d/dp relu(m − d²/r²)² = −2 relu(m − d²/r²) · 2 (p − c)/r²
                slope = -4.0 / r2
                # a first term rounds as addcmul's value·t1·t2 does, so skipping a disc changes no bit
                grad_x = excess.mul(slope).mul_(dx) if grad_x is None else grad_x.addcmul_(excess, dx, value=slope)
                grad_y = excess.mul(slope).mul_(dy) if grad_y is None else grad_y.addcmul_(excess, dy, value=slope)
        if wall_near:
            height = py.abs()
            wall = torch.relu(height - (self.y_max - self.wall_offset))
            potential = wall.mul(self.wall_weight).mul_(wall) if potential is None \
                else potential.addcmul_(wall, wall, value=self.wall_weight)
            if wall_hit:
                inside = height > self.y_max if inside is None else inside.logical_or_(height > self.y_max)
            if with_grad:
                push = torch.copysign(wall, py) * (2.0 * self.wall_weight)
                grad_y = push if grad_y is None else grad_y.add_(push)
        return potential, inside, grad_x, grad_y

    def potential_grad(self, position: Tensor) -> Tensor:
        """∇P(p) of shape (..., 2) for positions (..., 2); see :meth:`potential_terms`."""
        return self.potential_terms(position, with_grad=True)[2]

    def clearance(self, position: Tensor) -> Tensor:
        """Smallest ``distance / radius`` over the discs, shape (...,): > 1 is collision-free."""
        return self._normalised_sq_distance(position).min(-1).values.sqrt()

    def closest_approach(self, n_paths: int, like: Tensor) -> "ClosestApproach":
        """A tracker of each of ``n_paths`` paths' closest approach to a disc (see :class:`ClosestApproach`)."""
        return ClosestApproach(self, n_paths, like)

    def wall_gap(self, position: Tensor) -> Tensor:
        """``y_max − |p_y|`` of shape (...,): > 0 is inside the corridor."""
        return self.y_max - position[..., 1].abs()

    def extra_repr(self) -> str:
        return f"n_discs={self.radii.numel()}, y_max={self.y_max}, margin={self.margin}, inflation={self.inflation}"


class ClosestApproach:
    """Each path's smallest ``|p − c_j| / r_j`` over the positions it is shown, for every disc j.

    :meth:`update` takes the positions of all paths as two coordinate vectors (N,) and keeps, per
    disc, the running minimum of ``(p_x − c_x)² + (p_y − c_y)²`` (five in-place vector operations
    a disc, no (N, J, 2) temporaries); :meth:`value` divides by r_j² once and takes the square root
    of the smallest. Dividing by a positive constant and taking the minimum commute, so the value
    is the minimum over the positions of :meth:`Obstacles.clearance`, formed as
    :meth:`Obstacles.coordinate_terms` forms its d² (below 1 exactly where a position is inside).
    """

    def __init__(self, obstacles: Obstacles, n_paths: int, like: Tensor):
        self.discs = obstacles.discs()
        self.nearest = like.new_full((len(self.discs), n_paths), float("inf"))
        self.dx, self.dy = like.new_empty(n_paths), like.new_empty(n_paths)

    def update(self, px: Tensor, py: Tensor) -> None:
        for j, (cx, cy, _) in enumerate(self.discs):
            dx, dy = torch.sub(px, cx, out=self.dx), torch.sub(py, cy, out=self.dy)
            dx.mul_(dx).addcmul_(dy, dy)
            torch.minimum(self.nearest[j], dx, out=self.nearest[j])

    def value(self) -> Tensor:
        """(N,): min over the discs and the positions shown of |p − c_j| / r_j (inf without discs)."""
        if not self.discs:
            return self.nearest.new_full(self.nearest.shape[1:], float("inf"))
        r2 = self.nearest.new_tensor([r2 for *_, r2 in self.discs])
        return (self.nearest / r2[:, None]).min(0).values.sqrt()
