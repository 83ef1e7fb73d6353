"""x* as an equilibrium: a sound bound of the residual |f(x*) + g u|_2 and the one rule that
the system file, training, verification and simulation apply to it (docs/theory.md, section 6).

Contraction at rate rho on X in a metric with m- I <= M(x) <= m+ I, for a closed loop F with
|F(x*)|_2 <= r, gives: the trajectory from x* stays within

    offset = sqrt(m+ / m-) r / rho

of x*, and every trajectory of a certified region converges at rate rho to the unique
equilibrium x_e of the closed loop in it, with |x_e - x*| <= offset. ccmcert therefore asks two
things of x*: the residual must be negligible in absolute terms (r <= EQUILIBRIUM_TOL, a sound
upper bound by interval arithmetic, never a float evaluation that may have cancelled), and the
certificate states the offset that the remaining r gives instead of claiming x* exactly.
"""

from __future__ import annotations

import math

import torch

from ccmcert.arith import interval as iv
from ccmcert.arith._rounding import TINY, gamma
from ccmcert.arith.interval import Interval

Tensor = torch.Tensor

EQUILIBRIUM_TOL = 1e-6  # the largest |f(x*) + g u(x*)|_2 (sound bound) taken as an equilibrium


def residual_enclosure(f_star: Interval, g: Tensor | Interval, u: Interval) -> Interval:
    """An enclosure of f(x*) + g u for every f(x*) in `f_star` (n,), g in `g` (n, m; a matrix or
    an enclosure) and u in `u` (m,), by outward-rounded interval arithmetic."""
    uc = Interval(u.lo.unsqueeze(-1), u.hi.unsqueeze(-1))
    gu = iv.matmul(g, uc) if isinstance(g, Interval) else iv.matmul_point(g, uc)
    return iv.add(f_star, Interval(gu.lo[..., 0], gu.hi[..., 0]))


def metric_norm_bound(r: Interval, M: Tensor) -> float:
    """An upper bound of |v|_M = sqrt(v' M v) over v in the enclosure r (n,), M SPD (n, n)."""
    return float(metric_norm_bounds(Interval(r.lo[None], r.hi[None]), M)[0])


def metric_norm_bounds(r: Interval, M: Tensor) -> Tensor:
    """Upper bounds of |v|_M over v in each row of the enclosures r (B, n) (B,): inf where a
    row is not finite."""
    v = Interval(r.lo.unsqueeze(-1), r.hi.unsqueeze(-1))
    Mv = iv.matmul_point(M, v)  # (B, n, 1)
    vMv = iv.mul(Interval(r.lo, r.hi), Interval(Mv.lo[..., 0], Mv.hi[..., 0]))
    total = vMv.hi.sum(-1) + gamma(r.lo.shape[-1] + 1) * vMv.hi.abs().sum(-1) + TINY
    out = total.clamp(min=0.0).sqrt() * (1.0 + 2 * gamma(1))
    return torch.where(torch.isfinite(total), out, torch.full_like(out, math.inf))


def residual_bound(f_star: Interval, g: Tensor | Interval, u: Interval) -> float:
    """An upper bound of |f(x*) + g u|_2 for every f(x*) in `f_star` (n,), g in `g` (n, m; a
    matrix or an enclosure) and u in `u` (m,), by outward-rounded interval arithmetic (the float
    value of f(x*) + g u may have cancelled)."""
    r = residual_enclosure(f_star, g, u)
    mag = r.mag
    if not bool(torch.isfinite(mag).all()):
        return math.inf
    n = mag.numel()
    return float(mag.square().sum().sqrt()) * (1.0 + 2.0 * gamma(n + 2)) + TINY


def negligible(r: float) -> bool:
    return r <= EQUILIBRIUM_TOL


def offset_bound(r: float, m_lower: float, m_upper: float, rho: float) -> float:
    """sqrt(m+/m-) r / rho, rounded up: how far from x* the closed loop's equilibrium may lie."""
    if not (m_lower > 0 and math.isfinite(m_upper) and math.isfinite(r)):
        return math.inf
    return math.sqrt(m_upper / m_lower) * r / rho * (1.0 + 8.0 * gamma(1)) + TINY


def not_an_equilibrium(r: float, scale: float, what: str) -> str:
    """The reason given when r is not negligible; `scale` is |f(x*)| (to say when float64
    itself cannot resolve the equilibrium at that magnitude)."""
    msg = (f"{what} may be as large as {r:.3g} (a sound bound by interval arithmetic), over the "
           f"tolerance {EQUILIBRIUM_TOL:g}")
    if scale * 2.0**-45 > EQUILIBRIUM_TOL and r < scale * 2.0**-40:  # r is round-off at that scale
        msg += (f"; the terms of f at x* are as large as {scale:.3g}, where float64 cannot resolve an "
                "equilibrium: write the model so that the terms that cancel at x* are exact "
                "(for example subtract the constant part of f)")
    return msg
