"""Closed-loop rollouts of a certificate's controller, and baselines (the figures are in figures.py).

`simulate` integrates the TRUE dynamics xdot = f(x) + g u(x) in float64 from a batch of
initial states and checks, along every trajectory that starts in the certified region,
the claim of docs/theory.md, section 6:

    |x(t) - x*| <= sqrt(m+/m-) exp(-rho t) |x(0) - x*|

(and, for a constant metric, the sharper |x(t) - x*|_M <= exp(-rho t) |x(0) - x*|_M).
A start in the region whose trajectory breaks it is a counterexample to the certificate.

Integrator: classical fixed-step RK4 with step dt; a companion RK4 run with step 2 dt
from the same states gives the error estimate e(t) = |x_dt(t) - x_2dt(t)|, which for a
fourth-order method over-estimates the error of the dt solution about 15-fold. The
bound is checked at every step time with tolerance 1e-6 relative + e(t) + 1e-12.

With `parameters="sampled"` (`--parameters sampled`) each start runs at its own value of the
uncertain parameters (the box's corners first, then uniform); the claim checked is the same
(its equilibrium offset holds for every value of the box).

With `disturbance=True` (`--disturbance`) the system file's disturbance E w, |w| <= w_bar, acts
at its bound in the direction that pushes |x - x*|_M up fastest, w = w_bar E'M d / |E'M d|
(d = x - x*: the worst case of the tube's argument, ccmcert.region.tube), and the claim checked is the
tube's: |x(t) - x*|_M <= exp(-rho t) |x(0) - x*|_M + the tube radius.

Baselines: `lqr`, u = u* - K (x - x*) with K from the (unshifted) Riccati equation of the
linearization at x* (Q, R from controller.lqr, else identity); `open-loop`, u = u*.

The library never prints: it returns dataclasses, and progress goes to an injected object.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ccmcert.run import NullProgress
from ccmcert.region.region import region_of_attraction
from ccmcert.design import lqr
from ccmcert.errors import ConfigError

DTYPE = torch.float64
CONTROLLERS = ("nn", "lqr", "open-loop")
COMPARE = ("lqr", "open-loop", "none")
SOURCES = ("roa", "domain")
PARAMETERS = ("nominal", "sampled")
FIGURE_SUFFIXES = (".png", ".svg", ".pdf")
DIVERGED_NORM = 1e6            # |x| above this (or NaN) stops a trajectory as diverged
REL_TOL, ABS_TOL = 1e-6, 1e-12  # slack of the bound check, on top of the integration error estimate
CONVERGED_FRACTION = 1e-2      # converged: |x(T) - x*| <= 1% of |x(0) - x*| (and not diverged)
UNBOUNDED_RADIUS = 10.0        # sampling radius around x* where the domain is unbounded
GLOBAL_RADIUS = 100.0          # the farthest start from x* where the certified region is unbounded (global)
MAX_SAMPLES = 1000             # stored samples per trajectory (the checks use every step)
MAX_STEPS = 2_000_000


# ------------------------------------------------------------------ results


@dataclass(frozen=True)
class Trajectory:
    """One rollout. `x`, `u` are NaN after a divergence; distances are Euclidean."""

    index: int
    controller: str                # nn | lqr | open-loop
    x0: list
    t: np.ndarray                  # (S,) stored sample times
    x: np.ndarray                  # (S, n)
    u: np.ndarray                  # (S, m)
    started_in_domain: bool
    started_in_region: bool
    initial_distance: float
    final_distance: float          # inf if diverged
    diverged: bool
    diverged_at: float | None
    stayed_in_domain: bool
    left_domain_at: float | None
    converged: bool
    decay_rate: float | None       # -slope of a least-squares fit of log|x - x*| over the tail
    mean_rate: float | None        # (log|x0 - x*| - log|x(T) - x*|) / T over the same window
    bound_held: bool | None        # None: no certified region to check against
    bound_ratio: float | None      # max_t |x(t) - x*| / (sqrt(m+/m-) exp(-rho t) |x0 - x*|)
    bound_violated_at: float | None
    metric_bound_held: bool | None  # constant metric only: the M-norm decays like exp(-rho t)
    error_estimate: float          # max_t |x_dt(t) - x_2dt(t)|

    @property
    def violates_certificate(self) -> bool:
        """A certified start whose trajectory breaks the certified claim."""
        if self.controller != "nn" or not self.started_in_region:
            return False
        return (self.bound_held is False or self.metric_bound_held is False or self.diverged
                or not self.stayed_in_domain)

    def summary(self) -> dict:
        keys = ("index", "controller", "x0", "started_in_domain", "started_in_region", "initial_distance",
                "final_distance", "diverged", "diverged_at", "stayed_in_domain", "left_domain_at", "converged",
                "decay_rate", "mean_rate", "bound_held", "bound_ratio", "bound_violated_at", "metric_bound_held",
                "error_estimate")
        d = {k: getattr(self, k) for k in keys}
        d["violates_certificate"] = self.violates_certificate
        return d


@dataclass(frozen=True)
class SimulationResult:
    system: str
    states: tuple
    inputs: tuple
    x_star: list
    u_star: list
    domain: list
    verdict: str
    rate: float | None             # rho of the certified bound (None: no certified region)
    overshoot: float | None        # sqrt(m+/m-)
    region: dict | None
    sampled_from: str
    t_final: float
    dt: float
    steps: int
    integrator: str
    compare: str
    trajectories: list             # the NN closed loop, one per start
    baseline: list                 # the baseline from the same starts (empty for compare none)
    baseline_gain: list | None
    warnings: list = field(default_factory=list)
    seconds: float = 0.0
    disturbance: dict | None = None  # the certified tube the runs were checked against (ccmcert.region.tube)
    parameter_values: dict | None = None  # uncertain parameter -> its value per start (None: nominal)

    @property
    def violations(self) -> list:
        return [tr for tr in self.trajectories if tr.violates_certificate]

    @property
    def ok(self) -> bool:
        return not self.violations

    def to_dict(self) -> dict:
        return {"system": self.system, "states": list(self.states), "inputs": list(self.inputs),
                "x_star": self.x_star, "u_star": self.u_star, "domain": self.domain, "verdict": self.verdict,
                "rate": self.rate, "overshoot": self.overshoot, "region": self.region,
                "sampled_from": self.sampled_from, "t_final": self.t_final, "dt": self.dt, "steps": self.steps,
                "integrator": self.integrator, "compare": self.compare, "baseline_gain": self.baseline_gain,
                "trajectories": [t.summary() for t in self.trajectories],
                "baseline": [t.summary() for t in self.baseline],
                "violations": [t.index for t in self.violations], "ok": self.ok,
                "warnings": self.warnings, "seconds": self.seconds, "disturbance": self.disturbance,
                "parameter_values": self.parameter_values}


# --------------------------------------------------------------- baselines


def lqr_gain(cert) -> np.ndarray:
    """K of the plain LQR u = u* - K (x - x*) for the linearization at x* (unshifted)."""
    try:
        return lqr.plain_gain(cert.system)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise ConfigError(f"--compare lqr: the linearization at x* is not stabilizable ({exc})") from None


def _controllers(cert, compare: str) -> tuple[dict, list | None]:
    dyn = cert.system.plant
    x_star, u_star = dyn.x_star, dyn.u_star
    ctrls = {"nn": cert.controller.frozen()}
    gain = None
    if compare == "lqr":
        K = torch.tensor(lqr_gain(cert), dtype=DTYPE)
        gain = K.tolist()
        ctrls["lqr"] = lambda x: u_star - (x - x_star) @ K.T
    elif compare == "open-loop":
        ctrls["open-loop"] = lambda x: u_star.expand(x.shape[0], -1).clone()
    return {name: _saturated(dyn, c) for name, c in ctrls.items()}, gain


def _saturated(plant, ctrl):
    """The controller as the actuator applies it: clipped to the system's input_bounds (where it
    has them), so rollouts are those of the saturating plant the certificate speaks about."""
    if plant.input_bounds is None:
        return ctrl
    return lambda x: plant.saturate(ctrl(x))


# ------------------------------------------------------- initial conditions


def _directions(n: int, N: int, gen: torch.Generator) -> torch.Tensor:
    """N uniform unit vectors (N, n)."""
    z = torch.randn(N, n, generator=gen, dtype=DTYPE)
    return z / z.norm(dim=1, keepdim=True).clamp(min=1e-300)


def _sample_ball(n: int, N: int, gen: torch.Generator) -> torch.Tensor:
    """Uniform in the unit ball (N, n)."""
    return _directions(n, N, gen) * torch.rand(N, 1, generator=gen, dtype=DTYPE) ** (1.0 / n)


def _far_starts(n: int, N: int, gen: torch.Generator) -> torch.Tensor:
    """N offsets in uniform directions at distances log-uniform in [1, GLOBAL_RADIUS], the first
    at GLOBAL_RADIUS: a global certificate is tried far from x*."""
    z = _directions(n, N, gen)
    r = GLOBAL_RADIUS ** torch.rand(N, 1, generator=gen, dtype=DTYPE)
    r[:1] = GLOBAL_RADIUS
    return z * r


def sample_starts(cert, N: int, source: str, seed: int) -> tuple[torch.Tensor, str, list]:
    """N initial states from the certified region (the ellipsoid if there is one, else the
    ball) or from the domain box; returns (x0, description, warnings)."""
    gen = torch.Generator().manual_seed(seed)
    dom, xs = cert.domain, cert.x_star
    n = xs.shape[0]
    roa = cert.record.roa
    warnings = []
    if source == "roa" and roa is None:
        warnings.append(f"the certificate is not certified (verdict {cert.verdict}): it has no certified region, "
                        "so the initial states are sampled from the domain instead")
        source = "domain"
    if source == "roa":
        region = cert.region_of_attraction  # the recorded sizes about the certificate's own x* and M
        z = _sample_ball(n, N, gen) * (1.0 - 1e-9)  # stay strictly inside the closed region
        if region.matrix is not None and math.isfinite(region.level):
            Linv_T = torch.linalg.inv(torch.linalg.cholesky(region.matrix)).T  # d = sqrt(c) L^{-T} z: d'Md = c|z|^2
            return xs + math.sqrt(region.level) * z @ Linv_T.T, \
                f"uniform in the certified M-ellipsoid (x-x*)'M(x-x*) <= {region.level:.4g}", warnings
        R = region.ball_radius
        if math.isfinite(R):
            return xs + R * z, f"uniform in the certified ball |x-x*| <= {R:.4g}", warnings
        return xs + _far_starts(n, N, gen), (f"uniform directions at |x-x*| from 1 to {GLOBAL_RADIUS:g} (log-uniform, "
                                            f"the first at {GLOBAL_RADIUS:g}; the certified region is unbounded)"), warnings
    lo, hi = dom[:, 0], dom[:, 1]
    lo = torch.where(torch.isfinite(lo), lo, xs - UNBOUNDED_RADIUS)
    hi = torch.where(torch.isfinite(hi), hi, xs + UNBOUNDED_RADIUS)
    u = torch.rand(N, n, generator=gen, dtype=DTYPE)
    desc = "uniform in the domain box" + ("" if bool(torch.isfinite(dom).all())
                                          else f" (unbounded sides: x* +- {UNBOUNDED_RADIUS:g})")
    return lo + u * (hi - lo), desc, warnings


# ---------------------------------------------------------------- integrator


def _nice_step(h: float) -> float:
    """The largest of 1, 2, 5 x 10^k not above h."""
    e = math.floor(math.log10(h))
    for c in (5.0, 2.0, 1.0):
        if c * 10.0**e <= h * (1 + 1e-12):
            return c * 10.0**e
    return 10.0**e


def default_step(cert, ctrls: dict) -> float:
    """0.1 / (largest |eigenvalue| of the linearized closed loops at x*), as 1-2-5, <= 0.01."""
    dyn = cert.system.plant
    xs = dyn.x_star[None].clone().requires_grad_(True)
    A = dyn.jacobian(dyn.x_star[None])[0]
    lam = 1.0
    for ctrl in ctrls.values():
        J = torch.autograd.functional.jacobian(lambda x: ctrl(x)[0], xs)[:, 0, :]  # (m, n)
        with torch.no_grad():
            Ac = A + dyn.g @ J.detach() + dyn.input_jacobian(dyn.x_star[None], ctrl(dyn.x_star[None]))[0]
        ev = torch.linalg.eigvals(Ac)
        if bool(torch.isfinite(ev.abs()).all()):
            lam = max(lam, float(ev.abs().max()))
    return min(0.01, _nice_step(0.1 / lam))


def _rk4(rhs, x: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
    k1 = rhs(x)
    k2 = rhs(x + 0.5 * h * k1)
    k3 = rhs(x + 0.5 * h * k2)
    k4 = rhs(x + h * k3)
    return x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def _decay_rates(t: np.ndarray, d: np.ndarray, floor: float) -> tuple[float | None, float | None]:
    """Tail fit and endpoint rate of log d over the window where d is above round-off."""
    above = np.isfinite(d) & (d > floor)
    if not above[0]:
        return None, None
    stop = int(np.argmin(above)) if not above.all() else len(d)
    tw, dw = t[:stop], d[:stop]
    if len(tw) < 4 or tw[-1] <= 0:
        return None, None
    mean = float((math.log(dw[0]) - math.log(dw[-1])) / tw[-1])
    half = tw >= 0.5 * tw[-1]
    if half.sum() < 3:
        return mean, mean
    slope = np.polyfit(tw[half], np.log(dw[half]), 1)[0]
    return float(-slope), mean


# ---------------------------------------------------------------- simulate


def parse_point(text: str, n: int) -> list:
    """'a,b,...' -> n floats (the --x0 option)."""
    try:
        v = [float(s) for s in text.replace(" ", "").split(",") if s != ""]
    except ValueError:
        raise ConfigError(f"--x0 {text!r}: expected {n} comma-separated numbers") from None
    if len(v) != n or not all(math.isfinite(a) for a in v):
        raise ConfigError(f"--x0 {text!r}: expected {n} finite comma-separated numbers (one per state), got {len(v)}")
    return v


@dataclass(frozen=True)
class _Claim:
    """What the certificate claims along a trajectory from its region (module docstring), with
    the equilibrium offset the residual at x* allows (docs/theory.md, section 6.1)."""

    rate: float
    kappa: float
    offset: float
    offset_m: float
    m_upper: float
    metric_M: torch.Tensor | None  # the constant metric, for the sharper M-norm claim

    @classmethod
    def of(cls, cert, tube: dict | None = None) -> "_Claim | None":
        """The claim from the recorded region; under a disturbance, the tube's (ccmcert.region.tube)."""
        roa = cert.record.roa
        if not roa:
            return None
        rate = float(roa["rate"])
        M = cert.metric.fixed()
        offset = float(roa.get("equilibrium_offset", 0.0))
        offset_m = math.sqrt(float(roa["m_upper"])) * float(roa.get("equilibrium_residual", 0.0)) / rate
        offset_m = min(offset_m, float(roa.get("equilibrium_radius_M", math.inf)))
        if tube is not None:
            offset_m = float(tube["tube_radius_M"])
            offset = max(offset, offset_m / math.sqrt(float(roa["m_lower"])))
        return cls(rate, float(roa["overshoot"]), offset, offset_m, float(roa["m_upper"]),
                   None if M is None else M.detach())

    def mnorm(self, d: torch.Tensor) -> torch.Tensor:
        return torch.einsum("bi,ij,bj->b", d, self.metric_M, d).clamp(min=0).sqrt()


def _region_warnings(cert) -> list:
    """The claim checked is the file's recorded region (a false claim is what the rollouts are there
    to catch); where it differs from the one the weights give (ccmcert.region.region, as verify
    recomputes it), say so."""
    recorded = cert.record.roa
    if not recorded:
        return []
    loop = cert.loop()
    roa = region_of_attraction(loop, cert.domain, cert.x_star, loop.residual())
    if roa is None or not math.isclose(roa["ball_radius"], float(recorded.get("ball_radius", math.nan)), rel_tol=1e-6) \
            or float(recorded.get("rate", math.nan)) != cert.rho:
        return ["the file's recorded region of attraction differs from the one its weights give (ccmcert verify "
                "says so too): the recorded claim is what these rollouts check"]
    return []


def _initial_states(cert, x0, n, source: str, seed: int) -> tuple[torch.Tensor, str, list]:
    """The given starts and n sampled ones (20 by default without --x0)."""
    spec = cert.system
    given = [torch.tensor(p, dtype=DTYPE) for p in (x0 or [])]
    if any(p.shape != (spec.n,) for p in given):
        raise ConfigError(f"every initial state needs {spec.n} entries (one per state: {', '.join(spec.states)})")
    n_sample = (0 if given else 20) if n is None else n
    if n_sample < 0 or (n_sample == 0 and not given):
        raise ConfigError(f"--n {n}: need at least one initial state (give --n >= 1 or --x0)")
    starts = [torch.stack(given)] if given else []
    sampled_from, warnings = "given (--x0)" if given else "", []
    if n_sample:
        xs_s, desc, warnings = sample_starts(cert, n_sample, source, seed)
        starts.append(xs_s)
        sampled_from = f"{sampled_from} + {n_sample} {desc}" if given else f"{n_sample} {desc}"
    return torch.cat(starts), sampled_from, warnings


def _horizon(claim: _Claim | None, cert, t_final: float | None) -> float:
    """--t-final, by default the time of a certified 100-fold decrease, two digits, in 1..200 s."""
    if t_final is None:
        t_final = math.log(100.0 * claim.kappa) / claim.rate if claim else 10.0 / cert.rho
        unit = 10.0 ** (math.floor(math.log10(t_final)) - 1)  # round up to two significant digits
        t_final = min(200.0, max(1.0, math.ceil(t_final / unit - 1e-9) * unit))
    if not (math.isfinite(t_final) and t_final > 0):
        raise ConfigError(f"--t-final {t_final!r}: must be a positive number")
    return t_final


def _time_grid(cert, ctrls: dict, t_final: float, dt: float | None) -> tuple[float, int, float]:
    """The step h, an even number of steps (step doubling), and T at or just past the asked one."""
    h = default_step(cert, ctrls) if dt is None else dt
    if not (math.isfinite(h) and h > 0):
        raise ConfigError(f"--dt {dt!r}: must be a positive number")
    steps = 2 * max(1, math.ceil(t_final / (2.0 * h) - 1e-9))
    if steps > MAX_STEPS:
        raise ConfigError(f"--t-final {t_final:g} with dt = {h:g} needs {steps} steps (limit {MAX_STEPS}); "
                          "give a larger --dt or a smaller --t-final")
    return h, steps, steps * h


class _Checks:
    """Divergence, domain and certified-bound checks of every run along the integration."""

    def __init__(self, Xc: torch.Tensor, x_star: torch.Tensor, dom: torch.Tensor, claim: _Claim | None):
        B = Xc.shape[0]
        self.x_star, self.dom, self.claim = x_star, dom, claim
        self.d0 = (Xc - x_star).norm(dim=1)
        self.dm0 = claim.mnorm(Xc - x_star) if claim and claim.metric_M is not None else None
        self.scale_tol = ABS_TOL * (1.0 + float(x_star.norm()))
        self.alive = torch.ones(B, dtype=torch.bool)
        self.diverged_at = torch.full((B,), math.nan, dtype=DTYPE)
        self.left_at = torch.full((B,), math.nan, dtype=DTYPE)
        self.left_at[~self._inside(Xc)] = 0.0
        self.viol_at = torch.full((B,), math.nan, dtype=DTYPE)
        self.mviol = torch.zeros(B, dtype=torch.bool)
        self.ratio = torch.zeros(B, dtype=DTYPE)

    def _inside(self, x: torch.Tensor) -> torch.Tensor:
        return ((x >= self.dom[:, 0]) & (x <= self.dom[:, 1])).all(1)

    def __call__(self, x: torch.Tensor, t: float, e: torch.Tensor) -> bool:
        """Check the states x at time t with error estimate e; True where a run newly diverged."""
        bad = self.alive & (~torch.isfinite(x).all(1) | (x.norm(dim=1) > DIVERGED_NORM))
        self.diverged_at[bad] = t
        self.alive = self.alive & ~bad
        out = self.alive & ~self._inside(x) & torch.isnan(self.left_at)
        self.left_at[out] = t
        if self.claim:
            self._bound(x, t, torch.where(torch.isfinite(e), e, torch.zeros_like(e)))
        return bool(bad.any())

    def _bound(self, x: torch.Tensor, t: float, e0: torch.Tensor) -> None:
        c, alive = self.claim, self.alive
        d = (x - self.x_star).norm(dim=1)
        env = c.kappa * math.exp(-c.rate * t) * self.d0 + c.offset
        over = alive & (d > env * (1 + REL_TOL) + e0 + self.scale_tol) & torch.isnan(self.viol_at)
        self.viol_at[over] = t
        r = torch.where(env > 0, d / env.clamp(min=1e-300), torch.zeros_like(d))
        self.ratio.copy_(torch.where(alive, torch.maximum(self.ratio, r), self.ratio))
        if c.metric_M is not None:
            envm = math.exp(-c.rate * t) * self.dm0 + c.offset_m
            slack = envm * REL_TOL + e0 * math.sqrt(c.m_upper) + self.scale_tol
            self.mviol.copy_(self.mviol | (alive & (c.mnorm(x - self.x_star) > envm + slack)))


@dataclass
class _Samples:
    """The stored samples: every `stride` steps, the end, and the last finite state of a run that diverges."""

    stride: int
    t: list
    x: list
    stored: set = field(default_factory=lambda: {0})

    def add(self, k: int, xk: torch.Tensor, tk: float, diverged_at: torch.Tensor) -> None:
        if k in self.stored:
            return
        self.stored.add(k)
        xk = xk.clone()
        xk[torch.isfinite(diverged_at) & (diverged_at <= tk)] = math.nan
        self.t.append(tk)
        self.x.append(xk)


def _disturbance_push(cert):
    """x -> E w with |w| = w_bar in the direction of E'M (x - x*) (module docstring)."""
    d, M = cert.disturbance, cert.metric.fixed().detach()
    E, w, xs = d["matrix"], d["bound"], cert.system.plant.x_star

    def push(x):
        v = (x - xs) @ M @ E  # (B, q): (E' M d)'
        return w * (v / v.norm(dim=1, keepdim=True).clamp(min=1e-12)) @ E.T
    return push


def _right_hand_sides(cert, ctrls: dict, names: list, groups: list, B: int, push=None, P=None):
    """xdot for the main runs, and for the main and companion runs stacked (plus the
    disturbance push(x), where given; with the parameters P[i] for start i, where given)."""
    plant, m = cert.system.plant, cert.system.m

    def rhs_for(idx_groups):
        def rhs(x):
            u = torch.empty(x.shape[0], m, dtype=DTYPE)
            for k, idx in idx_groups:
                u[idx] = ctrls[names[k]](x[idx])
            p = None if P is None else P[torch.arange(x.shape[0]) % P.shape[0]]  # rows: controller, then start
            xdot = plant.closed_loop(x, u, p)
            return xdot if push is None else xdot + push(x)
        return rhs
    C = len(names)
    return rhs_for([(k, groups[k]) for k in range(C)]), rhs_for([(k, torch.cat([groups[k], groups[k] + B])) for k in range(C)])


def _integrate(cert, rhs_main, rhs_both, Xc: torch.Tensor, h: float, steps: int, checks: _Checks, progress):
    """RK4 with step h and its companion with step 2h from the same states (step doubling):
    returns the samples and the largest error estimate per run (and where it was not finite)."""
    B = Xc.shape[0]
    x_star = cert.system.plant.x_star
    hh = torch.cat([torch.full((B, 1), h, dtype=DTYPE), torch.full((B, 1), 2 * h, dtype=DTYPE)])
    samples = _Samples(max(1, math.ceil(steps / MAX_SAMPLES)), [0.0], [Xc.clone()])
    err_max, err_nan = torch.zeros(B, dtype=DTYPE), torch.zeros(B, dtype=torch.bool)
    x, xc, e_prev = Xc.clone(), Xc.clone(), torch.zeros(B, dtype=DTYPE)
    progress.start(float(steps), "simulating")
    with torch.no_grad():
        for j in range(steps // 2):
            both = _rk4(rhs_both, torch.cat([x, xc]), hh)
            x_mid, xc = both[:B], both[B:]
            x_new = _rk4(rhs_main, x_mid, torch.tensor(h, dtype=DTYPE))
            e = (x_new - xc).norm(dim=1)
            err_nan |= checks.alive & ~torch.isfinite(e) & torch.isfinite(x_new).all(1)
            err_max.copy_(torch.where(checks.alive & torch.isfinite(e), torch.maximum(err_max, e), err_max))
            t0, t1, t2 = 2 * j * h, (2 * j + 1) * h, (2 * j + 2) * h
            div_mid = checks(x_mid, t1, torch.maximum(e_prev, e))
            checks(x_new, t2, e)
            if div_mid:  # a trajectory that diverges keeps its last finite state among the samples
                samples.add(2 * j, x, t0, checks.diverged_at)
            for k, xk, tk, force in ((2 * j + 1, x_mid, t1, div_mid), (2 * j + 2, x_new, t2, False)):
                if force or k % samples.stride == 0 or k == steps:
                    samples.add(k, xk, tk, checks.diverged_at)
            # freeze stopped rows at x* so they stay finite; their samples are NaN
            dead = ~checks.alive
            x = torch.where(dead[:, None], x_star, x_new)
            xc = torch.where(dead[:, None] | ~torch.isfinite(xc).all(1, keepdim=True), x, xc)
            e_prev = torch.where(torch.isfinite(e), e, torch.zeros_like(e))
            if j % 50 == 0:
                progress.update(float(2 * j + 2))
    progress.stop()
    return samples, err_max, err_nan


def _inputs(XS: torch.Tensor, ctrls: dict, names: list, groups: list, N: int, m: int) -> torch.Tensor:
    """u along the stored samples (NaN after a divergence)."""
    U = torch.full((XS.shape[0], XS.shape[1], m), math.nan, dtype=DTYPE)
    with torch.no_grad():
        for k, name in enumerate(names):
            xk = XS[:, groups[k]].reshape(-1, XS.shape[-1])
            ok = torch.isfinite(xk).all(1)
            uk = torch.full((xk.shape[0], m), math.nan, dtype=DTYPE)
            if bool(ok.any()):
                uk[ok] = ctrls[name](xk[ok])
            U[:, groups[k]] = uk.reshape(XS.shape[0], N, m)
    return U


def _trajectory(i: int, b: int, name: str, X0, T, XS, U, checks: _Checks, err_max, in_domain, in_region_, claim) -> Trajectory:
    x_star = checks.x_star
    floor = 1e-9 * (1.0 + float(x_star.norm()))
    xb = XS[:, b]
    dist = np.linalg.norm(xb - x_star.numpy(), axis=1)
    div = bool(torch.isfinite(checks.diverged_at[b]))
    dfin = math.inf if div else float(dist[-1])
    rate_tail, rate_mean = _decay_rates(T, dist, floor)
    d0, viol, left = float(checks.d0[b]), checks.viol_at[b], checks.left_at[b]
    certified = claim is not None
    return Trajectory(
        index=i, controller=name, x0=X0[i].tolist(), t=T, x=xb, u=U[:, b],
        started_in_domain=bool(in_domain[i]), started_in_region=bool(in_region_[i]),
        initial_distance=d0, final_distance=dfin, diverged=div,
        diverged_at=float(checks.diverged_at[b]) if div else None,
        stayed_in_domain=not bool(torch.isfinite(left)),
        left_domain_at=float(left) if bool(torch.isfinite(left)) else None,
        converged=(not div) and dfin <= CONVERGED_FRACTION * d0 + floor,
        decay_rate=rate_tail, mean_rate=rate_mean,
        bound_held=(not div and not bool(torch.isfinite(viol))) if certified else None,
        bound_ratio=float(checks.ratio[b]) if certified and d0 > 0 else None,
        bound_violated_at=float(viol) if bool(torch.isfinite(viol)) else None,
        metric_bound_held=(not bool(checks.mviol[b]) and not div) if certified and claim.metric_M is not None else None,
        error_estimate=float(err_max[b]))


def _integration_warnings(checks: _Checks, err_max, err_nan, in_domain) -> tuple[list, float]:
    warnings = []
    if bool(err_nan.any()):
        warnings.append("the step-2dt companion run diverged where the dt run did not: no error estimate there; "
                        "try a smaller --dt")
    finite_rows = ~torch.isfinite(checks.diverged_at)  # a diverging run has no meaningful error estimate
    worst_err = float(err_max[finite_rows].max()) if bool(finite_rows.any()) else 0.0
    if worst_err > 1e-4 * (1.0 + float(checks.d0.max())):
        warnings.append(f"the integration error estimate reaches {worst_err:.3g}: use a smaller --dt")
    outside = [i for i in range(in_domain.shape[0]) if not bool(in_domain[i])]
    if outside:
        warnings.append(f"{len(outside)} initial state(s) lie outside the domain X: {outside}")
    return warnings, worst_err


def _tube(cert, disturbance: bool) -> tuple[dict | None, list]:
    """The recorded tube the disturbed runs are checked against, and warnings."""
    if not disturbance:
        return None, []
    if cert.disturbance is None:
        raise ConfigError("--disturbance: the system file declares no disturbance (key disturbance)")
    tube = (cert.record.roa or {}).get("disturbance")
    if tube is None or cert.metric.fixed() is None:
        raise ConfigError("--disturbance: the certificate states no tube (it needs a constant metric and an "
                          "ellipsoid region)")
    if not tube["fits"]:
        why = (f"the disturbance bound {tube['bound']:g} is above the largest the region tolerates "
               f"({tube['w_max']:.4g}): the tube does not fit, so trajectories are not checked against it")
        return tube, [why]
    return tube, []


def _parameter_values(cert, parameters: str, N: int, seed: int) -> torch.Tensor | None:
    """The uncertain parameters of each start: None (nominal), or sampled in the box, corners first."""
    if parameters not in PARAMETERS:
        raise ConfigError(f"--parameters {parameters!r}: allowed: {', '.join(PARAMETERS)}")
    plant = cert.system.plant
    if parameters == "nominal" or not plant.uncertain:
        return None
    return plant.sample_parameters(N, torch.Generator().manual_seed(seed + 7))


def simulate(cert, x0: list | None = None, n: int | None = None, source: str = "roa",
             t_final: float | None = None, compare: str = "none", seed: int = 0, dt: float | None = None,
             progress=None, disturbance: bool = False, parameters: str = "nominal") -> SimulationResult:
    """Roll out the certificate's closed loop (and a baseline) from given and/or sampled
    initial states, under the file's disturbance with `disturbance`, at the nominal
    parameters or (`parameters="sampled"`) at a value of the parameter box per start; check
    the certified bound along each (module docstring)."""
    progress = progress or NullProgress()
    t_start = time.time()
    if source not in SOURCES:
        raise ConfigError(f"--from {source!r}: allowed: {', '.join(SOURCES)}")
    if compare not in COMPARE:
        raise ConfigError(f"--compare {compare!r}: allowed: {', '.join(COMPARE)}")
    spec, plant = cert.system, cert.system.plant
    X0, sampled_from, warnings = _initial_states(cert, x0, n, source, seed)
    tube, tube_warnings = _tube(cert, disturbance)
    warnings = _region_warnings(cert) + tube_warnings + warnings
    claim = None if tube is not None and not tube["fits"] else _Claim.of(cert, tube)
    N, roa = X0.shape[0], cert.record.roa
    t_final = _horizon(claim, cert, t_final)
    ctrls, gain = _controllers(cert, compare)
    h, steps, t_final = _time_grid(cert, ctrls, t_final, dt)
    names = list(ctrls)
    groups = [torch.arange(k * N, (k + 1) * N) for k in range(len(names))]
    Xc = X0.repeat(len(names), 1)  # rows: controller-major, then start
    push = _disturbance_push(cert) if tube is not None else None
    P = _parameter_values(cert, parameters, N, seed)
    rhs_main, rhs_both = _right_hand_sides(cert, ctrls, names, groups, Xc.shape[0], push, P)
    checks = _Checks(Xc, plant.x_star, cert.domain, claim)
    samples, err_max, err_nan = _integrate(cert, rhs_main, rhs_both, Xc, h, steps, checks, progress)
    T, XS = np.array(samples.t), torch.stack(samples.x)  # (S,), (S, B, n)
    U = _inputs(XS, ctrls, names, groups, N, spec.m).numpy()
    XS = XS.numpy()
    in_domain = ((X0 >= cert.domain[:, 0]) & (X0 <= cert.domain[:, 1])).all(1)
    region = cert.region_of_attraction
    in_reg = region.contains(X0) if region is not None else torch.zeros(N, dtype=torch.bool)
    trajs = {name: [_trajectory(i, k * N + i, name, X0, T, XS, U, checks, err_max, in_domain, in_reg, claim)
                    for i in range(N)] for k, name in enumerate(names)}
    more, worst_err = _integration_warnings(checks, err_max, err_nan, in_domain)
    integrator = (f"fixed-step RK4, dt = {h:.4g} s, {steps} steps to T = {t_final:g} s; error estimate "
                  f"|x_dt - x_2dt| by step doubling (max {worst_err:.2g} over the runs that did not diverge)")
    return SimulationResult(
        system=spec.name, states=spec.states, inputs=spec.inputs, x_star=plant.x_star.tolist(),
        u_star=plant.u_star.tolist(), domain=cert.domain.tolist(), verdict=cert.verdict,
        rate=claim.rate if claim else None, overshoot=claim.kappa if claim else None, region=roa,
        sampled_from=sampled_from, t_final=float(t_final), dt=h, steps=steps, integrator=integrator,
        compare=compare, trajectories=trajs["nn"], baseline=trajs[names[1]] if len(names) > 1 else [],
        baseline_gain=gain, warnings=warnings + more, seconds=time.time() - t_start, disturbance=tube,
        parameter_values=None if P is None else {k: P[:, j].tolist() for j, k in enumerate(plant.parameters)})


# ---------------------------------------------------------------------- CSV


def write_csv(result: SimulationResult, path: str | Path) -> int:
    """Columns traj, controller, t, x_1..x_n, u_1..u_m; rows after a divergence are left
    out. Returns the number of data rows."""
    n, m = len(result.states), len(result.inputs)
    rows = 0
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(["traj", "controller", "t"] + [f"x_{i + 1}" for i in range(n)] + [f"u_{j + 1}" for j in range(m)])
        for tr in result.trajectories + result.baseline:
            ok = np.isfinite(tr.x).all(1)
            for s in np.nonzero(ok)[0]:
                w.writerow([tr.index, tr.controller, repr(float(tr.t[s]))] + [repr(float(v)) for v in tr.x[s]]
                           + [repr(float(v)) for v in tr.u[s]])
                rows += 1
    return rows


@dataclass(frozen=True)
class RegionRollouts:
    """What saturated rollouts from points of an invariant region show (`region_rollouts`)."""

    starts: int
    left_region: int          # (start, step) pairs outside the region
    bound_ratio_max: float    # max |x(t) - x*|_M / (exp(-rho t) L(B)): must be <= 1
    input_over_limit_max: float  # max distance of pi(x(t)) past a limit: must be <= 0 (-inf without limits)
    final_max_abs: float      # max |x(T) - x*|

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def region_rollouts(cert, region, x: torch.Tensor, p: torch.Tensor | None = None, dt: float = 0.01,
                    T: float = 30.0) -> RegionRollouts:
    """RK4 of the saturating plant (u = clip_U(pi(x)), the parameters p or the nominal ones) from
    the points x (B, n) of an invariant region (ccmcert.region.invariant.InvariantRegion), checked
    at every step against the region's claim: inside it, within its bound, pi(x) inside U."""
    loop = cert.loop()
    plant, M, L0 = loop.plant, loop.metric.fixed().detach(), region.leaf_bound(x)
    U = None if cert.system.input_bounds is None else torch.as_tensor(cert.system.input_bounds, dtype=DTYPE)
    pp = None if p is None else p.expand(x.shape[0], -1)
    act = _saturated(plant, loop.controller)

    def rhs(y):
        with torch.no_grad():
            return plant.closed_loop(y, act(y), pp)

    left, ratio, over, h = 0, 0.0, -math.inf, torch.tensor(dt, dtype=DTYPE)
    for s in range(int(T / dt)):
        x = _rk4(rhs, x, h)
        left += int((~region.contains(x)).sum())
        e = x - region.frame.x_star
        dm = torch.einsum("bi,ij,bj->b", e, M, e).sqrt()
        ratio = max(ratio, float((dm / (math.exp(-loop.rho * (s + 1) * dt) * L0)).max()))
        if U is not None:
            with torch.no_grad():
                u = loop.controller(x)
            over = max(over, float(torch.maximum(U[:, 0] - u, u - U[:, 1]).max()))
    return RegionRollouts(int(x.shape[0]), left, ratio, over, float((x - region.frame.x_star).abs().max()))
