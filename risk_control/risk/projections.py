"""The exact Euclidean projections onto the dual sets ∂ρ(0), written once against a communicator.

Two shapes of set cover every measure of :mod:`risk_control.risk.measures`:

* the box with mean one, {lo <= ζ <= hi, E[ζ] = 1} (CVaR, worst case, mean–CVaR): the projection
  of y is ζ = clip(y − τ, lo, hi), with τ the root of F(t) = −Σ clip(y_i − t, lo, hi) = −N;
* the semideviation set {1 + h − E[h] : 0 <= h <= c}: with w = y − 1 the problem is
  min_{h, s} |h − w − s|² (the original up to a constant), so h = clip(w + s, 0, c) with s the root
  of φ(s) = Σ (w_i + s − clip(w_i + s, 0, c)) = 0.

Both F are nondecreasing and piecewise linear with two knots per sample. The communicator's
:meth:`~risk_control.risk.communicator.Communicator.root` locates the piece that crosses the
target; the root then comes from masked sums in closed form, solved twice: the second solve
repairs a piece misjudged by rounding near a knot. Shifting y by any constant (here its median,
which keeps the sums small) moves τ (or s) by that constant and leaves ζ unchanged.
"""
from __future__ import annotations

import math

import torch
from torch import Tensor

from .communicator import Communicator, PiecewiseLinear

__all__ = ["box_projection", "semideviation_projection"]


class _Box(PiecewiseLinear):
    """F(t) = −Σ clip(y_i − t, lo, hi), knots y − lo (and y − hi when hi is finite), target −N."""

    def __init__(self, y: Tensor, lo: float, hi: float, n: int):
        self.y, self.lo, self.hi, self.finite = y, lo, hi, math.isfinite(hi)
        self.knots = torch.cat([y - lo] + ([y - hi] if self.finite else []))
        self.target = -float(n)

    def at(self, t: float) -> Tensor:
        return -torch.clamp(self.y - t, self.lo, self.hi).sum()

    def at_knots(self, knots: Tensor) -> Tensor:
        y, lo, hi, n = self.y, self.lo, self.hi, self.y.numel()
        ys = torch.sort(y).values
        csum = torch.cat([ys.new_zeros(1), torch.cumsum(ys, 0)])
        a = torch.searchsorted(ys, knots + lo, right=True)  # ys[:a] clip to lo
        b = torch.searchsorted(ys, knots + hi) if self.finite else torch.full_like(a, n)
        a = torch.minimum(a, b)  # ys[b:] clip to hi; guards rounding when hi - lo is tiny
        csum_a, csum_b = csum[a], csum[b]
        a, b = a.to(y.dtype), b.to(y.dtype)  # int tensor * python float would give float32
        f = a * lo + (csum_b - csum_a) - (b - a) * knots
        if self.finite:
            f = f + (n - b) * hi
        return -f


def _box_tau(y: Tensor, tau: Tensor, lo: float, hi: float, n: int, comm: Communicator) -> Tensor:
    """Root of Σ clip(y − t, lo, hi) = N on the linear piece that contains ``tau``."""
    d = y - tau
    low, high = d <= lo, d >= hi
    mid = ~(low | high)
    s_mid, n_low, n_high, m = comm.sums(torch.where(mid, y, 0.0), low, high, mid)
    if int(m) == 0:  # F is flat here, so tau itself is a root
        return tau
    # counts are cast first: int tensor * python float would drop to float32
    hi_part = n_high.to(y.dtype) * hi if math.isfinite(hi) else 0.0  # avoids 0*inf
    rhs = s_mid + n_low.to(y.dtype) * lo + hi_part
    return (rhs - n) / m


def box_projection(y: Tensor, lo: float, hi: float, comm: Communicator) -> Tensor:
    """ζ = clip(y − τ, lo, hi) with mean one: the projection of ``y`` (this rank's shard) onto the box
    with mean one; needs lo <= 1 <= hi (unchecked), hi may be inf."""
    if lo == hi:  # the set is the single point zeta = 1
        return torch.ones_like(y)
    n = comm.numel(y)
    y = y - comm.median(y)
    tau = _box_tau(y, _box_tau(y, comm.root(_Box(y, lo, hi, n)), lo, hi, n, comm), lo, hi, n, comm)
    return torch.clamp(y - tau, lo, hi)


class _Semideviation(PiecewiseLinear):
    """φ(s) = Σ (w_i + s − clip(w_i + s, 0, c)), knots −w and c − w, target 0."""

    def __init__(self, w: Tensor, c: float):
        self.w, self.c = w, c
        self.knots = torch.cat([-w, c - w])
        self.target = 0.0

    def at(self, s: float) -> Tensor:
        x = self.w + s
        return (x - torch.clamp(x, 0.0, self.c)).sum()

    def at_knots(self, knots: Tensor) -> Tensor:
        w, c, n = self.w, self.c, self.w.numel()
        ws = torch.sort(w).values
        csum = torch.cat([ws.new_zeros(1), torch.cumsum(ws, 0)])
        a = torch.searchsorted(ws, -knots)  # ws[:a] have w + s < 0
        b = torch.maximum(torch.searchsorted(ws, c - knots, right=True), a)  # ws[b:]: > c
        phi = csum[a] + (csum[n] - csum[b])
        a, b = a.to(w.dtype), b.to(w.dtype)
        return phi + a * knots + (n - b) * (knots - c)


def _semideviation_s(w: Tensor, s: Tensor, c: float, comm: Communicator) -> Tensor:
    """Root of φ on the linear piece that contains ``s``."""
    x = w + s
    neg, pos = x < 0, x > c
    s_out, n_neg, n_pos = comm.sums(torch.where(neg | pos, w, 0.0), neg, pos)
    m = n_neg + n_pos
    if int(m) == 0:  # φ is flat (= 0) here
        return s
    return -(s_out - n_pos.to(w.dtype) * c) / m


def semideviation_projection(y: Tensor, c: float, comm: Communicator) -> Tensor:
    """ζ = 1 + h − E[h], h = clip(w + s, 0, c): the projection of ``y`` (this rank's shard) onto
    {1 + h − E[h] : 0 <= h <= c}."""
    if c == 0.0:
        return torch.ones_like(y)
    w = y - comm.median(y)
    s = _semideviation_s(w, _semideviation_s(w, comm.root(_Semideviation(w, c)), c, comm), c, comm)
    h = torch.clamp(w + s, 0.0, c)
    return 1.0 + h - comm.mean(h)
