"""The certified tube under a bounded disturbance (docs/theory.md, section 9.3).

For xdot = F(x) + E w, |w|_2 <= w_bar, and a constant metric M with Q < 0 on X, along any
trajectory whose segment to x* stays in X (it does in the region's ellipsoid, which is convex and
inside X), V(x) = |x - x*|_M obeys

    dV/dt <= -rho V + |F(x*)|_M + |E w|_M <= -rho V + rho r_p + sigma w_bar,

sigma = sqrt(lambda_max(E' M E)) and r_p = |F(x*)|_M / rho over the parameter box (the region's
`equilibrium_radius_M`). So the ellipsoid {V <= sqrt(c)} stays invariant while
r_p + sigma w_bar / rho <= sqrt(c), i.e. w_bar <= w_max = (sqrt(c) - r_p) rho / sigma, and every
trajectory from it ends in the tube {V <= r_p + sigma w_bar / rho}. The input bounds hold on the
ellipsoid already (its level is the input-admissible one), so they hold along the way.
"""

from __future__ import annotations

import math

import torch

from ccmcert.arith import interval as iv
from ccmcert.arith._rounding import UNIT, gamma

DTYPE = torch.float64
Tensor = torch.Tensor

GROW, SHRINK = ("gain", "tube_radius_M"), ("w_max",)  # bounds a file may only claim above; sizes only below


def disturbance_gain(M: Tensor, E: iv.Interval) -> float:
    """An upper bound of sqrt(lambda_max(E' M E)) = max |E w|_M over |w|_2 <= 1 and every E in the
    enclosure `E` of the file's matrix (ccmcert.system.stated): the enclosure S of E' M E,
    lambda_max(mid S) from eigvalsh with its error, plus the radius's row sums."""
    S = iv.matmul(iv.Interval(E.lo.T, E.hi.T), iv.matmul_point(M, E))
    mid = 0.5 * (S.mid + S.mid.T)
    q = mid.shape[0]
    lam = float(torch.linalg.eigvalsh(mid)[-1])
    slack = 16 * q * UNIT * float(mid.norm()) + float(S.rad.sum(-1).max()) + float((S.mid - mid).abs().sum(-1).max())
    top = (max(lam, 0.0) + slack) * (1.0 + gamma(q + 2))
    # (1 + 4u): the square root's rounding
    return math.sqrt(top) * (1.0 + 4 * UNIT) if math.isfinite(top) else math.inf


def tube(level: float, r_p: float, rho: float, M: Tensor, E: iv.Interval, w_bar: float) -> dict:
    """The tube and the largest disturbance the region tolerates (module docstring)."""
    sigma = disturbance_gain(M, E)
    radius = (r_p + sigma * w_bar / rho) * (1.0 + 8 * UNIT) if sigma * w_bar > 0 else r_p
    room = math.sqrt(level) * (1.0 - 4 * UNIT) - r_p
    if not room > 0:
        w_max = 0.0
    elif sigma == 0:
        w_max = math.inf
    else:
        w_max = room * rho / sigma * (1.0 - 8 * UNIT)
    return {"bound": float(w_bar), "gain": sigma, "tube_radius_M": radius, "w_max": w_max,
            "fits": bool(w_bar <= w_max)}


def shaded(t: dict, shade: float) -> dict:
    """The tube as a file records it: bounds up and sizes down by `shade`."""
    out = dict(t)
    for k in GROW:
        out[k] = t[k] * (1.0 + shade)
    for k in SHRINK:
        out[k] = t[k] * (1.0 - shade)
    out["fits"] = bool(out["bound"] <= out["w_max"])
    return out
