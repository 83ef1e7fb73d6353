"""The certified region of attraction (docs/theory.md, section 6).

With Q < 0 on the box X, m- I <= M(x) <= m+ I on X and a closed-loop residual |F(x*)| <= r
(ccmcert.system.equilibrium), every trajectory from

- the ball |x - x*| <= R, R = sqrt(m-/m+) (dist(x*, boundary X) - offset), offset = sqrt(m+/m-) r / rho,
- and, for a constant metric, the ellipsoid (x - x*)' M (x - x*) <= c inside X, with
  sqrt(c) >= sqrt(lambda_max(M)) r / rho (so that it is forward invariant),

stays in X and converges at rate rho to the equilibrium x_e of the closed loop, |x_e - x*| <= offset:

    |x(t) - x*| <= sqrt(m+/m-) exp(-rho t) |x(0) - x*| + offset.

With actuator limits U (the system's input_bounds) the region must also keep u(x) in U along
every trajectory from it, so that a saturating actuator behaves exactly like the model
(section 6.2): the ellipsoid's level is lowered to the largest level on which u(x) in U is
proven (ccmcert.region.limits), and the ball's radius so that its envelope ball, of radius
sqrt(m+/m-) R + offset, which holds every trajectory from it, has u(x) in U.

Every number is a sound bound: eigenvalues with the solver's error, the diagonal of M^-1 from a
residual bound of a computed inverse, distances rounded down.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ccmcert.system import equilibrium
from ccmcert.arith import interval as iv
from ccmcert.arith._rounding import UNIT, gamma
from ccmcert.errors import shown
from ccmcert.region.limits import input_cap, input_level
from ccmcert.model.loop import ClosedLoop
from ccmcert.region.tube import GROW, SHRINK, shaded, tube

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


def _bounding_box(M: Tensor, c: float, x_star: Tensor, domain: Tensor) -> Tensor:
    """A box (n, 2) holding the ellipsoid (x - x*)' M (x - x*) <= c, cut to the domain."""
    half = (c * inverse_diagonal_upper(M)).sqrt() * (1.0 + 4 * UNIT)
    return torch.stack([torch.maximum(x_star - half, domain[:, 0]), torch.minimum(x_star + half, domain[:, 1])], -1)


def _domain_level(M: Tensor, dist: Tensor) -> float:
    """The largest level c with the ellipsoid inside the box (distances `dist` from x*): the
    bounded coordinates decide it, and only a box unbounded in every coordinate allows inf."""
    finite = torch.isfinite(dist)
    if not bool(finite.any()):
        return math.inf
    return float((dist[finite].square() / inverse_diagonal_upper(M)[finite]).min()) * (1.0 - 8 * UNIT)


def _ellipsoid(loop: ClosedLoop, M: Tensor, domain: Tensor, x_star: Tensor, dist: Tensor, r_m: float) -> dict | None:
    """The largest M-ellipsoid about x* inside the box on which u(x) lies in U, if it is large
    enough to be invariant: sqrt(level) >= r_m, the M-radius |F(x*)|_M / rho that holds the
    closed loop's equilibrium (which the ellipsoid then contains)."""
    c_domain = _domain_level(M, dist)
    c, search = c_domain, None
    U = loop.plant.input_bounds
    if U is not None:
        ctrl = loop.controller
        c_max = c_domain if math.isfinite(c_domain) else input_cap(M, ctrl.K, ctrl.u_star, U)  # docs/theory.md 10.5
        found = input_level(ctrl, M, x_star, _bounding_box(M, c_max, x_star, domain), U, c_max)
        c, search = found.level, {"boxes": found.boxes, "closed": found.closed, "estimate": found.estimate}
    needed = r_m ** 2 * (1.0 + 8 * UNIT)
    if not (c > 0 and c >= needed):
        return None
    semi = (c / torch.linalg.eigvalsh(M)).sqrt().tolist() if math.isfinite(c) else None
    out = {"M": M.tolist(), "level": c, "semi_axes": semi, "level_domain": c_domain}
    if search is not None:
        out["input_search"] = search
    return out


def _input_radius(loop: ClosedLoop, domain: Tensor, x_star: Tensor, envelope: float) -> float:
    """The largest radius up to `envelope` of a ball about x* on which u(x) in U is proven."""
    U = loop.plant.input_bounds
    if U is None or not math.isfinite(envelope) or not envelope > 0:
        return envelope if U is None else 0.0
    n = x_star.shape[0]
    box = torch.stack([torch.maximum(x_star - envelope, domain[:, 0]), torch.minimum(x_star + envelope, domain[:, 1])], -1)
    found = input_level(loop.controller, torch.eye(n, dtype=DTYPE), x_star, box, U, envelope**2)
    return math.sqrt(found.level) * (1.0 - 4 * UNIT)


def region_of_attraction(loop: ClosedLoop, domain: Tensor, x_star: Tensor, residual: float) -> dict | None:
    """The certified region (module docstring) for a closed loop certified on `domain`, whose
    residual at x* is at most `residual`; None if the equilibrium offset leaves no region."""
    with torch.no_grad():
        m_lo, m_hi = loop.metric.eig_bounds(domain, loop.plant)
    if not (m_lo > 0 and math.isfinite(m_hi)):
        return None
    offset = equilibrium.offset_bound(residual, m_lo, m_hi, loop.rho)
    M = loop.metric.fixed()
    # r_p: the M-distance from x* within which the closed loop's equilibrium lies, for every
    # parameter value (docs/theory.md 6.1): |F(x*)|_M / rho, bounded over the parameter box
    r_m = math.inf if M is None else equilibrium.metric_norm_bound(loop.residual_vector(), M.detach()) / loop.rho
    r_m = min(r_m * (1.0 + 4 * UNIT), math.sqrt(m_hi) * residual / loop.rho * (1.0 + 8 * UNIT))
    if M is not None and math.isfinite(r_m):
        offset = min(offset, r_m / math.sqrt(m_lo) * (1.0 + 4 * UNIT))
    dist = _distances(domain, x_star)
    d_min = float(dist.min())
    kappa = math.sqrt(m_hi / m_lo) * (1.0 + 4 * UNIT)
    envelope = _input_radius(loop, domain, x_star, d_min)
    radius = (envelope - offset) / kappa * (1.0 - 8 * UNIT) if math.isfinite(envelope) else math.inf
    U = loop.plant.input_bounds
    out = {"m_lower": m_lo, "m_upper": m_hi, "overshoot": kappa, "rate": loop.rho,
           "ball_radius": radius, "x_star": x_star.tolist(),
           "equilibrium_residual": residual, "equilibrium_offset": offset, "equilibrium_radius_M": r_m,
           "input_bounds": None if U is None else U.tolist(), "envelope_radius": envelope}
    if M is not None:  # a metric that does not depend on x: its sub-level ellipsoids
        ell = _ellipsoid(loop, M.detach(), domain, x_star, dist, r_m)
        if ell is not None:
            out["ellipsoid"] = ell
    dist_spec = loop.plant.spec.disturbance
    if dist_spec is not None and "ellipsoid" in out:
        lo, hi = dist_spec["enclosure"]
        E = iv.Interval(torch.tensor(lo, dtype=DTYPE), torch.tensor(hi, dtype=DTYPE))
        out["disturbance"] = tube(out["ellipsoid"]["level"], r_m, loop.rho, M.detach(), E, dist_spec["bound"])
    if not radius > 0:
        if "ellipsoid" not in out:
            return None
        out["ball_radius"] = 0.0
    return out


@dataclass(frozen=True)
class Region:
    """A certified region of attraction as a set: the ball |x - x*| <= ball_radius united with,
    for a constant metric, the ellipsoid (x - x*)' matrix (x - x*) <= level (module docstring)."""

    center: Tensor                 # x* (n,)
    ball_radius: float
    matrix: Tensor | None = None   # M (n, n) of the ellipsoid, or None
    level: float | None = None

    @staticmethod
    def of(roa: dict) -> "Region":
        ell = roa.get("ellipsoid")
        M = None if ell is None else torch.tensor(ell["M"], dtype=DTYPE)
        return Region(torch.tensor(roa["x_star"], dtype=DTYPE), float(roa["ball_radius"]), M,
                      None if ell is None else float(ell["level"]))

    def contains(self, x: Tensor) -> Tensor:
        """(B, n) float64 -> (B,) bool."""
        d = x.to(DTYPE) - self.center
        inside = d.norm(dim=-1) <= self.ball_radius
        if self.matrix is not None:
            inside = inside | (torch.einsum("bi,ij,bj->b", d, self.matrix, d) <= self.level)
        return inside

    @property
    def ball_volume(self) -> float:
        n = self.center.shape[0]
        return unit_ball_volume(n) * self.ball_radius ** n

    @property
    def ellipsoid_volume(self) -> float:
        if self.matrix is None:
            return 0.0
        n = self.center.shape[0]
        if not math.isfinite(self.level):
            return math.inf
        return unit_ball_volume(n) * self.level ** (n / 2) / math.sqrt(float(torch.linalg.det(self.matrix)))

    @property
    def volume(self) -> float:
        """The larger of the ball's and the ellipsoid's volumes (a lower bound of the union's)."""
        return max(self.ball_volume, self.ellipsoid_volume)


def unit_ball_volume(n: int) -> float:
    return math.pi ** (n / 2) / math.gamma(n / 2 + 1)


# ------------------------------------------------------- the recorded claim against the recomputed one

SIZES = ("ball_radius", "envelope_radius", "m_lower")         # the file may only claim less
BOUNDS = ("overshoot", "m_upper", "equilibrium_residual", "equilibrium_offset", "equilibrium_radius_M")  # ... may only claim more
SHADE = 1e-9    # train records sizes this much smaller and bounds this much larger than computed
ACCEPT = 1e-6   # verify accepts a recorded size within this below the recomputed one (bounds: above)


def conservative(roa: dict | None) -> dict | None:
    """The region as a file records it: sizes shaded down and bounds up by SHADE, so that a
    recomputation on another machine (a few ulps apart) still finds the file on the safe side."""
    if roa is None:
        return None
    out = dict(roa)
    for k in SIZES:
        out[k] = roa[k] * (1.0 - SHADE)
    for k in BOUNDS:
        out[k] = roa[k] * (1.0 + SHADE)
    if roa.get("ellipsoid") is not None:
        ell = dict(roa["ellipsoid"])
        ell["level"] = ell["level"] * (1.0 - SHADE)
        ell["level_domain"] = ell["level_domain"] * (1.0 - SHADE)
        if ell.get("semi_axes") is not None:
            ell["semi_axes"] = [a * (1.0 - SHADE) for a in ell["semi_axes"]]
        out["ellipsoid"] = ell
    if roa.get("disturbance") is not None:
        out["disturbance"] = shaded(roa["disturbance"], SHADE)
    return out


def _number(rec) -> float | None:
    """A recorded value as a float, None where it is not a number (bool, str, NaN, an int beyond float)."""
    if not isinstance(rec, (int, float)) or isinstance(rec, bool):
        return None
    try:
        v = float(rec)
    except OverflowError:
        return None
    return None if math.isnan(v) else v


def _size_ok(new: float, rec) -> bool:
    rec = _number(rec)
    if rec is None:
        return False
    if math.isinf(new):
        return rec == new or (0 <= rec < math.inf and new > 0)
    return new * (1.0 - ACCEPT) - 1e-300 <= rec <= new


def _bound_ok(new: float, rec) -> bool:
    rec = _number(rec)
    if rec is None:
        return False
    return new <= rec <= new * (1.0 + ACCEPT) + 1e-300


def disagreements(new: dict, rec: dict | None, rho: float) -> list[str]:
    """The fields of a recorded region `rec` that do not follow from the recomputed `new`:
    sizes above it (or more than ACCEPT below), bounds below it, another rate, centre, limits,
    metric or ellipsoid."""
    if not isinstance(rec, dict):
        return ["roa (missing)"]
    bad = _unknown_fields(new, rec, "")
    bad += [k for k in SIZES if not _size_ok(new[k], rec.get(k))]
    bad += [k for k in BOUNDS if not _bound_ok(new[k], rec.get(k))]
    if rec.get("rate") != rho:
        bad.append("rate")
    for k in ("x_star", "input_bounds"):
        if rec.get(k) != new.get(k):
            bad.append(k)
    ell, rec_ell = new.get("ellipsoid"), rec.get("ellipsoid")
    if (ell is None) != (rec_ell is None) or (rec_ell is not None and not isinstance(rec_ell, dict)):
        return bad + ["ellipsoid"]
    if ell is not None:
        bad += _unknown_fields(ell, rec_ell, "ellipsoid.")
        for k in ("level", "level_domain"):
            if not _size_ok(ell[k], rec_ell.get(k)):
                bad.append(f"ellipsoid.{k}")
        if not _sizes_ok(ell.get("semi_axes"), rec_ell.get("semi_axes")):
            bad.append("ellipsoid.semi_axes")
        if not _same_matrix(ell["M"], rec_ell.get("M")):
            bad.append("ellipsoid.M")
    return bad + _tube_disagreements(new.get("disturbance"), rec.get("disturbance"))


def _unknown_fields(new: dict, rec: dict, prefix: str) -> list[str]:
    """The recorded fields the recomputation does not have: nothing checks them, so they are refused."""
    return [f"{prefix}{shown(k)} (unknown field)" for k in rec if k not in new]


def _tube_disagreements(new: dict | None, rec) -> list[str]:
    """The recorded disturbance tube against the recomputed one (ccmcert.region.tube)."""
    if new is None or rec is None:
        return [] if new is None and rec is None else ["disturbance"]
    if not isinstance(rec, dict):
        return ["disturbance"]
    bad = _unknown_fields(new, rec, "disturbance.")
    bad += [f"disturbance.{k}" for k in GROW if not _bound_ok(new[k], rec.get(k))]
    bad += [f"disturbance.{k}" for k in SHRINK if not _size_ok(new[k], rec.get(k))]
    if rec.get("bound") != new["bound"]:
        bad.append("disturbance.bound")
    if rec.get("fits") is not False and not (rec.get("fits") is True and new["fits"]):
        bad.append("disturbance.fits")
    return bad


def _sizes_ok(new, rec) -> bool:
    if new is None or rec is None:
        return new is None and rec is None
    return isinstance(rec, list) and len(rec) == len(new) and all(_size_ok(a, b) for a, b in zip(new, rec))


def _same_matrix(a, b) -> bool:
    try:
        A, B = torch.tensor(a, dtype=DTYPE), torch.tensor(b, dtype=DTYPE)
    except (TypeError, ValueError, RuntimeError):
        return False
    if A.shape != B.shape or not bool(torch.isfinite(B).all()):
        return False
    return float((A - B).norm()) <= 1e-12 * float(A.norm())


def in_region(roa: dict, x: Tensor) -> Tensor:
    """Whether points (B, n) lie in the certified region (ellipsoid if any, else ball)."""
    return Region.of(roa).contains(x)
