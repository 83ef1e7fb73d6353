"""Convex synthesis of a linear feedback and a constant contraction metric (docs/synthesis.md).

For u = u* - K (x - x*) and a constant metric M, the congruence W = M^-1, Y = K W turns
the contraction condition Q = Sym[M (A - g K)] + 2 rho M < 0 into the LMI

    A W + W A' - g Y - Y' g' + 2 rho W < 0                                  (LMI-c)

for every open-loop Jacobian A = df/dx(x), x in X. Here it is imposed on finitely many
samples of df/dx (a grid over the coordinates df/dx depends on, extra points, and the
vertices of an interval enclosure where it has few varying entries) and solved with
cvxpy + Clarabel (SCS if Clarabel fails). The SDP is a design tool, never a
certificate: it sees points and floating point; `certify.region_search` decides.

Library rules: nothing here prints; results are frozen dataclasses; a solver failure or
an infeasible LMI is a result with `feasible=False` and a one-line `message`; only bad
input raises (`ConfigError`).
"""

from __future__ import annotations

import itertools
import math
import time
import warnings
from dataclasses import dataclass, field

import casadi as ca
import numpy as np
import scipy.linalg
import torch

from ccmcert.errors import ConfigError, one_line
from ccmcert.arith.interval import Interval
from ccmcert.region.region import unit_ball_volume

SOLVERS = ("CLARABEL", "SCS")  # in order of preference: interior point first, then first order
SOLVER_OPTIONS = {"CLARABEL": {"time_limit": 60.0}, "SCS": {"time_limit_secs": 60.0}}  # a design must not hang training
_SOLVED = ("optimal", "optimal_inaccurate")   # a solution to re-check (lmi_residual)
_DECIDED = _SOLVED + ("infeasible",)           # an answer: no need to ask the next solver
MAX_SAMPLES = 20_000


# ------------------------------------------------------------ Jacobian samples


@dataclass(frozen=True, eq=False)
class JacobianSamples:
    """Points of the range of df/dx over X, on which the LMIs are imposed.

    `covers` is True when, in exact arithmetic, the convex hull of `A` contains df/dx(x)
    for every x in X (so that LMI-c on the samples implies it on X): df/dx affine in each
    coordinate it depends on (multi-affine: the grid's corners span its range), or the
    enclosure's vertices included."""

    A: np.ndarray                  # (S, n, n)
    coords: tuple[int, ...]        # state indices df/dx depends on
    affine: tuple[int, ...]        # those in which df/dx is affine (two grid points suffice)
    points: int                    # grid points per other dependent coordinate
    n_vertices: int                # how many of the samples are enclosure vertices
    covers: bool
    B: np.ndarray | None = None    # (S, n, m): g at the samples where g varies (None: the constant g)


def _open_loop_jacobian(spec) -> ca.SX:
    """df/dx + sum_j u*_j dg_j/dx at the nominal parameters: the Jacobian the samples take."""
    J = ca.densify(spec.jacobian)
    if spec.g_constant:
        return J
    g = spec.g_xp if spec.p.numel() == 0 else ca.substitute(spec.g_xp, spec.p, ca.DM(spec.plant.p_nominal.numpy()))
    for j in range(spec.m):
        J = J + float(spec.u_star[j]) * ca.densify(ca.jacobian(g[:, j], spec.x))
    return J


def jacobian_dependencies(spec) -> tuple[int, ...]:
    """Indices k of the states that df/dx (and, where g varies, u* dg/dx and g) depends on, read
    from the CasADi graph."""
    J = _open_loop_jacobian(spec)
    if not spec.g_constant:
        J = ca.horzcat(J, ca.densify(spec.g_xp))
    return tuple(k for k in range(spec.n) if ca.depends_on(J, spec.x[k]))


def affine_coordinates(spec) -> tuple[int, ...]:
    """The coordinates k that df/dx depends on affinely: d(df/dx)/dx_k has no x_k in it
    (the other coordinates may appear: x_k x_j is affine in each)."""
    J = ca.vec(_open_loop_jacobian(spec))
    return tuple(k for k in jacobian_dependencies(spec)
                 if not ca.depends_on(ca.jacobian(J, spec.x[k]), spec.x[k]))


WINDOW = 10.0  # half-width of the grid about x* on an unbounded side whose df/dx the vertices hold


def _bounded(spec, domain: np.ndarray, coords: tuple[int, ...]) -> None:
    bad = [spec.states[k] for k in coords if not np.isfinite(domain[k]).all()]
    if bad:
        raise ConfigError(f"df/dx depends on {', '.join(bad)}, whose domain is unbounded: "
                          "the Jacobian samples need a bounded interval for each")


def grid_points(spec, points: int, domain: np.ndarray | None = None) -> np.ndarray:
    """States (G, n): evenly spaced values (ends included) of each coordinate df/dx depends
    on, the other coordinates at x* (df/dx does not see them), and x* itself.

    `points` values per coordinate, except the ends only along a coordinate in which df/dx
    is affine (`affine_coordinates`): with the others fixed, df/dx at an inner value is a
    convex combination of its values at the ends, and LMI-c is affine in A, so the inner
    values add no constraint."""
    if points < 2:
        raise ConfigError(f"points must be at least 2 (the interval's ends), got {points}")
    domain = spec.domain if domain is None else np.asarray(domain, dtype=np.float64)
    coords, affine = jacobian_dependencies(spec), set(affine_coordinates(spec))
    _bounded(spec, domain, coords)
    axes = [np.linspace(domain[k, 0], domain[k, 1], 2 if k in affine else points) for k in coords]
    size = math.prod(len(a) for a in axes)
    if size > MAX_SAMPLES:
        raise ConfigError(f"{size} grid points exceed {MAX_SAMPLES}: df/dx depends on "
                          f"{len(coords)} states, {len(coords) - len(affine)} of them non-affinely; use fewer points")
    x = np.tile(np.asarray(spec.x_star, dtype=np.float64), (size, 1))
    if coords:
        x[:, list(coords)] = np.array(list(itertools.product(*axes))).reshape(-1, len(coords))
    return _unique_rows(np.vstack([x, spec.x_star[None]]))


def _unique_rows(x: np.ndarray) -> np.ndarray:
    """The rows of x without repeats, in their first order."""
    _, first = np.unique(x, axis=0, return_index=True)
    return x[np.sort(first)]


def jacobians_at(spec, x: np.ndarray) -> np.ndarray:
    """df/dx + sum_j u*_j dg_j/dx at the states x (G, n): (G, n, n) float64, nominal parameters."""
    xt = torch.as_tensor(np.asarray(x, dtype=np.float64).reshape(-1, spec.n))
    plant = spec.plant
    J = plant.jacobian(xt) + plant.input_jacobian(xt, plant.u_star.expand(xt.shape[0], -1))
    return J.detach().numpy().astype(np.float64)


def input_matrices_at(spec, x: np.ndarray) -> np.ndarray | None:
    """g at the states x (G, n), nominal parameters: (G, n, m); None for a constant g."""
    if spec.g_constant:
        return None
    xt = torch.as_tensor(np.asarray(x, dtype=np.float64).reshape(-1, spec.n))
    return spec.plant.g_at(xt).detach().numpy().astype(np.float64)


def enclosure_vertices(spec, domain: np.ndarray | None = None, max_params: int = 6) -> np.ndarray | None:
    """The 2^P vertices of the interval enclosure of df/dx over the box X, P the number
    of entries whose enclosure has positive width; None when P > max_params.

    df/dx(x) lies in that interval matrix for every x in X, and LMI-c is affine in A, so
    the LMIs at the vertices imply it on all of X (in exact arithmetic). It is looser than
    the true range where entries are correlated (several entries of one angle), so it is
    used only when few entries vary."""
    domain = spec.domain if domain is None else np.asarray(domain, dtype=np.float64)
    box = torch.as_tensor(domain, dtype=torch.float64)  # unbounded sides too: the enclosure may still be finite
    enc = spec.plant.jacobian_box(Interval(box[None, :, 0], box[None, :, 1]))
    lo, hi = enc.lo[0].numpy().astype(np.float64), enc.hi[0].numpy().astype(np.float64)
    if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
        return None
    varying = np.argwhere(hi - lo > 1e-12 * (1.0 + np.abs(lo) + np.abs(hi)))
    if len(varying) > max_params:
        return None
    base = 0.5 * (lo + hi)
    out = np.repeat(base[None], 2 ** len(varying), axis=0)
    for v, corner in enumerate(itertools.product((0, 1), repeat=len(varying))):
        for (i, j), c in zip(varying, corner):
            out[v, i, j] = hi[i, j] if c else lo[i, j]
    return out


def jacobian_samples(spec, points: int = 5, extra: np.ndarray | None = None, vertices: bool = True,
                     max_vertex_params: int = 6, domain: np.ndarray | None = None) -> JacobianSamples:
    """df/dx on a grid over X (see `grid_points`), at the `extra` states (k, n) (for example
    where the verifier failed), and, with `vertices`, at the enclosure's vertices
    (`enclosure_vertices`) where at most `max_vertex_params` entries vary."""
    domain = spec.domain if domain is None else np.asarray(domain, dtype=np.float64)
    V = enclosure_vertices(spec, domain, max_vertex_params) if vertices and spec.g_constant else None
    x = grid_points(spec, points, _sampling_window(spec, domain, V))
    if extra is not None:
        x = np.vstack([x, np.asarray(extra, dtype=np.float64).reshape(-1, spec.n)])
    A = jacobians_at(spec, x)
    # where g varies, the samples pair A with g at the same state: they cover no more than themselves
    if V is not None:
        A = np.concatenate([A, V])
    coords, affine = jacobian_dependencies(spec), affine_coordinates(spec)
    return JacobianSamples(A=A, coords=coords, affine=affine, points=points, n_vertices=0 if V is None else len(V),
                           covers=spec.g_constant and (affine == coords or V is not None), B=input_matrices_at(spec, x))


def _sampling_window(spec, domain: np.ndarray, V: np.ndarray | None) -> np.ndarray:
    """The box the grid samples: the domain, or on an unbounded domain whose df/dx enclosure is
    finite and has vertices `V` (which then hold df/dx over all of X, a pendulum's cos(theta) say)
    the domain cut to x* +- WINDOW, the grid adding only values inside the vertices' hull."""
    if V is None or np.isfinite(domain).all():
        return domain
    xs = np.asarray(spec.x_star, dtype=np.float64)
    return np.stack([np.maximum(domain[:, 0], xs - WINDOW), np.minimum(domain[:, 1], xs + WINDOW)], -1)


def random_samples(spec, count: int, seed: int = 0, domain: np.ndarray | None = None) -> JacobianSamples:
    """df/dx at x* and at `count` - 1 states drawn uniformly in X (seeded): for systems whose
    Jacobian depends on too many coordinates for a grid. They cover nothing (`covers` False);
    the verifier decides, as always."""
    domain = spec.domain if domain is None else np.asarray(domain, dtype=np.float64)
    coords = jacobian_dependencies(spec)
    _bounded(spec, domain, coords)
    rng = np.random.default_rng(seed)
    x = np.tile(np.asarray(spec.x_star, dtype=np.float64), (count, 1))
    if coords:
        lo, hi = domain[list(coords), 0], domain[list(coords), 1]
        x[1:, list(coords)] = lo + rng.random((count - 1, len(coords))) * (hi - lo)
    return JacobianSamples(A=jacobians_at(spec, x), coords=coords, affine=affine_coordinates(spec), points=0,
                           n_vertices=0, covers=False, B=input_matrices_at(spec, x))


# ---------------------------------------------------------------- the solver layer


def cvxpy_module():
    """cvxpy, imported on first use: it takes over a second to import, and most commands
    never solve an SDP."""
    import cvxpy
    return cvxpy


def solve_sdp(problem) -> tuple[str, str, str]:
    """Solve with Clarabel, else SCS: (cvxpy status, solver used, what went wrong first).
    The next solver is tried only when one raises or stops without an answer (an
    inaccurate infeasibility, an iteration limit); a solver exception is reported, never
    raised."""
    cp = cvxpy_module()
    trouble = ""
    for name in SOLVERS:
        if name not in cp.installed_solvers():
            trouble = trouble or f"{name} is not installed"
            continue
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # cvxpy's inaccuracy warnings: the status says it
                problem.solve(solver=name, **SOLVER_OPTIONS.get(name, {}))
        except (cp.error.SolverError, ArithmeticError, ValueError) as exc:
            trouble = trouble or f"{name} failed: {exc}"
            continue
        if problem.status in _DECIDED:
            return problem.status, name, trouble or (f"{name}: {problem.status}" if problem.status not in _SOLVED else "")
        trouble = trouble or f"{name} returned status {problem.status}"
    return str(problem.status), "", trouble or "no solver available"


def _contraction_lmi(A: np.ndarray, B: np.ndarray, rho: float, W, Y):
    """The left-hand side of LMI-c for one sample, as a symmetric cvxpy expression."""
    S = A @ W - B @ Y
    L = S + S.T + 2.0 * rho * W
    return 0.5 * (L + L.T)


def lmi_residual(A_samples: np.ndarray, B: np.ndarray, rho: float, W: np.ndarray, Y: np.ndarray) -> float:
    """max over the samples of lambda_max(A W + W A' - B Y - Y' B' + 2 rho W), recomputed in
    float64 from the returned W and Y (the solver's own margin is only within its tolerance)."""
    S = A_samples @ W - B @ Y
    L = S + np.swapaxes(S, -1, -2) + 2.0 * rho * W
    return float(np.linalg.eigvalsh(0.5 * (L + np.swapaxes(L, -1, -2)))[:, -1].max())


def _checked_inputs(A_samples, B, rho: float) -> tuple[np.ndarray, np.ndarray]:
    """A as (S, n, n) and B as (S, n, m): one B for all samples, or one per sample (g(x))."""
    A = np.asarray(A_samples, dtype=np.float64)
    A = A[None] if A.ndim == 2 else A
    B = np.asarray(B, dtype=np.float64)
    if A.ndim != 3 or A.shape[1] != A.shape[2] or A.shape[0] == 0:
        raise ConfigError(f"A_samples must be (S, n, n) with S >= 1, got shape {A.shape}")
    if B.ndim == 2 and B.shape[0] == A.shape[1]:
        B = np.broadcast_to(B, (A.shape[0],) + B.shape)
    if B.ndim != 3 or B.shape[:2] != (A.shape[0], A.shape[1]):
        raise ConfigError(f"B must be (n, m) or (S, n, m) with S = {A.shape[0]}, n = {A.shape[1]}, got shape {B.shape}")
    if not (np.isfinite(A).all() and np.isfinite(B).all() and math.isfinite(rho)):
        raise ConfigError("A_samples, B and rho must be finite")
    return A, B


def rate_bound(rho: float, t: float, W: np.ndarray) -> float:
    """The rate that LMI-c with margin t proves on the samples: L + t I <= 0 with
    t I >= (t / lambda_max(W)) W for t >= 0, and t I >= (t / lambda_min(W)) W for t < 0, so
    L + 2 (t / (2 lambda)) W <= 0, i.e. contraction at rate rho + t / (2 lambda)."""
    w = np.linalg.eigvalsh(0.5 * (W + W.T))
    return rho + t / (2.0 * float(w[-1] if t >= 0 else w[0]))


def _gain_and_metric(W: np.ndarray, Y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """K = Y W^-1 and M = W^-1 (symmetrised), from the congruence W = M^-1, Y = K W."""
    W = 0.5 * (W + W.T)
    K = np.linalg.solve(W, Y.T).T
    M = np.linalg.inv(W)
    return K, 0.5 * (M + M.T)


# ------------------------------------------------------- robust contraction LMI


@dataclass(frozen=True, eq=False)
class LmiResult:
    """A robust linear feedback u = u* - K (x - x*) and constant metric M = W^-1 with

        A_s W + W A_s' - B Y - Y' B' + 2 rho W <= -t I   for every sample A_s,

    t = `margin` (maximised). `feasible` means the solver finished and t > 0, also when
    recomputed from the returned W, Y (`sample_margin`). K, M, W, Y are None when the
    solver gave no solution; with a negative margin they are the best it found."""

    feasible: bool
    rho: float
    margin: float            # the solver's t (nan without a solution)
    sample_margin: float     # -max_s lambda_max(LMI-c at A_s), recomputed in float64
    rate_bound: float        # the rate LMI-c proves on the samples (`rate_bound`)
    K: np.ndarray | None     # (m, n)
    M: np.ndarray | None     # (n, n)
    W: np.ndarray | None
    Y: np.ndarray | None
    status: str
    solver: str
    seconds: float
    samples: int
    message: str


def robust_contraction_lmi(A_samples, B, rho: float, w_min: float = 1.0, w_max: float = 1000.0,
                           y_max: float = 1000.0) -> LmiResult:
    """Maximise t subject to LMI-c + t I <= 0 for every sample, w_min I <= W <= w_max I
    (conditioning of M) and |Y|_F <= y_max (size of K). The problem is always feasible
    (t may be negative), so a non-positive t is the answer "no such K, M in these bounds".

    Monotone in rho: a solution at rho is one at every smaller rate (2 rho W grows with
    rho), so feasibility can be bisected (`largest_feasible_rho`)."""
    cp = cvxpy_module()
    A, B = _checked_inputs(A_samples, B, rho)
    if not 0.0 < w_min <= w_max or not y_max > 0.0:
        raise ConfigError(f"need 0 < w_min <= w_max and y_max > 0, got w_min={w_min}, w_max={w_max}, y_max={y_max}")
    n, m = B.shape[1:]
    W, Y, t = cp.Variable((n, n), symmetric=True), cp.Variable((m, n)), cp.Variable()
    eye = np.eye(n)
    cons = [_contraction_lmi(As, Bs, rho, W, Y) + t * eye << 0 for As, Bs in zip(A, B)]
    cons += [W >> w_min * eye, W << w_max * eye, cp.norm(Y, "fro") <= y_max]
    t0 = time.perf_counter()
    status, solver, trouble = solve_sdp(cp.Problem(cp.Maximize(t), cons))
    secs = time.perf_counter() - t0
    if status not in _SOLVED or W.value is None:
        return LmiResult(False, rho, math.nan, math.nan, math.nan, None, None, None, None, status, solver, secs,
                         len(A), one_line(f"the contraction LMI at rho={rho:g} was not solved ({trouble}); "
                                          "fall back to LQR"))
    return _lmi_result(A, B, rho, np.asarray(W.value), np.asarray(Y.value), float(t.value), status, solver, secs)


def _lmi_result(A, B, rho, W, Y, t, status, solver, secs) -> LmiResult:
    W = 0.5 * (W + W.T)
    K, M = _gain_and_metric(W, Y)
    checked = -lmi_residual(A, B, rho, W, Y)
    rate = rate_bound(rho, t, W)
    feasible = t > 0.0 and checked > 0.0
    if feasible:
        msg = (f"LMI feasible at rho={rho:g}: margin {t:.4g} on {len(A)} Jacobian samples "
               f"(rate up to {rate:.4g} there), |K|={np.linalg.norm(K):.3g}, cond(M)={np.linalg.cond(M):.3g} "
               f"[{solver}, {secs:.2f} s]")
    elif t > 0.0:
        msg = (f"LMI at rho={rho:g}: the solver's margin {t:.3g} is within its tolerance, the returned W, Y "
               f"miss the samples by {-checked:.3g}; treated as infeasible, fall back to LQR")
    else:
        msg = (f"LMI infeasible at rho={rho:g}: best margin {t:.4g} <= 0 on {len(A)} Jacobian samples "
               f"(no linear K with constant M in the bounds on W and Y); fall back to LQR")
    if status != "optimal":
        msg += f" (solver status {status})"
    return LmiResult(feasible, rho, t, checked, rate, K, M, W, Y, status, solver, secs, len(A), one_line(msg))


def conditioned_contraction_lmi(A_samples, B, rho: float, extra: float, kappa_max: float = 1000.0,
                                y_max: float = 1000.0) -> LmiResult:
    """The roundest metric that contracts at rate rho + extra on the samples: minimise kappa
    subject to LMI-c at rate rho + extra (<= 0), I <= W <= kappa I and |Y|_F <= y_max.

    The margin-maximising design (`robust_contraction_lmi`) pushes cond(M) to its bound, since
    its margin t grows with W: a thin metric, a thin sub-level ellipsoid and a large overshoot
    sqrt(m+/m-). This one keeps a scale-free margin instead, Q <= -2 extra M, the same
    relative slack for the verifier whatever the scale of M. Feasible when kappa <= kappa_max."""
    cp = cvxpy_module()
    A, B = _checked_inputs(A_samples, B, rho)
    n, m = B.shape[1:]
    W, Y, kappa = cp.Variable((n, n), symmetric=True), cp.Variable((m, n)), cp.Variable()
    eye = np.eye(n)
    cons = [_contraction_lmi(As, Bs, rho + extra, W, Y) << 0 for As, Bs in zip(A, B)]
    cons += [W >> eye, W << kappa * eye, kappa <= kappa_max, cp.norm(Y, "fro") <= y_max]
    t0 = time.perf_counter()
    status, solver, trouble = solve_sdp(cp.Problem(cp.Minimize(kappa), cons))
    secs = time.perf_counter() - t0
    if status not in _SOLVED or W.value is None:
        return LmiResult(False, rho, math.nan, math.nan, math.nan, None, None, None, None, status, solver, secs,
                         len(A), one_line(f"no metric with cond <= {kappa_max:g} contracts at rate {rho + extra:g} "
                                          f"on the samples ({trouble or status})"))
    Wv, Yv = 0.5 * (np.asarray(W.value) + np.asarray(W.value).T), np.asarray(Y.value)
    K, M = _gain_and_metric(Wv, Yv)
    checked = -lmi_residual(A, B, rho, Wv, Yv)  # > 0: a strict margin at rate rho
    feasible = checked > 0.0
    msg = (f"LMI feasible at rho={rho:g}: the roundest metric contracting at {rho + extra:.4g} on {len(A)} Jacobian "
           f"samples, cond(M)={np.linalg.cond(M):.3g}, |K|={np.linalg.norm(K):.3g} [{solver}, {secs:.2f} s]"
           if feasible else f"the conditioned LMI at rho={rho:g} misses the samples by {-checked:.3g}")
    return LmiResult(feasible, rho, checked, checked, rate_bound(rho, checked, Wv), K, M, Wv, Yv, status, solver,
                     secs, len(A), one_line(msg))


def high_gain_contraction_lmi(A_samples, B, rho: float, extra: float, kappa_max: float = 1000.0,
                              factor: float = 2.0) -> LmiResult:
    """A linear feedback without a gain bound, for a constant B (docs/theory.md 8.3): the
    roundest W with V'(A W + W A' + 2 (rho + extra) W) V <= 0 on the samples, V an orthonormal
    basis of Ker(B'), and the gain K = (gamma / 2) B' W^-1 (Y = (gamma / 2) B'), with gamma
    `factor` times the least gamma making A W + W A' + (2 rho + extra) W - gamma B B' < 0 on
    every sample (Finsler's lemma, in closed form by the Schur complement below).

    The first condition does not involve the controller: where some W with cond(W) <= kappa_max
    satisfies it at rate rho + extra, this linear design satisfies LMI-c on the samples, as
    any controller (a network) with that metric would have to (on a bounded X, docs/theory.md
    8.3); where no W satisfies it, ccmcert.design.obstruction can prove so where Ker(B') is spanned by
    state axes. Fully actuated (Ker(B') = 0): W = I, the condition is empty. The gains are large
    (the margin in Ker(B') is all the design keeps): it is tried after the bounded designs and
    never under input limits (ccmcert.design.prestabilize)."""
    A, Bs = _checked_inputs(A_samples, B, rho)
    if not np.allclose(Bs, Bs[0]):
        raise ConfigError("the high-gain design needs a constant B (g independent of x)")
    B = Bs[0]
    V = scipy.linalg.null_space(B.T)  # orthonormal, (n, n - rank B)
    t0 = time.perf_counter()
    Wv, status, solver, trouble = _kernel_metric(A, V, rho + extra, kappa_max)
    if Wv is None:
        reason = "infeasible: " if status == "infeasible" else "no answer: "
        return LmiResult(False, rho, math.nan, math.nan, math.nan, None, None, None, None, status, solver,
                         time.perf_counter() - t0, len(A),
                         one_line(f"no metric with cond <= {kappa_max:g} contracts at rate {rho + extra:g} in "
                                  f"Ker(g') on the samples, whatever the controller ({reason}{trouble or status})"))
    gamma = factor * _least_gamma(A, B, V, Wv, rho + 0.5 * extra)
    Yv = 0.5 * gamma * B.T
    K, M = _gain_and_metric(Wv, Yv)
    checked = -lmi_residual(A, B, rho, Wv, Yv)
    secs = time.perf_counter() - t0
    feasible = bool(math.isfinite(gamma) and checked > 0.0)
    msg = (f"LMI feasible at rho={rho:g}: the high-gain design (no bound on |K|), the metric of least cond "
           f"contracting at {rho + extra:.4g} in Ker(g') on {len(A)} Jacobian samples, cond(M)={np.linalg.cond(M):.3g}, "
           f"|K|={np.linalg.norm(K):.3g} [{solver}, {secs:.2f} s]"
           if feasible else f"the high-gain LMI at rho={rho:g} misses the samples by {-checked:.3g}")
    return LmiResult(feasible, rho, checked, checked, rate_bound(rho, checked, Wv), K, M, Wv, Yv, status, solver,
                     secs, len(A), one_line(msg))


def _kernel_metric(A: np.ndarray, V: np.ndarray, rate: float, kappa_max: float):
    """The roundest W (I <= W <= kappa I, kappa <= kappa_max) with V'(A_s W + W A_s' + 2 rate W) V
    <= 0 on the samples: (W, status, solver, trouble), W None where the solver gave none."""
    n = A.shape[1]
    if V.shape[1] == 0:
        return np.eye(n), "optimal", "none (Ker(g') = 0)", ""
    cp = cvxpy_module()
    W, kappa = cp.Variable((n, n), symmetric=True), cp.Variable()
    eye = np.eye(n)
    cons = [_symmetric(V.T @ (As @ W + W @ As.T + 2.0 * rate * W) @ V) << 0 for As in A]
    cons += [W >> eye, W << kappa * eye, kappa <= kappa_max]
    status, solver, trouble = solve_sdp(cp.Problem(cp.Minimize(kappa), cons))
    if status not in _SOLVED or W.value is None:
        return None, status, solver, trouble
    return 0.5 * (np.asarray(W.value) + np.asarray(W.value).T), status, solver, trouble


def _symmetric(L):
    return 0.5 * (L + L.T)


def _least_gamma(A: np.ndarray, B: np.ndarray, V: np.ndarray, W: np.ndarray, rate: float) -> float:
    """The least gamma with X_s - gamma B B' < 0 for every sample, X_s = A_s W + W A_s' + 2 rate W:
    in the basis [V, U] (U spans range(B)), with X11 = V'XV < 0, it is lambda_max of
    G^-1/2 (X22 - X21 X11^-1 X12) G^-1/2 with G = U'BB'U (inf where some X11 is not < 0)."""
    U = scipy.linalg.null_space(V.T) if V.shape[1] else np.eye(B.shape[0])  # the complement of Ker(B'): range(B)
    G = U.T @ B @ B.T @ U
    g, E = np.linalg.eigh(G)
    Gih = E @ np.diag(g ** -0.5) @ E.T
    worst = 0.0
    for As in A:
        X = As @ W + W @ As.T + 2.0 * rate * W
        X11, X12, X22 = V.T @ X @ V, V.T @ X @ U, U.T @ X @ U
        if V.shape[1] and np.linalg.eigvalsh(X11)[-1] >= 0.0:
            return math.inf
        S = X22 - X12.T @ np.linalg.solve(X11, X12) if V.shape[1] else X22
        worst = max(worst, float(np.linalg.eigvalsh(Gih @ S @ Gih)[-1]))
    return worst


# --------------------------------------------------------------- the rate scan


@dataclass(frozen=True, eq=False)
class RateScan:
    """The largest rate at which the robust contraction LMI is feasible, by bisection."""

    rho: float                       # largest feasible rate found (0.0 if none)
    best: LmiResult | None           # the LMI solution at `rho`
    tried: tuple = field(default=())  # (rho, margin) of every solve, in order
    seconds: float = 0.0
    message: str = ""


def largest_feasible_rho(A_samples, B, rho_max: float = 100.0, rho_min: float = 1e-3, rel_tol: float = 0.02,
                         **bounds) -> RateScan:
    """The largest rate in [rho_min, rho_max] at which `robust_contraction_lmi` is feasible
    (feasibility is monotone in rho): doubling (or halving) from 0.1 brackets the
    threshold, then bisection narrows it to a relative width `rel_tol`. `bounds`: w_min,
    w_max, y_max. rho = 0.0 and best = None when even rho_min is infeasible."""
    t0 = time.perf_counter()
    tried = []

    def solve(rho):
        r = robust_contraction_lmi(A_samples, B, rho, **bounds)
        tried.append((rho, r.margin))
        return r

    def done(lo, best, msg):
        return RateScan(lo, best, tuple(tried), time.perf_counter() - t0, one_line(msg))

    rho = min(max(0.1, rho_min), rho_max)
    r = solve(rho)
    lo, best, hi = (rho, r, None) if r.feasible else (None, None, rho)
    while hi is None:  # up: double until infeasible
        if lo >= rho_max:
            return done(lo, best, f"the contraction LMI is feasible up to rho_max={rho_max:g}")
        r = solve(min(2.0 * lo, rho_max))
        lo, best, hi = (r.rho, r, None) if r.feasible else (lo, best, r.rho)
    while lo is None:  # down: halve until feasible
        if hi <= rho_min:
            return done(0.0, None, f"the contraction LMI is infeasible already at rho={hi:.4g}")
        r = solve(max(0.5 * hi, rho_min))
        lo, best, hi = (r.rho, r, hi) if r.feasible else (None, None, r.rho)
    while hi - lo > rel_tol * hi:
        r = solve(0.5 * (lo + hi))
        lo, best, hi = (r.rho, r, hi) if r.feasible else (lo, best, r.rho)
    return done(lo, best, f"the contraction LMI is feasible up to rho={lo:.4g} and infeasible at {hi:.4g}")


# ------------------------------------------------ largest invariant ellipsoid


@dataclass(frozen=True, eq=False)
class EllipsoidResult:
    """The largest invariant ellipsoid E = {(x - x*)' M (x - x*) <= level} of the robust
    linear feedback under input limits, M = W^-1, level = 1 (Boyd, El Ghaoui, Feron and Balakrishnan 1994,
    state-feedback synthesis for polytopic LDIs under input constraints)."""

    feasible: bool
    rho: float
    K: np.ndarray | None
    M: np.ndarray | None
    W: np.ndarray | None
    Y: np.ndarray | None
    level: float
    volume: float                   # vol(E) = vol(unit ball) sqrt(det W)
    log_det: float                  # log det W
    sample_margin: float            # as in LmiResult
    input_peak: np.ndarray | None   # max over E of |K_j (x - x*)| = sqrt(K_j W K_j'), per input
    input_limit: np.ndarray         # ubar_j = min(u*_j - lo_j, hi_j - u*_j)
    status: str
    solver: str
    seconds: float
    message: str


def input_margins(u_star, u_bounds) -> np.ndarray:
    """ubar_j = min(u*_j - lo_j, hi_j - u*_j): the symmetric limit on u_j - u*_j that keeps
    u_j inside [lo_j, hi_j]. u* must lie strictly inside (else ConfigError)."""
    u_star = np.asarray(u_star, dtype=np.float64).reshape(-1)
    ub = np.asarray(u_bounds, dtype=np.float64).reshape(-1, 2)
    if ub.shape[0] != u_star.shape[0]:
        raise ConfigError(f"u_bounds must be ({u_star.shape[0]}, 2), got shape {np.shape(u_bounds)}")
    ubar = np.minimum(u_star - ub[:, 0], ub[:, 1] - u_star)
    if not (np.isfinite(ubar).all() and (ubar > 0).all()):
        raise ConfigError(f"u* = {u_star.tolist()} must lie strictly inside the input bounds {ub.tolist()}")
    return ubar


def box_half_widths(domain, x_star) -> np.ndarray:
    """h_i = min(x*_i - lo_i, hi_i - x*_i): the largest box centred at x* inside X."""
    d = np.asarray(domain, dtype=np.float64)
    xs = np.asarray(x_star, dtype=np.float64)
    return np.minimum(xs - d[:, 0], d[:, 1] - xs)


def invariant_ellipsoid_lmi(A_samples, B, rho: float, u_star, u_bounds, half_widths,
                            margin: float = 1e-3) -> EllipsoidResult:
    """Maximise log det W subject to

        LMI-c + margin I <= 0                 for every sample (contraction at rate rho),
        [[ubar_j^2, Y_j], [Y_j', W]] >= 0     for every input j (|u_j - u*_j| <= ubar_j on E),
        W_ii <= h_i^2                         (E inside the box of half-widths h around x*).

    The second is the Schur complement of Y_j W^-1 Y_j' <= ubar_j^2, and
    max over E of |K_j (x - x*)| = sqrt(K_j W K_j') = sqrt(Y_j W^-1 Y_j'). With contraction in
    the constant metric M = W^-1 the sublevel set E is forward invariant, and no input
    saturates inside it. `margin` is in W-coordinates: lambda_max(Q) <= -margin / lambda_max(W)^2."""
    cp = cvxpy_module()
    A, B = _checked_inputs(A_samples, B, rho)
    n, m = B.shape[1:]
    ubar = input_margins(u_star, u_bounds)
    h = np.asarray(half_widths, dtype=np.float64).reshape(-1)
    if ubar.shape[0] != m or h.shape[0] != n or not (np.isfinite(h).all() and (h > 0).all()):
        raise ConfigError(f"need {m} input bounds and {n} positive finite half-widths, got {ubar.shape[0]} and {h.tolist()}")
    W, Y = cp.Variable((n, n), symmetric=True), cp.Variable((m, n))
    eye = np.eye(n)
    cons = [_contraction_lmi(As, Bs, rho, W, Y) + margin * eye << 0 for As, Bs in zip(A, B)]
    cons += [cp.bmat([[np.array([[ubar[j] ** 2]]), Y[j:j + 1, :]], [Y[j:j + 1, :].T, W]]) >> 0 for j in range(m)]
    cons += [cp.diag(W) <= h ** 2]
    t0 = time.perf_counter()
    status, solver, trouble = solve_sdp(cp.Problem(cp.Maximize(cp.log_det(W)), cons))
    secs = time.perf_counter() - t0
    if status not in _SOLVED or W.value is None:
        return EllipsoidResult(False, rho, None, None, None, None, 1.0, 0.0, -math.inf, math.nan, None, ubar, status,
                               solver, secs, one_line(f"no invariant ellipsoid at rho={rho:g} under the input limits "
                                                      f"{ubar.tolist()} ({trouble or status})"))
    return _ellipsoid_result(A, B, rho, np.asarray(W.value), np.asarray(Y.value), ubar, status, solver, secs)


def _ellipsoid_result(A, B, rho, W, Y, ubar, status, solver, secs) -> EllipsoidResult:
    W = 0.5 * (W + W.T)
    K, M = _gain_and_metric(W, Y)
    sign, log_det = np.linalg.slogdet(W)
    checked = -lmi_residual(A, B, rho, W, Y)
    peak = np.sqrt(np.maximum(np.einsum("ji,ik,jk->j", K, W, K), 0.0))
    n = W.shape[0]
    volume = unit_ball_volume(n) * math.exp(0.5 * log_det) if sign > 0 else 0.0
    feasible = sign > 0 and checked > 0.0
    msg = (f"invariant ellipsoid at rho={rho:g}: volume {volume:.4g}, semi-axes "
           f"{np.sqrt(np.clip(np.linalg.eigvalsh(W), 0, None)).round(4).tolist()}, input peaks "
           f"{peak.round(4).tolist()} <= {ubar.tolist()} [{solver}, {secs:.2f} s]" if feasible else
           f"the invariant-ellipsoid LMI at rho={rho:g} returned W, Y that fail it on the samples "
           f"(margin {checked:.3g}); fall back to LQR")
    if status != "optimal":
        msg += f" (solver status {status})"
    return EllipsoidResult(feasible, rho, K, M, W, Y, 1.0, volume, float(log_det), checked, peak, ubar, status,
                           solver, secs, one_line(msg))
