"""Actuator limits on a region: the largest sub-level set of a quadratic on which the certified
controller's output provably lies in the input box U (docs/theory.md, section 6.2).

For V(x) = (x - x*)' P (x - x*) with P symmetric positive definite and a box B of states,
`input_level` returns a sound lower bound of

    c_U = inf { V(x) : x in B, u(x) not in U }        (capped at c_max),

so that u(x) lies in U for every x in B with V(x) <= level. It is a branch and bound over
sub-boxes of B. A box whose enclosure of u (ccmcert.model.enclosures.controller_value_box) lies in U
is discharged. On the others V is bounded below where u may leave U, by the larger of

- the centred form V(x) = V(c) + 2 (c - x*)' P h + h' P h >= V(c) - 2 |P (c - x*)|' w
  (x = c + h, |h| <= w, h' P h >= 0), exact to second order in the box's width;
- the mean value form of each input: u_j(x) <= u_j(c) + a' (x - c) + r' w with a the midpoint
  of the enclosure of du_j/dx over the box and r its radius, so u_j(x) > hi_j needs
  a' (x - x*) >= t, and V >= t^2 / (a' P^-1 a) on that half-space (the same for lo_j with -a).
  For a linear controller this is the exact level on the first box.

A box whose bound exceeds the current estimate of c_U does not matter; the others are split.
The estimate is V at points where u provably leaves U in float (box centres and each
half-space's nearest point to x*, clipped to the box): it can only lower the level. The
level is the smallest bound over the boxes left. Every bound is evaluated with outward
rounding; P^-1 enters through a computed inverse with a residual bound.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ccmcert.arith import interval as iv
from ccmcert.arith._rounding import down, gamma, up_sum
from ccmcert.model.enclosures import controller_jacobian_box, controller_value_box
from ccmcert.arith.interval import Interval
from ccmcert.model.nets import Controller

DTYPE = torch.float64
Tensor = torch.Tensor

MAX_BOXES = 200_000   # boxes examined per level search
GAP = 1e-3            # stop when the sound level is within this relative gap of the estimate
CHUNK = 8192          # boxes per enclosure call


@dataclass(frozen=True)
class InputLevel:
    """The outcome of `input_level`: the sound level, the estimate from above, the work done."""

    level: float       # u(x) in U wherever V(x) <= level inside the box searched
    estimate: float    # the smallest V found at a point whose u leaves U (inf if none)
    boxes: int         # boxes examined
    closed: bool       # whether level reached (1 - GAP) * min(estimate, c_max)


def v_lower(P: Tensor, x_star: Tensor, boxes: Tensor) -> Tensor:
    """Sound lower bounds of V over boxes (N, n, 2) by the centred form (module docstring)."""
    c, w = _centre(boxes)
    d = iv.sub(iv.point(c), iv.point(x_star.expand_as(c)))
    g = _column(iv.matmul_point(P, _row(d)))
    vc = iv.mul(d, g)
    n = c.shape[-1]
    vc_lo = vc.lo.sum(-1) - gamma(n) * vc.lo.abs().sum(-1)
    return down(vc_lo - up_sum(2.0 * (g.mag * w).sum(-1), n))


def _centre(boxes: Tensor) -> tuple[Tensor, Tensor]:
    lo, hi = boxes[..., 0], boxes[..., 1]
    c = 0.5 * (lo + hi)
    return c, torch.maximum(hi - c, c - lo) * (1.0 + 2.0**-50)


def _row(a: Interval) -> Interval:
    return Interval(a.lo.unsqueeze(-1), a.hi.unsqueeze(-1))


def _column(a: Interval) -> Interval:
    return Interval(a.lo[..., 0], a.hi[..., 0])


@dataclass(frozen=True)
class Inverse:
    """A computed inverse X of P with a bound e of |I - P X|_2 (< 1): a' P^-1 a <= a' X a +
    |X a| |a| e / (1 - e) (P^-1 = X (I - E)^-1, |X|_2 <= |X a|... bounded via |X|_F)."""

    X: Tensor
    err: float   # upper bound of |P^-1 - X|_2

    @staticmethod
    def of(P: Tensor) -> "Inverse":
        n = P.shape[0]
        X = torch.linalg.inv(P)
        X = 0.5 * (X + X.T)
        E = iv.sub(iv.point(torch.eye(n, dtype=DTYPE)), iv.matmul_point(P, iv.point(X)))
        e = float(E.mag.square().sum().sqrt()) * (1.0 + gamma(n * n))
        if not e < 0.5:
            return Inverse(X, math.inf)
        x_norm = float(X.square().sum().sqrt()) * (1.0 + gamma(n * n))
        return Inverse(X, x_norm * e / (1.0 - e) * (1.0 + 8 * 2.0**-53))

    def quad_upper(self, a: Tensor) -> Tensor:
        """Upper bounds of a' P^-1 a for rows a (..., n)."""
        Xa = iv.matmul_point(self.X, _row(iv.point(a)))
        q = iv.mul(iv.point(a), _column(Xa)).hi.sum(-1)
        n = a.shape[-1]
        q = q + gamma(n) * iv.mul(iv.point(a), _column(Xa)).mag.sum(-1)
        return up_sum(q + self.err * a.square().sum(-1) * (1.0 + gamma(n)), 2)


def _halfspace_bounds(ctrl: Controller, P_inv: Inverse, x_star: Tensor, U: Tensor, boxes: Tensor,
                      u_box: Interval) -> tuple[Tensor, Tensor]:
    """The mean value form's lower bound of V where u may leave U (module docstring), (N,), and
    each half-space's point nearest x* in the metric, clipped to its box, (N, 2m, n)."""
    c, w = _centre(boxes)
    with torch.no_grad():
        J = controller_jacobian_box(ctrl, Interval(boxes[..., 0], boxes[..., 1]))  # (N, m, n)
        uc = controller_value_box(ctrl, Interval(c, c))                            # (N, m)
    a = 0.5 * (J.lo + J.hi)
    r = torch.maximum(J.hi - a, a - J.lo) * (1.0 + 2.0**-50)
    n = c.shape[-1]
    rw = up_sum((r * w.unsqueeze(-2)).sum(-1), n)
    d = iv.sub(iv.point(c), iv.point(x_star.expand_as(c)))
    ad = _column(iv.matmul_point(a, _row(d)))                                      # a'(c - x*), (N, m)
    t_hi = down(down(down(U[:, 1] - uc.hi) - rw) + ad.lo)                          # a'(x - x*) >= t_hi
    t_lo = down(down(down(uc.lo - U[:, 0]) - rw) - ad.hi)                          # -a'(x - x*) >= t_lo
    t = torch.cat([t_hi, t_lo], -1)                                                # (N, 2m)
    sides = torch.cat([a, -a], -2)                                                 # (N, 2m, n)
    q = P_inv.quad_upper(sides)
    bound = torch.where(t > 0, down(t.clamp(min=0).square() / q), torch.zeros_like(t))
    possible = torch.cat([u_box.hi > U[:, 1], u_box.lo < U[:, 0]], -1)
    bound = torch.where(possible, bound, torch.full_like(bound, math.inf))
    Xa = sides @ P_inv.X
    qf = (sides * Xa).sum(-1).clamp(min=1e-300)
    nearest = x_star + (t.clamp(min=0) * (1.0 + 1e-9) / qf).unsqueeze(-1) * Xa  # just past the limit
    nearest = torch.minimum(torch.maximum(nearest, boxes[:, None, :, 0]), boxes[:, None, :, 1])
    return bound.min(-1).values, nearest


def leaves(U: Tensor, lo: Tensor, hi: Tensor) -> Tensor:
    """Whether the enclosures [lo, hi] (N, m) are not inside U (m, 2): (N,) bool."""
    return ((lo < U[:, 0]) | (hi > U[:, 1])).any(-1)


def split(boxes: Tensor, scale: Tensor) -> Tensor:
    """Bisect each box (N, n, 2) along its widest side relative to `scale` (n,): (2N, n, 2)."""
    width = (boxes[..., 1] - boxes[..., 0]) / scale
    k = width.argmax(-1)
    rows = torch.arange(len(boxes))
    mid = 0.5 * (boxes[rows, k, 0] + boxes[rows, k, 1])
    left, right = boxes.clone(), boxes.clone()
    left[rows, k, 1] = mid
    right[rows, k, 0] = mid
    return torch.cat([left, right])


def _estimate(ctrl: Controller, P: Tensor, x_star: Tensor, U: Tensor, points: Tensor) -> float:
    """The smallest V at points (N, n) where u leaves U in float (inf if nowhere)."""
    with torch.no_grad():
        u = ctrl(points)
    bad = ((u < U[:, 0]) | (u > U[:, 1])).any(-1)
    if not bool(bad.any()):
        return math.inf
    d = points[bad] - x_star
    return float(torch.einsum("bi,ij,bj->b", d, P, d).min())


def _bad_bounds(ctrl: Controller, P: Tensor, P_inv: Inverse, x_star: Tensor, U: Tensor,
                boxes: Tensor) -> tuple[Tensor, Tensor, float]:
    """For the boxes where u may leave U: those boxes, the lower bound of V where it may, and
    the estimate of c_U from their candidate points."""
    keep, bound, estimate = [], [], math.inf
    for s in range(0, boxes.shape[0], CHUNK):
        b = boxes[s:s + CHUNK]
        with torch.no_grad():
            u = controller_value_box(ctrl, Interval(b[..., 0], b[..., 1]))
        bad = leaves(U, u.lo, u.hi)
        b, u = b[bad], Interval(u.lo[bad], u.hi[bad])
        if not b.shape[0]:
            continue
        hs, nearest = _halfspace_bounds(ctrl, P_inv, x_star, U, b, u)
        keep.append(b)
        bound.append(torch.maximum(v_lower(P, x_star, b), hs))
        points = torch.cat([_centre(b)[0], nearest.reshape(-1, b.shape[1])])
        estimate = min(estimate, _estimate(ctrl, P, x_star, U, points))
    if not keep:
        return boxes[:0], torch.zeros(0, dtype=DTYPE), estimate
    return torch.cat(keep), torch.cat(bound), estimate


CAP_FACTOR = 4.0   # an unbounded X: the level searched reaches this many times the linear part's own
FAR_CAP = 1e6      # ... or, where the linear part is zero on every limited input, semi-axes of this length


def input_cap(M: Tensor, K: Tensor, u_star: Tensor, U: Tensor) -> float:
    """A finite level up to which the input search looks on an unbounded X (docs/theory.md 10.5):
    CAP_FACTOR times the level at which the linear part u* - K (x - x*) alone reaches a limit,
    min_j ubar_j^2 / (k_j M^-1 k_j'), or the level whose semi-axes are FAR_CAP where no limited
    input has a linear part. Any finite value is sound (the level found never exceeds it); this
    one only decides how far the search looks."""
    with torch.no_grad():
        Minv = torch.linalg.inv(M)
        ubar = torch.minimum(u_star - U[:, 0], U[:, 1] - u_star)
        spread = torch.einsum("ji,ik,jk->j", K, Minv, K)
        ok = torch.isfinite(ubar) & (spread > 0)
        lin = float((ubar[ok].square() / spread[ok]).min()) if bool(ok.any()) else math.inf
        far = FAR_CAP**2 * float(torch.linalg.eigvalsh(M)[0])
        return min(CAP_FACTOR * lin, far) if math.isfinite(lin) else far


def input_level(ctrl: Controller, P: Tensor, x_star: Tensor, box: Tensor, U: Tensor | None, c_max: float,
                max_boxes: int = MAX_BOXES, gap: float = GAP) -> InputLevel:
    """The largest level (a sound lower bound) of V = (x - x*)' P (x - x*) on the box (n, 2) up to
    which u(x) lies in U (m, 2); c_max where U is None (module docstring)."""
    if U is None or not bool(torch.isfinite(U).any()):
        return InputLevel(c_max, math.inf, 0, True)
    P_inv = Inverse.of(P)
    scale = (box[:, 1] - box[:, 0]).clamp(min=1e-300)
    active, parked, estimate, examined = box[None].clone(), math.inf, math.inf, 0
    while active.shape[0]:
        examined += active.shape[0]
        active, v, found = _bad_bounds(ctrl, P, P_inv, x_star, U, active)
        estimate = min(estimate, found)
        cap = min(estimate, c_max)
        near = v >= (1.0 - gap) * cap
        if bool((near & (v < cap)).any()):
            parked = min(parked, float(v[near & (v < cap)].min()))
        active, v = active[~near], v[~near]
        if active.shape[0] and examined + 2 * active.shape[0] > max_boxes:
            return InputLevel(max(min(cap, parked, float(v.min())), 0.0), estimate, examined, False)
        active = split(active, scale) if active.shape[0] else active
    return InputLevel(max(min(estimate, c_max, parked), 0.0), estimate, examined, True)
