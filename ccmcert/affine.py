"""Affine forms (first-order Taylor models) on float64 torch tensors.

An `Affine` (c, G, e) stands for the set of values

    c + G . eps + d,    eps in [-1, 1]^k (shared by every form built from the same box),
                        |d| <= e (element-wise)

with c of shape S, G of shape S + (k,) and e >= 0 of shape S. The noise symbols eps are
the box's own coordinates, eps_j = (x_j - c_j) / r_j, so two forms built from one box stay
correlated: their difference keeps the linear parts that interval arithmetic drops
(de Figueiredo and Stolfi's affine arithmetic; the concretisation of a CROWN-style linear
bound is the same idea). On boxes of half-width r the error of a product or of a smooth
function is O(r^2), where the interval rules' dependency error is O(r).

Round-off (docs/theory.md, "Round-off"): c and G are computed in plain float64; every
rule adds to e Higham's bound gamma_k * (sum of the magnitudes it added up), and the
sums that form e are themselves rounded up by `up_sum`. A non-finite value anywhere
makes the concretised interval the whole line (fail closed).

Smooth univariate functions (the activation sigma and its slope sigma') are split as
phi(p) = lam p + psi(p), lam the chord slope over the range P of p; the linear part is
carried exactly and the range of psi over P, enclosed with the interval rules of phi and
phi' piece by piece (`apply_univariate`), becomes the error term.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from . import interval as iv
from .interval import REL, TINY, UNIT, Interval

Tensor = torch.Tensor


def _gamma(k: int) -> float:
    return (k + 2) * UNIT / (1.0 - (k + 2) * UNIT)


def up_sum(v: Tensor, terms: int) -> Tensor:
    """A float sum of `terms` non-negative numbers, rounded up to cover its own round-off."""
    return v * (1.0 + 2.0 * _gamma(terms)) + TINY


class Affine(NamedTuple):
    c: Tensor  # S
    G: Tensor  # S + (k,)
    e: Tensor  # S, >= 0

    @property
    def spread(self) -> Tensor:
        """max |value - c| over the set: sum |G| + e (rounded up)."""
        return up_sum(self.G.abs().sum(-1) + self.e, self.G.shape[-1] + 1)

    def interval(self) -> Interval:
        """The concretisation: an interval enclosing every value."""
        s = self.spread
        r = iv.outward(self.c - s, self.c + s)
        bad = ~torch.isfinite(self.c) | ~torch.isfinite(s)
        return Interval(torch.where(bad, torch.full_like(r.lo, -math.inf), r.lo),
                        torch.where(bad, torch.full_like(r.hi, math.inf), r.hi))


def from_box(box: Interval) -> Affine:
    """x = c + diag(r) eps over the box (B, n): exact, since [c - r, c + r] contains it."""
    c, r = box.mid, box.rad
    return Affine(c, torch.diag_embed(r), torch.zeros_like(c))


def from_interval(a: Interval, k: int) -> Affine:
    """An interval as an affine form with no linear part (k noise symbols, all unused)."""
    c = a.mid
    return Affine(c, torch.zeros(*c.shape, k, dtype=c.dtype), a.rad)


def linear(W: Tensor, a: Affine, b: Tensor | None = None) -> Affine:
    """W a + b for a point matrix W (h, j) acting on axis 1 of a (batch first): (B, j, ...) -> (B, h, ...)."""
    j = W.shape[-1]
    absW = W.abs()
    c = torch.einsum("hj,bj...->bh...", W, a.c)
    mag_c = torch.einsum("hj,bj...->bh...", absW, a.c.abs())
    if b is not None:
        shape = (1, -1) + (1,) * (a.c.dim() - 2)
        c = c + b.reshape(shape)
        mag_c = mag_c + b.abs().reshape(shape)
    G = torch.einsum("hj,bj...->bh...", W, a.G)
    mag_G = torch.einsum("hj,bj...->bh...", absW, a.G.abs().sum(-1))
    e = torch.einsum("hj,bj...->bh...", absW, a.e)
    e = e + _gamma(j + 1) * (mag_c + mag_G)
    return Affine(c, G, up_sum(e, j + 3))


def scale_add(s: float, a: Affine, shift: Tensor) -> Affine:
    """s a + shift for a scalar s and a point tensor shift broadcasting against a.c."""
    c = s * a.c + shift
    G = s * a.G
    e = abs(s) * a.e + 2.0 * UNIT * (abs(s) * a.c.abs() + shift.abs() + G.abs().sum(-1))
    return Affine(c, G, up_sum(e, a.G.shape[-1] + 3))


def add(a: Affine, b: Affine) -> Affine:
    c = a.c + b.c
    G = a.G + b.G
    e = a.e + b.e + UNIT * (c.abs() + G.abs().sum(-1))
    return Affine(c, G, up_sum(e, a.G.shape[-1] + 3))


def mul_point(a: Affine, w: Tensor) -> Affine:
    """a * w element-wise for a point tensor w broadcasting against a.c."""
    c = a.c * w
    G = a.G * w.unsqueeze(-1)
    e = a.e * w.abs() + UNIT * (c.abs() + G.abs().sum(-1))
    return Affine(c, G, up_sum(e, a.G.shape[-1] + 2))


def mul(a: Affine, b: Affine) -> Affine:
    """a * b element-wise (broadcasting): the linear parts are kept, the quadratic part
    (G_a eps + d_a)(G_b eps + d_b) goes into e as (|G_a| + e_a)(|G_b| + e_b)."""
    c = a.c * b.c
    Ga = a.G * b.c.unsqueeze(-1)
    Gb = b.G * a.c.unsqueeze(-1)
    G = Ga + Gb
    k = a.G.shape[-1]
    quad = (a.G.abs().sum(-1) + a.e) * (b.G.abs().sum(-1) + b.e)
    e = a.c.abs() * b.e + b.c.abs() * a.e + quad
    e = e + 2.0 * UNIT * (c.abs() + Ga.abs().sum(-1) + Gb.abs().sum(-1))
    return Affine(c, G, up_sum(e, 2 * k + 8))


PIECES = 4  # sub-intervals of the pre-activation range in `apply_univariate`


def apply_univariate(a: Affine, P: Interval, phi, dphi, pieces: int = PIECES) -> Affine:
    """phi(a) for a smooth phi over an interval P that contains every value of a.

    `phi(t)` evaluates phi at points, to within |phi(t)| * REL + TINY (the accuracy every
    interval rule of interval.py assumes of torch's kernels); `dphi(t)`, for a grid t
    (..., K + 1), returns enclosures (lo, hi) of phi' over the K pieces [t_i, t_{i+1}].

    phi(p) = lam p + psi(p) with lam the chord slope of phi over P; the range of psi over P
    is enclosed piece by piece over `pieces` sub-intervals: where [phi'] lies on one side
    of lam, psi is monotone and its range is that of its end values; elsewhere the mean
    value theorem from either end. The linear part lam (p - c) is kept exactly, so the
    error is the width of psi's range: second order in P's width, and for the paper's
    activation close to the best linear fit.

    Round-off: the piece bounds are computed in plain float64 (at most five rounded
    operations on numbers no larger than mag = |phi(t)| + |lam t| + (|phi'| + |lam|) w), and
    widened at the end by 8 * UNIT * mag + TINY, besides phi's own REL margin."""
    lo, hi = P.lo, P.hi
    finite = torch.isfinite(lo) & torch.isfinite(hi)
    lo = torch.where(finite, lo, torch.zeros_like(lo))
    hi = torch.where(finite, hi, torch.zeros_like(hi))
    steps = torch.arange(pieces + 1, dtype=lo.dtype) / pieces
    t = lo.unsqueeze(-1) + (hi - lo).unsqueeze(-1) * steps  # (..., K + 1), non-decreasing
    t[..., 0], t[..., -1] = lo, hi
    v = phi(t)
    v_err = v.abs() * REL + TINY
    width = hi - lo
    lam = (v[..., -1] - v[..., 0]) / torch.where(width > 0, width, torch.ones_like(width))
    lam = torch.where(torch.isfinite(lam), lam, torch.zeros_like(lam))
    lam_t = lam.unsqueeze(-1)
    psi = v - lam_t * t  # psi at the grid points, to within v_err + round-off
    t0, t1 = t[..., :-1], t[..., 1:]
    s_lo, s_hi = dphi(t)  # phi' on each piece
    w = t1 - t0
    up_dev = (s_hi - lam_t).clamp(min=0.0)  # how fast psi can rise
    down_dev = (lam_t - s_lo).clamp(min=0.0)  # how fast psi can fall
    left, right = psi[..., :-1], psi[..., 1:]
    # from the left end: psi(p) in psi(t_i) + [-down_dev, up_dev] w; from the right end:
    # psi(p) in psi(t_{i+1}) + [-up_dev, down_dev] w; intersect the two.
    piece_hi = torch.minimum(left + up_dev * w, right + down_dev * w)
    piece_lo = torch.maximum(left - down_dev * w, right - up_dev * w)
    inc, dec = s_lo >= lam_t, s_hi <= lam_t
    piece_hi = torch.where(inc, right, torch.where(dec, left, piece_hi))
    piece_lo = torch.where(inc, left, torch.where(dec, right, piece_lo))
    err = torch.maximum(v_err[..., :-1], v_err[..., 1:])
    mag = torch.maximum(v[..., :-1].abs(), v[..., 1:].abs()) + lam_t.abs() * torch.maximum(t0.abs(), t1.abs()) \
        + (torch.maximum(s_lo.abs(), s_hi.abs()) + lam_t.abs()) * w
    err = err + 8.0 * UNIT * mag + TINY
    psi_lo = (piece_lo - err).min(-1).values
    psi_hi = (piece_hi + err).max(-1).values
    # phi(p) = lam (p - c) + (lam c + psi(p)), p - c = G eps + d
    lc = lam * a.c
    centre = lc + 0.5 * (psi_lo + psi_hi)
    half = 0.5 * (psi_hi - psi_lo)
    G = a.G * lam.unsqueeze(-1)
    e = half + lam.abs() * a.e + 2.0 * UNIT * (lc.abs() + centre.abs() + psi_lo.abs() + psi_hi.abs()) \
        + UNIT * G.abs().sum(-1)
    e = torch.where(finite & torch.isfinite(e), e, torch.full_like(e, math.inf))
    return Affine(centre, G, up_sum(e, a.G.shape[-1] + 6))
