"""The certified region of attraction (docs/theory.md, section 6).

With Q < 0 on the box X, m- I <= M(x) <= m+ I on X and a closed-loop residual |F(x*)| <= r
(ccmcert.equilibrium), every trajectory from

- the ball |x - x*| <= R, R = sqrt(m-/m+) (dist(x*, boundary X) - offset), offset = sqrt(m+/m-) r / rho,
- and, for a constant metric, the ellipsoid (x - x*)' M (x - x*) <= c inside X, with
  sqrt(c) >= sqrt(lambda_max(M)) r / rho (so that it is forward invariant),

stays in X and converges at rate rho to the equilibrium x_e of the closed loop, |x_e - x*| <= offset:

    |x(t) - x*| <= sqrt(m+/m-) exp(-rho t) |x(0) - x*| + offset.

Every number is a sound bound: eigenvalues with the solver's error, the diagonal of M^-1 from a
residual bound of a computed inverse, distances rounded down.
"""

from __future__ import annotations

import math

import torch

from . import equilibrium
from . import interval as iv
from ._rounding import UNIT, eig_slack, gamma
from .loop import ClosedLoop

DTYPE = torch.float64
Tensor = torch.Tensor


def inverse_diagonal_upper(M: Tensor) -> Tensor:
    """Upper bounds of the diagonal of M^-1 for an SPD matrix M (n, n): with X a computed
    inverse and E = I - M X (enclosed by interval arithmetic), |E|_inf = e < 1 gives
    M^-1 = X (I - E)^-1 and |M^-1 - X|_inf <= |X|_inf e / (1 - e). Infinite where e >= 1."""
    n = M.shape[0]
    X = torch.linalg.inv(M)
    X = 0.5 * (X + X.T)
    MX = iv.matmul_point(M, iv.point(X))
    E = iv.sub(iv.point(torch.eye(n, dtype=DTYPE)), MX)
    e = float(E.mag.sum(-1).max()) * (1.0 + gamma(n))
    if not e < 1.0:
        return torch.full((n,), math.inf, dtype=DTYPE)
    x_norm = float(X.abs().sum(-1).max()) * (1.0 + gamma(n))
    err = x_norm * e / (1.0 - e) * (1.0 + 4 * UNIT)
    return (X.diagonal() + err) * (1.0 + 2 * UNIT)


def _distances(domain: Tensor, x_star: Tensor) -> Tensor:
    """min(x* - lo, hi - x*) per coordinate, rounded down."""
    return torch.minimum(x_star - domain[:, 0], domain[:, 1] - x_star) * (1.0 - 2 * UNIT)


def _ellipsoid(M: Tensor, dist: Tensor, r: float, rho: float) -> dict | None:
    """The largest M-ellipsoid about x* inside the box, if it is large enough to be invariant."""
    if not bool(torch.isfinite(dist).all()):
        return {"M": M.tolist(), "level": math.inf, "semi_axes": None}
    c = float((dist.square() / inverse_diagonal_upper(M)).min()) * (1.0 - 8 * UNIT)
    lam_max = float(torch.linalg.eigvalsh(M)[-1] + eig_slack(M))
    needed = (math.sqrt(lam_max) * r / rho) ** 2 * (1.0 + 8 * UNIT)
    if not (c > 0 and c >= needed):
        return None
    return {"M": M.tolist(), "level": c, "semi_axes": (c / torch.linalg.eigvalsh(M)).sqrt().tolist()}


def region_of_attraction(loop: ClosedLoop, domain: Tensor, x_star: Tensor, residual: float) -> dict | None:
    """The certified region (module docstring) for a closed loop certified on `domain`, whose
    residual at x* is at most `residual`; None if the equilibrium offset leaves no region."""
    with torch.no_grad():
        m_lo, m_hi = loop.metric.eig_bounds(domain, loop.plant)
    if not (m_lo > 0 and math.isfinite(m_hi)):
        return None
    offset = equilibrium.offset_bound(residual, m_lo, m_hi, loop.rho)
    dist = _distances(domain, x_star)
    d_min = float(dist.min())
    kappa = math.sqrt(m_hi / m_lo) * (1.0 + 4 * UNIT)
    radius = (d_min - offset) / kappa * (1.0 - 8 * UNIT) if math.isfinite(d_min) else math.inf
    out = {"m_lower": m_lo, "m_upper": m_hi, "overshoot": kappa, "rate": loop.rho,
           "ball_radius": radius, "x_star": x_star.tolist(),
           "equilibrium_residual": residual, "equilibrium_offset": offset}
    M = loop.metric.fixed()
    if M is not None:  # a metric that does not depend on x: its sub-level ellipsoids
        ell = _ellipsoid(M.detach(), dist, residual, loop.rho)
        if ell is not None:
            out["ellipsoid"] = ell
    if not radius > 0:
        if "ellipsoid" not in out:
            return None
        out["ball_radius"] = 0.0
    return out


def in_region(roa: dict, x: Tensor) -> Tensor:
    """Whether points (B, n) lie in the certified region (ellipsoid if any, else ball)."""
    xs = torch.tensor(roa["x_star"], dtype=DTYPE)
    d = x - xs
    inside = d.norm(dim=-1) <= roa["ball_radius"]
    ell = roa.get("ellipsoid")
    if ell is not None:
        M = torch.tensor(ell["M"], dtype=DTYPE)
        inside = inside | (torch.einsum("bi,ij,bj->b", d, M, d) <= ell["level"])
    return inside

