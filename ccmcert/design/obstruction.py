"""What no controller can do with a constant metric (docs/theory.md, section 8.3).

For a constant g and a constant metric M > 0, W = M^-1, any C^1 controller u(x) gives the
closed-loop Jacobian A(x) + g K(x), and the contraction condition at x is

    Q(x) = Sym[M (A + g K)] + 2 rho M < 0   <=>   Sym[(A + g K) W] + 2 rho W < 0.

With the columns of V spanning Ker(g^T) (V^T g = 0), the congruence by V removes the controller:

    L_x(W) = V^T (A(x) W + W A(x)^T + 2 rho W) V < 0                         (CF)

is necessary, whatever K(x) is: a network, a linear gain, anything. So if no W satisfies (CF)
at finitely many states x_i of X, no constant-metric certificate at rate rho exists on X, and
training one is hopeless: the region needs a smaller box, a lower rate or a metric that varies
with the state. The proof is a dual certificate, checked here in float64 with outward margins:
matrices Z_i >= 0 with G = sum_i L_i*(Z_i) (L_i*(Z) = A_i^T S + S A_i + 2 rho S, S = V Z V^T)
such that <G, W> > 0 for every W > 0 of condition number below kappa, while (CF) at every x_i
gives <G, W> = sum_i <Z_i, L_i(W)> < 0. With V a set of unit vectors (the unactuated
states: g has zero rows there), G is zero on the actuated block, and with G_uu >= c I, c > 0,
and W_au = W_aa^1/2 C W_uu^1/2 (|C|_2 <= 1 for W > 0), T = tr W_uu >= r lambda_min(W):

    <G, W> = <G_uu, W_uu> + 2 <G_au, W_au> >= c T - 2 |G_au|_F sqrt(lambda_max(W) T) > 0

for cond(W) < kappa = r c^2 / (4 |G_au|_F^2) (`condition_bound`). The SDP that finds the Z_i
is solved by cvxpy + Clarabel; the check does not trust it (`_checked`): df/dx at the x_i is
the plant's outward-rounded enclosure on point boxes, G's rounding is bounded, and the
eigenvalue solvers get explicit margins.

The states x_i are the grid of `synthesis.grid_points` inside the domain (the nominal
parameters: the certificate must hold there too). A proof covers only metrics of cond(M) below
kappa; it counts as `proved` from KAPPA_MIN on, and every message names its kappa. Applies
where g is constant and Ker(g^T) is spanned by unit vectors (`spec.kernel` exact); elsewhere,
or for grids past MAX_STATES, the answer is None.

Library rules: nothing here prints; the result is a frozen dataclass; only bad input raises.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import torch

from ccmcert.errors import ConfigError, one_line
from ccmcert.arith.interval import Interval
from ccmcert.model.spec import scaled_domain
from ccmcert.design.synthesis import cvxpy_module, grid_points, jacobian_dependencies, solve_sdp

MAX_STATES = 1000      # grid states past which the SDP (seconds per hundred states) is not worth a run's start
EPS = float(np.finfo(np.float64).eps)
KAPPA_MIN = 1e8        # a proof for cond(M) below this is not `proved`: a thinner metric might still do. Training's
                       # metrics start at cond(M) <= 1000 (the synthesis designs), five decades below


@dataclass(frozen=True, eq=False)
class Obstruction:
    """The answer for one domain and rate. `proved`: no constant metric M with cond(M) < kappa
    (>= KAPPA_MIN) contracts at rate rho at the `states` (so nowhere on a domain holding them),
    whatever the controller. `heaviest`: the states the certificate weighs most (where it bites)."""

    proved: bool
    rho: float
    kappa: float          # the proof holds for every M with cond(M) below this (nan where not proved)
    margin: float         # the checked lower bound on lambda_min(G_uu) (<= 0: no proof)
    states: int
    heaviest: np.ndarray  # (k, n)
    solver: str
    seconds: float
    message: str


def applies(spec) -> str | None:
    """Why the test does not apply to `spec` (None: it does)."""
    if not spec.g_constant:
        return "g depends on the state: the controller's u dg/dx term does not drop out of (CF)"
    V = spec.kernel
    if V.shape[1] == 0:
        return "g has full row rank: Ker(g^T) = {0} and (CF) is empty"
    if not (np.isin(V, (0.0, 1.0)).all() and (V.sum(axis=0) == 1).all() and not (V.T @ spec.g).any()):
        return "Ker(g^T) is not spanned by unactuated states (g has no exact zero rows there)"
    return None


def constant_metric_obstruction(spec, rho: float | None = None, domain: np.ndarray | None = None,
                                points: int = 5) -> Obstruction | None:
    """Whether no constant metric can certify contraction at `rho` (the file's by default) on
    `domain` (the file's X by default), with any controller. None where the test does not apply
    (`applies`) or the grid has more than MAX_STATES states."""
    if applies(spec) is not None:
        return None
    rho = float(spec.certificate.rho if rho is None else rho)
    if domain is not None:
        domain = np.asarray(domain, dtype=np.float64)
        if domain.shape != (spec.n, 2) or np.isnan(domain).any() or (domain[:, 0] > domain[:, 1]).any():
            raise ConfigError(f"the domain must be {spec.n} intervals [lo, hi] with lo <= hi, got {domain.tolist()}")
    try:
        x = grid_points(spec, points, domain)
    except ConfigError:  # an unbounded coordinate df/dx depends on, or a grid past synthesis.MAX_SAMPLES
        return None
    if len(x) > MAX_STATES:
        return None
    x = _inside(spec, x, spec.domain if domain is None else domain)
    A, dA = _jacobians(spec, x) if len(x) else (None, None)
    if A is None:  # no state to test, or df/dx not finite there
        return None
    unact = np.flatnonzero(spec.kernel.any(axis=1))
    t0 = time.perf_counter()
    Z, status, solver = _dual(A, unact, rho)
    secs = time.perf_counter() - t0
    if Z is None:
        return Obstruction(False, rho, math.nan, math.nan, len(x), x[:0], solver, secs,
                           one_line(f"the dual SDP was not solved ({status})"))
    margin, off = _checked(A, dA, unact, rho, Z)
    kappa = condition_bound(margin, off, len(unact))
    proved = margin > 0.0 and kappa >= KAPPA_MIN
    weight = np.array([np.trace(z) for z in Z])
    heaviest = x[np.argsort(-weight, kind="stable")[:3]]
    return Obstruction(proved, rho, kappa if proved else math.nan, margin, len(x), heaviest, solver, secs,
                       _message(proved, rho, kappa, margin, len(x)))


def unobstructed_scale(spec, rho: float | None = None, steps: int = 5) -> float | None:
    """Where on x* + s (X - x*) a constant metric may still do: bisection over s in (0, 1] for
    `steps` steps, the last s at which the obstruction was not proved (None if it was proved at
    every s tried, or does not apply). Advice for the user (the obstruction need not be
    monotone in s on the grid): each s it returns was tested and not proved."""
    lo, hi, best = 0.0, 1.0, None
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        ob = constant_metric_obstruction(spec, rho, scaled_domain(spec.domain, spec.x_star, mid))
        if ob is None:
            return best
        if ob.proved:
            hi = mid
        else:
            lo, best = mid, mid
    return best


def condition_bound(margin: float, off: float, r: int) -> float:
    """kappa with <G, W> > 0 for every W > 0 of cond(W) < kappa, from lambda_min(G_uu) >= margin > 0
    and |G_au|_F <= off (the Frobenius norm: the bound uses it; module docstring):
    r margin^2 / (4 off^2); inf for off = 0."""
    if not margin > 0.0:
        return math.nan
    return math.inf if off == 0.0 else r * margin * margin / (4.0 * off * off)


def _inside(spec, x: np.ndarray, domain: np.ndarray) -> np.ndarray:
    """The grid states whose coordinates df/dx depends on lie in `domain` (grid_points adds x*,
    which a domain passed here need not hold; the other coordinates do not change df/dx)."""
    dep = list(jacobian_dependencies(spec))
    if not dep:
        return x
    ok = ((x[:, dep] >= domain[dep, 0]) & (x[:, dep] <= domain[dep, 1])).all(axis=1)
    return x[ok]


def _jacobians(spec, x: np.ndarray) -> tuple[np.ndarray | None, np.ndarray | None]:
    """df/dx at the states x, nominal parameters, as the midpoint and the width of the plant's
    outward-rounded interval enclosure on the point boxes (so df/dx's evaluation error is bounded,
    not assumed): (A, dA) with |df/dx - A| <= dA entrywise; (None, None) if not finite."""
    plant = spec.plant
    xt = torch.as_tensor(np.ascontiguousarray(x), dtype=torch.float64)
    p = None
    if plant.p_nominal.numel():
        pn = plant.p_nominal.expand(len(x), -1)
        p = Interval(pn, pn)
    J = plant.jacobian_box(Interval(xt, xt), p)
    lo, hi = J.lo.detach().numpy().astype(np.float64), J.hi.detach().numpy().astype(np.float64)
    if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
        return None, None
    return 0.5 * (lo + hi), (hi - lo)  # the full width: more than the distance from the rounded midpoint


def _message(proved: bool, rho: float, kappa: float, margin: float, states: int) -> str:
    if not proved:
        return (f"not proved: a constant metric may contract at rate {rho:g} (the dual certificate's "
                f"checked margin is {margin:.3g} <= 0 on {states} grid states)")
    bound = "any condition number" if math.isinf(kappa) else f"cond(M) < {kappa:.3g}"
    return (f"no constant metric ({bound}) contracts at rate {rho:g} on {states} grid states of the domain, "
            f"with any controller (a dual certificate, margin {margin:.3g})")


def _dual(A: np.ndarray, unact: np.ndarray, rho: float) -> tuple[list[np.ndarray] | None, str, str]:
    """max c: Z_i >= 0, sum tr Z_i = 1, G_au = 0, G_uu >= c I. Returns the Z_i (r, r)."""
    cp = cvxpy_module()
    n, r = A.shape[1], len(unact)
    act = np.setdiff1d(np.arange(n), unact)
    E = np.zeros((n, r))  # V: the unit vectors of the unactuated states, so S = E Z E^T
    E[unact, np.arange(r)] = 1.0
    Z = [cp.Variable((r, r), PSD=True) for _ in A]
    c = cp.Variable()
    G = 0
    for Ai, Zi in zip(A, Z):
        SA = E @ (Zi @ Ai[unact, :])  # S A = E Z (E^T A): only the unactuated rows are nonzero
        G = G + SA.T + SA + 2.0 * rho * (E @ Zi @ E.T)
    G = 0.5 * (G + G.T)
    cons = [sum(cp.trace(Zi) for Zi in Z) == 1, G[np.ix_(unact, unact)] >> c * np.eye(r)]
    if act.size:
        cons.append(G[np.ix_(act, unact)] == 0)
    status, solver, trouble = solve_sdp(cp.Problem(cp.Maximize(c), cons))
    if any(Zi.value is None for Zi in Z):
        return None, trouble or status, solver
    return [0.5 * (np.asarray(Zi.value) + np.asarray(Zi.value).T) for Zi in Z], status, solver


def _checked(A: np.ndarray, dA: np.ndarray, unact: np.ndarray, rho: float, Z: list[np.ndarray]) -> tuple[float, float]:
    """From the solver's Z_i, a certificate that holds in exact arithmetic: (a lower bound on
    lambda_min(G_uu), an upper bound on |G_au|_F) for the exact G of matrices S_i >= 0 and the
    exact df/dx at the grid states.

    Each Z_i is shifted by its eigenvalues' rounding (and more) to be positive semidefinite;
    G = sum_i S_i A_i + (S_i A_i)^T + 2 rho S_i is formed in float64 with the standard bound
    gamma_k sum |terms| (k = n + samples + 4) on its rounding, plus |S_i| dA_i for df/dx's
    enclosure (|df/dx(x_i) - A_i| <= dA_i) and a margin for the eigenvalue solver's error
    (LAPACK's is backward stable: p(r) eps |G_uu|; 16 r eps |G_uu|_F is used, and 16 r eps for
    the eigenvalues of each Z_i)."""
    n, r, K = A.shape[1], len(unact), len(A)
    G, mag, jac = np.zeros((n, n)), np.zeros((n, n)), np.zeros((n, n))
    for Ai, dAi, Zi in zip(A, dA, Z):
        Zi = 0.5 * (Zi + Zi.T)
        lam = np.linalg.eigvalsh(Zi)
        shift = max(0.0, -float(lam[0])) + 16.0 * r * EPS * max(1.0, float(np.abs(lam).max()))
        S = np.zeros((n, n))
        S[np.ix_(unact, unact)] = Zi + shift * np.eye(r)  # the entries copied: S is exactly V Z V^T
        SA, absSA = S @ Ai, np.abs(S) @ np.abs(Ai)
        G += SA.T + SA + 2.0 * rho * S
        mag += absSA.T + absSA + 2.0 * rho * np.abs(S)
        d = np.abs(S) @ dAi
        jac += d + d.T
    k = n + K + 4
    err = k * EPS / (1.0 - k * EPS) * mag + 1.01 * jac + EPS * np.abs(G)  # the last: the symmetrization
    Gs = 0.5 * (G + G.T)
    uu = np.ix_(unact, unact)
    eig_err = 16.0 * r * EPS * float(np.linalg.norm(Gs[uu]))
    margin = float(np.linalg.eigvalsh(Gs[uu])[0]) - float(np.linalg.norm(err[uu])) - eig_err
    act = np.setdiff1d(np.arange(n), unact)
    if not act.size:
        return margin, 0.0
    au = np.ix_(act, unact)
    return margin, float(np.linalg.norm(Gs[au]) + np.linalg.norm(err[au]))
