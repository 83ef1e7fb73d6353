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
such that ⟨G, W⟩ > 0 for every W > 0 of condition number below kappa, while (CF) at every x_i
gives ⟨G, W⟩ = sum_i ⟨Z_i, L_i(W)⟩ < 0. With V a set of unit vectors (the unactuated
states: g has zero rows there), G is zero on the actuated block, its unactuated block G_uu is
positive definite and its off-diagonal block G_au is (numerically) zero; then

    ⟨G, W⟩ >= lambda_min(G_uu) r lambda_min(W) - 2 |G_au|_F sqrt(n) lambda_max(W) > 0

for cond(W) < kappa = lambda_min(G_uu) r / (2 sqrt(n) |G_au|_F). The SDP that finds the Z_i
is solved by cvxpy + Clarabel; the check does not trust it (`_checked`).

The states x_i are the grid of `synthesis.grid_points` (points of X, the nominal parameters:
the certificate must hold there too). Applies where g is constant and Ker(g^T) is spanned by
unit vectors (`spec.kernel` exact); elsewhere, or for grids past MAX_STATES, the answer is None.

Library rules: nothing here prints; the result is a frozen dataclass; only bad input raises.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from .errors import ConfigError, one_line
from .synthesis import cvxpy_module, grid_points, jacobians_at, solve_sdp

MAX_STATES = 1000      # grid states past which the SDP (seconds per hundred states) is not worth a run's start
EPS = float(np.finfo(np.float64).eps)
JACOBIAN_REL = 1e-13   # allowance for df/dx's evaluation at the grid states, relative to 1 + |A_ij| (~450 ulps)
KAPPA_MIN = 1e4        # a proof for cond(M) below this is weak (a thin metric might still do): not `proved`;
                       # ten times the bound of the LMI designs ccmcert starts from (synthesis: 1000)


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
    try:
        x = grid_points(spec, points, domain)
    except ConfigError:  # an unbounded coordinate df/dx depends on, or a grid past synthesis.MAX_SAMPLES
        return None
    if len(x) > MAX_STATES:
        return None
    A = jacobians_at(spec, x)
    unact = np.flatnonzero(spec.kernel.any(axis=1))
    t0 = time.perf_counter()
    Z, status, solver = _dual(A, unact, rho)
    secs = time.perf_counter() - t0
    if Z is None:
        return Obstruction(False, rho, math.nan, math.nan, len(x), x[:0], solver, secs,
                           one_line(f"the dual SDP was not solved ({status})"))
    margin, off = _checked(A, unact, rho, Z)
    r, n = len(unact), spec.n
    kappa = math.inf if off == 0.0 else margin * r / (2.0 * math.sqrt(n) * off)
    proved = margin > 0.0 and kappa >= KAPPA_MIN
    weight = np.array([np.trace(z) for z in Z])
    heaviest = x[np.argsort(-weight, kind="stable")[:3]]
    return Obstruction(proved, rho, kappa if proved else math.nan, margin, len(x), heaviest, solver, secs,
                       _message(proved, rho, kappa, margin, len(x)))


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
    Z = [cp.Variable((r, r), PSD=True) for _ in A]
    c = cp.Variable()
    G = 0
    for Ai, Zi in zip(A, Z):
        Au = Ai[np.ix_(unact, np.arange(n))]  # rows of the unactuated states: S A = V Z (V^T A)
        SA = Zi @ Au                           # (r, n): the nonzero rows of S A
        G = G + _embed_rows(SA, unact, n).T + _embed_rows(SA, unact, n) + 2.0 * rho * _embed(Zi, unact, n)
    G = 0.5 * (G + G.T)
    cons = [sum(cp.trace(Zi) for Zi in Z) == 1, G[np.ix_(unact, unact)] >> c * np.eye(r)]
    if act.size:
        cons.append(G[np.ix_(act, unact)] == 0)
    status, solver, trouble = solve_sdp(cp.Problem(cp.Maximize(c), cons))
    if any(Zi.value is None for Zi in Z):
        return None, trouble or status, solver
    return [0.5 * (np.asarray(Zi.value) + np.asarray(Zi.value).T) for Zi in Z], status, solver


def _embed_rows(rows, unact: np.ndarray, n: int):
    """The (n, n) matrix with `rows` (r, n) at the unactuated rows, zero elsewhere (cvxpy or numpy)."""
    E = np.zeros((n, len(unact)))
    E[unact, np.arange(len(unact))] = 1.0
    return E @ rows


def _embed(Z, unact: np.ndarray, n: int):
    E = np.zeros((n, len(unact)))
    E[unact, np.arange(len(unact))] = 1.0
    return E @ Z @ E.T


def _checked(A: np.ndarray, unact: np.ndarray, rho: float, Z: list[np.ndarray]) -> tuple[float, float]:
    """From the solver's Z_i, a certificate that holds in exact arithmetic: (a lower bound on
    lambda_min(G_uu), an upper bound on |G_au|_F) for the exact G of matrices S_i >= 0 and the
    exact df/dx at the grid states.

    Each Z_i is shifted by its eigenvalues' rounding (and more) to be positive semidefinite;
    G = sum_i S_i A_i + (S_i A_i)^T + 2 rho S_i is formed in float64 with the standard bound
    gamma_k sum |terms| (k = n + samples + 4) on its rounding, plus |S_i| |dA_i| for df/dx's
    evaluation (|dA_i| <= JACOBIAN_REL (1 + |A_i|)) and the eigenvalue solver's error."""
    n, r, K = A.shape[1], len(unact), len(A)
    G, mag, jac = np.zeros((n, n)), np.zeros((n, n)), np.zeros((n, n))
    for Ai, Zi in zip(A, Z):
        lam = np.linalg.eigvalsh(Zi)
        shift = max(0.0, -float(lam[0])) + 8.0 * r * EPS * max(1.0, float(np.abs(lam).max()))
        S = _embed(Zi + shift * np.eye(r), unact, n)  # the entries copied: S is exactly V Z V^T
        SA, absSA = S @ Ai, np.abs(S) @ np.abs(Ai)
        G += SA.T + SA + 2.0 * rho * S
        mag += absSA.T + absSA + 2.0 * rho * np.abs(S)
        d = np.abs(S) @ (JACOBIAN_REL * (1.0 + np.abs(Ai)))
        jac += d + d.T
    k = n + K + 4
    err = k * EPS / (1.0 - k * EPS) * mag + 1.01 * jac + EPS * np.abs(G)  # the last: the symmetrization
    Gs = 0.5 * (G + G.T)
    uu = np.ix_(unact, unact)
    eig_err = 4.0 * r * EPS * float(np.linalg.norm(Gs[uu]))
    margin = float(np.linalg.eigvalsh(Gs[uu])[0]) - float(np.linalg.norm(err[uu])) - eig_err
    act = np.setdiff1d(np.arange(n), unact)
    if not act.size:
        return margin, 0.0
    au = np.ix_(act, unact)
    return margin, float(np.linalg.norm(Gs[au]) + np.linalg.norm(err[au]))
