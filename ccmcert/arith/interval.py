"""Interval arithmetic on float64 torch tensors.

An `Interval` is a pair of tensors of the same shape with ``lo <= hi`` element-wise;
every function here returns an enclosure of the exact real-valued result for all
points of its inputs. The rules are small pure functions (in the style of cvxpy's
``utilities/bounds.py``), kept apart from the code that walks expression graphs.

Round-off (docs/theory.md, "Round-off"): every rule widens its result outward by
``|v| * REL + TINY``. ``REL = 2**-49`` (8 ulp) covers the correctly rounded basic
operations and the <= 4 ulp error of torch's transcendental kernels; ``TINY``
covers underflow. Matrix products add Higham's bound ``gamma_k * |W| |Q|`` for the
accumulated error of a length-k dot product. NaN, produced only by undefined
operations, is replaced by the whole real line (fail closed). Inflation is made of
ordinary arithmetic, so the rules are also differentiable and serve in training.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

Tensor = torch.Tensor

from ccmcert.arith._rounding import gamma
from ccmcert.arith._rounding import down as _down
from ccmcert.arith._rounding import nan_matmul as _nan_matmul
from ccmcert.arith._rounding import up as _up


class Interval(NamedTuple):
    lo: Tensor
    hi: Tensor

    @property
    def mid(self) -> Tensor:
        return 0.5 * self.lo + 0.5 * self.hi

    @property
    def rad(self) -> Tensor:
        """A radius r with [mid - r, mid + r] containing the interval (rounded up)."""
        m = self.mid
        return _up(torch.maximum(self.hi - m, m - self.lo))

    @property
    def mag(self) -> Tensor:
        """max |v| over the interval."""
        return torch.maximum(self.lo.abs(), self.hi.abs())

    @property
    def shape(self) -> torch.Size:
        return self.lo.shape

    def __getitem__(self, idx) -> "Interval":  # type: ignore[override]
        return Interval(self.lo[idx], self.hi[idx])

    def contains(self, x: Tensor) -> Tensor:
        return (self.lo <= x) & (x <= self.hi)


def point(x: Tensor) -> Interval:
    return Interval(x, x)


def outward(lo: Tensor, hi: Tensor) -> Interval:
    """Widen by the round-off margin; NaN (undefined) becomes the whole line (`_down` and `_up`
    send NaN to -inf and +inf)."""
    return Interval(_down(lo), _up(hi))


def bounded_rows(a: Interval) -> Tensor:
    """(B, k) -> (B,) whether every entry of a row of intervals has finite ends."""
    return torch.isfinite(a.lo).all(-1) & torch.isfinite(a.hi).all(-1)


def inside_point(lo: Tensor, hi: Tensor) -> Tensor:
    """A finite point of each interval [lo, hi] (docs/theory.md 10.1): the midpoint (lo + hi) / 2
    of a bounded one; 0 on the whole line; lo + max(1, |lo|) on [lo, inf) and hi - max(1, |hi|)
    on (-inf, hi], so that points taken again beyond them double their distance from 0. Where
    that overflows, the midpoint of the interval cut at the largest double. Always in [lo, hi]."""
    big = torch.finfo(lo.dtype).max
    lo_inf, hi_inf = torch.isinf(lo), torch.isinf(hi)
    mid = 0.5 * (lo + hi)
    mid = torch.where(torch.isfinite(mid), mid, 0.5 * lo + 0.5 * hi)
    right = lo + torch.maximum(torch.ones_like(lo), lo.abs())   # [lo, inf)
    right = torch.where(torch.isfinite(right), right, 0.5 * lo + 0.5 * big)
    left = hi - torch.maximum(torch.ones_like(hi), hi.abs())    # (-inf, hi]
    left = torch.where(torch.isfinite(left), left, 0.5 * hi - 0.5 * big)
    mid = torch.where(lo_inf & hi_inf, torch.zeros_like(mid), mid)
    mid = torch.where(~lo_inf & hi_inf, right, mid)
    return torch.where(lo_inf & ~hi_inf, left, mid)


def whole(like: Tensor) -> Interval:
    return Interval(torch.full_like(like, -math.inf), torch.full_like(like, math.inf))


def _fail_where(mask: Tensor, r: Interval) -> Interval:
    """Replace entries where the rule does not apply by the whole real line."""
    if not bool(mask.any()):
        return r
    return Interval(torch.where(mask, -math.inf, r.lo), torch.where(mask, math.inf, r.hi))


# ----------------------------------------------------------------- elementary rules


def add(a: Interval, b: Interval) -> Interval:
    return outward(a.lo + b.lo, a.hi + b.hi)


def sub(a: Interval, b: Interval) -> Interval:
    return outward(a.lo - b.hi, a.hi - b.lo)


def neg(a: Interval) -> Interval:
    return Interval(-a.hi, -a.lo)


def scale(c: Tensor | float, a: Interval) -> Interval:
    """c * a for a point c (scalar or broadcastable tensor)."""
    c = torch.as_tensor(c, dtype=a.lo.dtype)
    p, q = c * a.lo, c * a.hi
    return outward(torch.minimum(p, q), torch.maximum(p, q))


def _products(a: Interval, b: Interval) -> tuple[Tensor, Tensor]:
    # 0 * inf is 0 in interval arithmetic: an infinite endpoint is never attained.
    ps = [a.lo * b.lo, a.lo * b.hi, a.hi * b.lo, a.hi * b.hi]
    ps = [torch.nan_to_num(p, nan=0.0, posinf=math.inf, neginf=-math.inf) for p in ps]
    lo = torch.minimum(torch.minimum(ps[0], ps[1]), torch.minimum(ps[2], ps[3]))
    hi = torch.maximum(torch.maximum(ps[0], ps[1]), torch.maximum(ps[2], ps[3]))
    return lo, hi


def mul(a: Interval, b: Interval) -> Interval:
    """All four endpoint products (the rule the paper's Func3 gets wrong)."""
    return outward(*_products(a, b))


def inv(a: Interval) -> Interval:
    """1 / a; the whole line when 0 is in a (division fails closed)."""
    bad = (a.lo <= 0) & (a.hi >= 0)
    r = outward(1.0 / a.hi, 1.0 / a.lo)
    return _fail_where(bad, r)


def div(a: Interval, b: Interval) -> Interval:
    """a / b; the whole line when 0 is in b, also for a = 0 (0/0 is undefined)."""
    bad = (b.lo <= 0) & (b.hi >= 0)
    return _fail_where(bad, mul(a, inv(b)))


def sq(a: Interval) -> Interval:
    lo2, hi2 = a.lo * a.lo, a.hi * a.hi
    straddle = (a.lo <= 0) & (a.hi >= 0)
    lo = torch.where(straddle, torch.zeros_like(lo2), torch.minimum(lo2, hi2))
    r = outward(lo, torch.maximum(lo2, hi2))
    return Interval(torch.clamp(r.lo, min=0.0), r.hi)


def powi(a: Interval, k: int) -> Interval:
    """a**k for an integer k (by range analysis: odd powers monotone, even powers via |a|)."""
    if k == 0:
        return point(torch.ones_like(a.lo))
    if k < 0:
        return inv(powi(a, -k))
    if k == 1:
        return a
    if k > 2**53:  # float(k) would differ from k (and its parity): no sound rule, fail closed
        return whole(a.lo)
    # Float exponents (exact up to 2^53): torch's power of a huge Python int overflows.
    if k % 2 == 1:
        return outward(a.lo ** float(k), a.hi ** float(k))
    m = sq(a)  # even power: (a^2)^(k/2), monotone on [0, inf)
    return Interval(torch.clamp(_down(m.lo ** float(k // 2)), min=0.0), _up(m.hi ** float(k // 2)))


def powc(a: Interval, c: float) -> Interval:
    """a**c for a constant c; a non-integer power needs a >= 0 (else the whole line)."""
    if float(c).is_integer():
        return powi(a, int(c))
    bad = a.lo < 0
    lo_c = torch.clamp(a.lo, min=0.0)
    p, q = lo_c**c, a.hi**c
    r = outward(torch.minimum(p, q), torch.maximum(p, q))
    if c < 0:
        bad = bad | (a.lo <= 0)
    return _fail_where(bad, r)


def pow_(a: Interval, b: Interval) -> Interval:
    """a**b with both uncertain: exp(b log a) for a > 0; the whole line unless a > 0
    (a negative base has real powers only at integer exponents: fail closed)."""
    return _fail_where(a.lo <= 0, exp(mul(b, log(a))))


def _monotone_inc(fn, a: Interval) -> Interval:
    return outward(fn(a.lo), fn(a.hi))


def exp(a: Interval) -> Interval:
    r = _monotone_inc(torch.exp, a)
    return Interval(torch.clamp(r.lo, min=0.0), r.hi)


def log(a: Interval) -> Interval:
    r = _monotone_inc(torch.log, a)
    return _fail_where(a.lo < 0, r)


def sqrt(a: Interval) -> Interval:
    r = _monotone_inc(torch.sqrt, a)
    return _fail_where(a.lo < 0, Interval(torch.clamp(r.lo, min=0.0), r.hi))


def tanh(a: Interval) -> Interval:
    r = _monotone_inc(torch.tanh, a)
    return Interval(torch.clamp(r.lo, min=-1.0), torch.clamp(r.hi, max=1.0))


def atan(a: Interval) -> Interval:
    return _monotone_inc(torch.atan, a)


# pi and pi/2 rounded up (math.pi is the float below pi): the ends of the ranges of asin, acos
# and atan2, which a clamp may not cut.
_PI_UP = math.nextafter(math.pi, math.inf)
_HALF_PI_UP = math.nextafter(0.5 * math.pi, math.inf)


def asin(a: Interval) -> Interval:
    """Increasing on [-1, 1], its range [-pi/2, pi/2]; the whole line unless a lies in [-1, 1]
    (undefined beyond: fails closed as sqrt and log do)."""
    r = _monotone_inc(torch.asin, a)
    r = Interval(torch.clamp(r.lo, min=-_HALF_PI_UP), torch.clamp(r.hi, max=_HALF_PI_UP))
    return _fail_where((a.lo < -1.0) | (a.hi > 1.0), r)


def acos(a: Interval) -> Interval:
    """Decreasing on [-1, 1], its range [0, pi]; the whole line unless a lies in [-1, 1]."""
    r = outward(torch.acos(a.hi), torch.acos(a.lo))
    r = Interval(torch.clamp(r.lo, min=0.0), torch.clamp(r.hi, max=_PI_UP))
    return _fail_where((a.lo < -1.0) | (a.hi > 1.0), r)


def atan2_cut(y: Interval, x: Interval) -> Tensor:
    """Where the box [x] x [y] meets atan2's cut {x <= 0, y = 0} (the origin included), across
    which atan2(y, x) jumps between -pi and pi."""
    return (x.lo <= 0) & (y.lo <= 0) & (y.hi >= 0)


def atan2(y: Interval, x: Interval) -> Interval:
    """atan2(y, x), the angle of the point (x, y) in (-pi, pi], over the box [x] x [y].

    Off the cut {x <= 0, y = 0} (`atan2_cut`), which holds the origin, the angle is continuous
    and its gradient (-y, x) / (x^2 + y^2) never vanishes, so its extrema over the box lie on the
    box's edges. Along an edge, a segment p + t d that does not meet the cut, the angle is
    continuous with d(angle)/dt = (p x d) / |p + t d|^2, of the one sign of the cross product
    p x d (0 on a ray from the origin): monotone, extremal at the edge's ends. So the min and max
    over the box are those over its four corners, evaluated in float64 and widened outward. An
    infinite end is the limit of finite ones: the corners' angles tend to torch's atan2 at the
    infinite corners (atan2(inf, inf) = pi/4 is the angle of (R, R) for every R), so the enclosure
    holds for unbounded boxes too.

    On a box meeting the cut, [-pi, pi] rounded up (the angle is defined but jumps there); on a
    box containing the origin, where atan2(0, 0) is undefined, the whole line (fails closed)."""
    corners = [torch.atan2(yv, xv) for yv in (y.lo, y.hi) for xv in (x.lo, x.hi)]
    lo = torch.minimum(torch.minimum(corners[0], corners[1]), torch.minimum(corners[2], corners[3]))
    hi = torch.maximum(torch.maximum(corners[0], corners[1]), torch.maximum(corners[2], corners[3]))
    r = outward(lo, hi)
    cut = atan2_cut(y, x)
    lo = torch.where(cut, -_PI_UP, torch.clamp(r.lo, min=-_PI_UP))
    hi = torch.where(cut, _PI_UP, torch.clamp(r.hi, max=_PI_UP))
    return _fail_where(cut & (x.hi >= 0), Interval(lo, hi))


def sinh(a: Interval) -> Interval:
    return _monotone_inc(torch.sinh, a)


def cosh(a: Interval) -> Interval:
    # cosh is even and increasing in |a|.
    lo_abs = torch.where((a.lo <= 0) & (a.hi >= 0), torch.zeros_like(a.lo), torch.minimum(a.lo.abs(), a.hi.abs()))
    r = outward(torch.cosh(lo_abs), torch.cosh(a.mag))
    return Interval(torch.clamp(r.lo, min=1.0), r.hi)


def fabs(a: Interval) -> Interval:
    straddle = (a.lo <= 0) & (a.hi >= 0)
    lo = torch.where(straddle, torch.zeros_like(a.lo), torch.minimum(a.lo.abs(), a.hi.abs()))
    return Interval(lo, a.mag)


def sign(a: Interval) -> Interval:
    return Interval(torch.sign(a.lo), torch.sign(a.hi))


# Argument range analysis for the periodic functions. `_hits(a, phase)` is True
# where some phase + 2k*pi lies in [lo, hi]; the test is widened by a tolerance,
# so an extremum is assumed reached when in doubt (sound, possibly loose).
_TWO_PI = 2.0 * math.pi
_BIG_ARG = 1e8  # beyond this, argument reduction in float64 is untrustworthy: return [-1, 1]


def _hits(a: Interval, phase: float) -> Tensor:
    k = torch.ceil((a.lo - phase) / _TWO_PI - 1e-9)
    tol = 1e-12 * (1.0 + a.hi.abs())
    return phase + _TWO_PI * k <= a.hi + tol


def _periodic(fn, a: Interval, max_phase: float, min_phase: float) -> Interval:
    lo_v, hi_v = fn(a.lo), fn(a.hi)
    r = outward(torch.minimum(lo_v, hi_v), torch.maximum(lo_v, hi_v))
    wide = ((a.hi - a.lo) >= _TWO_PI) | (a.mag > _BIG_ARG) | torch.isinf(a.lo) | torch.isinf(a.hi)
    hi = torch.where(wide | _hits(a, max_phase), torch.ones_like(r.hi), torch.clamp(r.hi, max=1.0))
    lo = torch.where(wide | _hits(a, min_phase), -torch.ones_like(r.lo), torch.clamp(r.lo, min=-1.0))
    return Interval(lo, hi)


def sin(a: Interval) -> Interval:
    return _periodic(torch.sin, a, 0.5 * math.pi, 1.5 * math.pi)


def cos(a: Interval) -> Interval:
    return _periodic(torch.cos, a, 0.0, math.pi)


def tan(a: Interval) -> Interval:
    """Monotone between poles; the whole line if [lo, hi] may contain a pole pi/2 + k pi."""
    k = torch.ceil((a.lo - 0.5 * math.pi) / math.pi - 1e-9)
    pole = 0.5 * math.pi + math.pi * k <= a.hi + 1e-12 * (1.0 + a.hi.abs())
    bad = pole | ((a.hi - a.lo) >= math.pi) | (a.mag > _BIG_ARG) | torch.isinf(a.lo) | torch.isinf(a.hi)
    return _fail_where(bad, _monotone_inc(torch.tan, a))


# ----------------------------------------------------------------- matrix products


def matmul_point(W: Tensor, Q: Interval) -> Interval:
    """Func1: bounds of W Q for a point matrix W and an interval matrix Q.

    L' = W+ L + W- U, U' = W+ U + W- L, plus the dot-product round-off bound.
    W broadcasts against Q's batch dimensions.
    """
    Wp, Wm = W.clamp(min=0.0), W.clamp(max=0.0)
    lo = _nan_matmul(Wp, Q.lo) + _nan_matmul(Wm, Q.hi)
    hi = _nan_matmul(Wp, Q.hi) + _nan_matmul(Wm, Q.lo)
    err = gamma(W.shape[-1]) * _nan_matmul(W.abs(), Q.mag)
    return outward(lo - err, hi + err)


def matmul_point_right(Q: Interval, W: Tensor) -> Interval:
    """Q W for an interval matrix Q and a point matrix W (Func1 transposed)."""
    r = matmul_point(W.transpose(-1, -2), Interval(Q.lo.transpose(-1, -2), Q.hi.transpose(-1, -2)))
    return Interval(r.lo.transpose(-1, -2), r.hi.transpose(-1, -2))


def slope_diag(a: Tensor | float, b: Tensor | float, P: Interval) -> Interval:
    """Func2: bounds of J P with J = diag(j), a <= j_i <= b, 0 < a (a, b scalars or per-row).

    The paper's three sign cases: [aL, bU] if L >= 0, [bL, bU] if L <= 0 <= U, [bL, aU] if U <= 0.
    """
    a = torch.as_tensor(a, dtype=P.lo.dtype)
    b = torch.as_tensor(b, dtype=P.lo.dtype)
    if a.dim() > 0:
        a, b = a.unsqueeze(-1), b.unsqueeze(-1)
    L, U = P.lo, P.hi
    lo = torch.where(L >= 0, a * L, b * L)
    hi = torch.where(U <= 0, a * U, b * U)
    return outward(lo, hi)


def matmul(A: Interval, B: Interval) -> Interval:
    """Func3, corrected: bounds of A B for interval matrices; each term takes all four
    endpoint products, and the bounds of entry (i, j) are the sums over k."""
    a = Interval(A.lo.unsqueeze(-1), A.hi.unsqueeze(-1))  # (..., n, k, 1)
    b = Interval(B.lo.unsqueeze(-3), B.hi.unsqueeze(-3))  # (..., 1, k, p)
    lo, hi = _products(a, b)
    k = A.lo.shape[-1]
    err = gamma(k) * (a.mag * b.mag).sum(-2)
    return outward(lo.sum(-2) - err, hi.sum(-2) + err)


def sym(A: Interval) -> Interval:
    """Bounds of A + A^T."""
    return add(A, Interval(A.lo.transpose(-1, -2), A.hi.transpose(-1, -2)))
