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
sums that form e are themselves rounded up by `up_sum`. A form may carry g1, an upper bound
of sum |G| that the rule producing it knew without a pass over G; it only enters these
round-off allowances (where its own relative error is second order and covered by
`up_sum`), never the spread, which always sums |G| itself. A non-finite value anywhere
makes the concretised interval the whole line (fail closed).

Smooth univariate functions (the activation sigma and its slope sigma') are split as
phi(p) = lam p + psi(p), lam the chord slope over the range P of p; the linear part is
carried exactly and the range of psi over P, enclosed piece by piece from phi's values and
an enclosure of phi' (`linearise`), becomes the error term.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from ccmcert.arith import interval as iv
from ccmcert.arith._rounding import REL, TINY, UNIT, gamma, up_sum
from ccmcert.arith.interval import Interval

Tensor = torch.Tensor


def l1(G: Tensor) -> Tensor:
    """sum |G| over the last axis (a matrix-vector product: much faster than .sum(-1) for
    the short noise axes here; the sum's round-off is covered wherever it enters e)."""
    return G.abs() @ torch.ones(G.shape[-1], dtype=G.dtype)


class Affine(NamedTuple):
    c: Tensor  # S
    G: Tensor  # S + (k,)
    e: Tensor  # S, >= 0
    g1: Tensor | None = None  # S: an upper bound of sum |G| over k (round-off terms only), or None

    @property
    def g1_bound(self) -> Tensor:
        """An upper bound of sum |G| over the noise axis, for round-off allowances: the
        stored one where a rule knew it (saves a pass over G), else computed."""
        return l1(self.G) if self.g1 is None else self.g1

    @property
    def spread(self) -> Tensor:
        """max |value - c| over the set: sum |G| + e (rounded up)."""
        return up_sum(l1(self.G) + self.e, self.G.shape[-1] + 1)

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


def linear(W: Tensor, a: Affine, b: Tensor | None = None, extra_terms: int = 0) -> Affine:
    """W a + b for a point matrix W (h, j) acting on axis 1 of a (batch first): (B, j, ...) -> (B, h, ...).

    `extra_terms` widens the round-off allowance to gamma_(j + 1 + extra), for a W whose
    entries are themselves rounded products of the true ones."""
    j = W.shape[-1] + extra_terms
    absW = W.abs()
    c = torch.einsum("hj,bj...->bh...", W, a.c)
    mag_c = torch.einsum("hj,bj...->bh...", absW, a.c.abs())
    if b is not None:
        shape = (1, -1) + (1,) * (a.c.dim() - 2)
        c = c + b.reshape(shape)
        mag_c = mag_c + b.abs().reshape(shape)
    G = torch.einsum("hj,bj...->bh...", W, a.G)
    mag_G = torch.einsum("hj,bj...->bh...", absW, a.g1_bound)  # >= sum |W| |G|, and >= sum |W G|
    e = torch.einsum("hj,bj...->bh...", absW, a.e)
    e = e + gamma(j + 1) * (mag_c + mag_G)
    return Affine(c, G, up_sum(e, j + 3), mag_G * (1.0 + 2.0 * gamma(j + 1)))


def scale_add(s: float, a: Affine, shift: Tensor) -> Affine:
    """s a + shift for a scalar s and a point tensor shift broadcasting against a.c."""
    c = s * a.c + shift
    G = s * a.G
    g1 = abs(s) * a.g1_bound * (1.0 + 2.0 * UNIT)
    e = abs(s) * a.e + 2.0 * UNIT * (abs(s) * a.c.abs() + shift.abs() + g1)
    return Affine(c, G, up_sum(e, a.G.shape[-1] + 3), g1)


def mul_point(a: Affine, w: Tensor) -> Affine:
    """a * w element-wise for a point tensor w broadcasting against a.c."""
    c = a.c * w
    G = a.G * w.unsqueeze(-1)
    g1 = a.g1_bound * w.abs() * (1.0 + 2.0 * UNIT)
    e = a.e * w.abs() + UNIT * (c.abs() + g1)
    return Affine(c, G, up_sum(e, a.G.shape[-1] + 2), g1)


def mul(a: Affine, b: Affine) -> Affine:
    """a * b element-wise (broadcasting): the linear parts are kept, the quadratic part
    (G_a eps + d_a)(G_b eps + d_b) goes into e as (|G_a| + e_a)(|G_b| + e_b)."""
    c = a.c * b.c
    G = a.G * b.c.unsqueeze(-1) + b.G * a.c.unsqueeze(-1)
    k = a.G.shape[-1]
    la, lb = l1(a.G), l1(b.G)  # exact sums: the quadratic term's size depends on them
    quad = (la + a.e) * (lb + b.e)
    g1 = (b.c.abs() * la + a.c.abs() * lb) * (1.0 + 2.0 * gamma(k + 2))  # >= sum |G_a c_b| + |G_b c_a| >= sum |G|
    e = a.c.abs() * b.e + b.c.abs() * a.e + quad
    e = e + 2.0 * UNIT * (c.abs() + g1)
    return Affine(c, G, up_sum(e, 2 * k + 8), g1)


PIECES = 4  # sub-intervals of the pre-activation range (`grid`, `linearise`)


def grid(P: Interval, pieces: int = PIECES) -> tuple[Tensor, Tensor]:
    """A non-decreasing grid t (..., pieces + 1) over each interval of P, its ends exactly
    P's (non-finite intervals get a dummy grid and `finite` False)."""
    lo, hi = P.lo, P.hi
    finite = torch.isfinite(lo) & torch.isfinite(hi)
    lo = torch.where(finite, lo, torch.zeros_like(lo))
    hi = torch.where(finite, hi, torch.zeros_like(hi))
    steps = torch.arange(pieces + 1, dtype=lo.dtype) / pieces
    t = lo.unsqueeze(-1) + (hi - lo).unsqueeze(-1) * steps  # t_0 = lo exactly
    t[..., -1] = hi
    return t, finite


def linearise(a: Affine, t: Tensor, finite: Tensor, v: Tensor, s_lo: Tensor, s_hi: Tensor,
              s_margin: float | Tensor, s_mag: float | Tensor, v_mag: Tensor | None = None) -> Affine:
    """phi(a) for a smooth phi, given a grid t (..., K + 1) over an interval that contains
    every value of a, phi's values v at the grid points (each to within v_mag REL + TINY, the
    accuracy every interval rule of interval.py assumes of torch's kernels; v_mag = |v| unless
    phi's evaluation cancels, as alpha s + (1 - alpha) softplus(s) does near its root), and, over the
    K pieces [t_i, t_(i+1)], numbers s_lo <= s_hi such that [s_lo - s_margin, s_hi + s_margin]
    encloses phi' on the piece; s_mag >= |phi'| everywhere on the grid.

    phi(p) = lam p + psi(p) with lam the chord slope of phi over the grid; the range of psi
    is enclosed piece by piece by the mean value theorem from either end of the piece,
    psi(p) in psi(t_i) + [-down, up] w and psi(p) in psi(t_(i+1)) + [-up, down] w with
    up = max(s_hi - lam, 0), down = max(lam - s_lo, 0): where phi' stays on one side of
    lam (psi monotone) the two meet at the piece's end values. The linear part lam (p - c)
    is kept exactly, so the error is the width of psi's range: second order in the width
    of the grid, and for the paper's activation close to the best linear fit.

    Round-off and margins: s_margin moves each piece bound by at most s_margin * width; the
    piece bounds take at most five rounded operations on numbers no larger than
    mag = max |v| + |lam| max |t| + (s_mag + |lam|) width. Both go into one allowance,
    with the values' REL margin, added to psi's range."""
    lo, hi = t[..., 0], t[..., -1]
    width = hi - lo
    lam = (v[..., -1] - v[..., 0]) / torch.where(width > 0, width, torch.ones_like(width))
    lam = torch.where(torch.isfinite(lam), lam, torch.zeros_like(lam))
    lam_t = lam.unsqueeze(-1)
    psi = v - lam_t * t  # psi at the grid points
    w = t[..., 1:] - t[..., :-1]
    up = (s_hi - lam_t).clamp_(min=0.0).mul_(w)  # how far psi can rise over a piece
    down = (lam_t - s_lo).clamp_(min=0.0).mul_(w)  # how far it can fall
    left, right = psi[..., :-1], psi[..., 1:]
    psi_hi = torch.minimum(left + up, right + down).amax(-1)
    psi_lo = torch.maximum(left - down, right - up).amin(-1)
    vmax = v.abs().amax(-1)
    vm = vmax if v_mag is None else torch.maximum(vmax, v_mag.amax(-1))
    lam_abs = lam.abs()
    mag = vm + lam_abs * torch.maximum(lo.abs(), hi.abs()) + (s_mag + lam_abs) * width
    err = vm * REL + 8.0 * UNIT * mag + s_margin * width * (1.0 + 4 * UNIT) + 2 * TINY
    psi_lo, psi_hi = psi_lo - err, psi_hi + err
    # phi(p) = lam (p - c) + (lam c + psi(p)), p - c = G eps + d
    lc = lam * a.c
    centre = lc + 0.5 * (psi_lo + psi_hi)
    half = 0.5 * (psi_hi - psi_lo)
    G = a.G * lam.unsqueeze(-1)
    g1 = lam_abs * a.g1_bound * (1.0 + 2.0 * UNIT)
    e = half + lam_abs * a.e + 2.0 * UNIT * (lc.abs() + centre.abs() + psi_lo.abs() + psi_hi.abs()) + UNIT * g1
    e = torch.where(finite & torch.isfinite(e), e, torch.full_like(e, math.inf))
    return Affine(centre, G, up_sum(e, a.G.shape[-1] + 6), g1)
