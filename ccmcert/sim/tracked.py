"""Rollouts of the tracking law u = u_d(t) + pi(x) - pi(x_d(t)) from starts in a certified tube
(ccmcert.track.tracking), each checked at every step against the certified bound
|x(t) - x_d(t)|_M <= r(t) and the input limits (docs/tracking.md).

The starts are x_d(t0) + delta with |delta|_M <= r0: half on the tube's edge |delta|_M = r0 (where
the bound is tightest), half inside. RK4 with a fixed step (`tracking_step` unless given); the
bound check allows REL_TOL of r(t) and the step-doubling estimate of the integration error (made
every DOUBLING_EVERY steps and at the samples kept), as `simulate` does. A start that breaks the bound or an input limit makes the run not ok: the
certificate would be wrong.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np
import torch

from ccmcert.errors import ConfigError
from ccmcert.run import NullProgress
from ccmcert.sim.simulate import ABS_TOL, MAX_SAMPLES, MAX_STEPS, REL_TOL, default_step

DTYPE = torch.float64
DOUBLING_EVERY = 10   # steps between step-doubling error estimates (each one the slack until the next)
UNBOUNDED_START = 1.0  # the starts' M-distance where the tube's r0 is unbounded (a global certificate)


@dataclass(frozen=True)
class TrackedRun:
    """Sampled rollouts (at most MAX_SAMPLES times) and what the checks found at every step."""

    t: np.ndarray            # (T,)
    x: np.ndarray            # (N, T, n)
    u: np.ndarray            # (N, T, m)
    x_d: np.ndarray          # (T, n)
    u_d: np.ndarray          # (T, m)
    error: np.ndarray        # (N, T) |x - x_d|_M
    bound: np.ndarray        # (T,) r(t)
    dt: float
    worst_ratio: float       # max over runs and steps of |x - x_d|_M / r(t)
    broke_bound: list = field(default_factory=list)   # (run, t) where the bound first failed
    broke_limits: list = field(default_factory=list)  # (run, t) where an input first left U
    limits: list | None = None
    states: tuple = ()
    inputs: tuple = ()
    path_states: tuple | None = None

    @property
    def ok(self) -> bool:
        return not self.broke_bound and not self.broke_limits

    def to_dict(self) -> dict:
        return {"ok": self.ok, "starts": int(self.x.shape[0]), "dt": self.dt, "worst_ratio": self.worst_ratio,
                "broke_bound": self.broke_bound, "broke_limits": self.broke_limits,
                "final_error_max": float(self.error[:, -1].max()), "final_bound": float(self.bound[-1])}


def tube_starts(M: torch.Tensor, centre: torch.Tensor, r0: float, N: int, seed: int) -> torch.Tensor:
    """N states with |x - centre|_M <= r0: the first half on the edge, the rest uniform inside."""
    gen = torch.Generator().manual_seed(seed)
    n = centre.numel()
    z = torch.randn(N, n, generator=gen, dtype=DTYPE)
    z = z / z.norm(dim=1, keepdim=True)
    radius = torch.rand(N, 1, generator=gen, dtype=DTYPE) ** (1.0 / n)
    radius[: (N + 1) // 2] = 1.0 - 1e-9
    L = torch.linalg.cholesky(M)
    delta = torch.linalg.solve_triangular(L.T, (z * radius).T, upper=True).T  # |delta|_M = |z| radius
    return centre + r0 * delta


def _m_norm(M: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
    return torch.einsum("bi,ij,bj->b", d, M, d).clamp(min=0.0).sqrt()


class _Law:
    """The right-hand side of the tracking loop and its inputs, with x_d, u_d and u_d - pi(x_d)
    computed once on the quarter-step grid t0 + j h / 4 (every time RK4 and its step doubling use)."""

    def __init__(self, cert, ref, p: torch.Tensor | None, h: float, steps: int):
        self.plant, self.p, self.t0, self.q = cert.system.plant, p, ref.t0, h / 4.0
        self.pi = cert.controller.frozen()
        t = ref.t0 + self.q * torch.arange(4 * steps + 1, dtype=DTYPE)
        with torch.no_grad():
            self.xd, self.ud = ref.at(t)
            self.v = self.ud - self.pi(self.xd)

    def index(self, t: float) -> int:
        return int(round((t - self.t0) / self.q))

    def inputs(self, t: float, x: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return self.v[self.index(t)] + self.pi(x)

    def __call__(self, t: float, x: torch.Tensor) -> torch.Tensor:
        return self.plant.closed_loop(x, self.inputs(t, x), self.p)


def _step(law: _Law, t: float, x: torch.Tensor, h: float) -> torch.Tensor:
    k1 = law(t, x)
    k2 = law(t + 0.5 * h, x + 0.5 * h * k1)
    k3 = law(t + 0.5 * h, x + 0.5 * h * k2)
    k4 = law(t + h, x + h * k3)
    return x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def tracking_step(cert) -> float:
    """1 / (largest |eigenvalue| of the linearized closed loop at x*), as 1-2-5, <= 0.01: RK4 is
    stable to 2.78 / |lambda|, and the tracking error's fast modes die out at once."""
    return min(0.01, 10.0 * default_step(cert, {"nn": cert.controller}))


def _grid(cert, ref, dt: float | None) -> tuple[float, int]:
    h = dt if dt is not None else tracking_step(cert)
    if not (math.isfinite(h) and h > 0):
        raise ConfigError(f"--dt {h}: must be a positive number")
    steps = max(1, math.ceil((ref.tf - ref.t0) / h - 1e-9))
    if steps > MAX_STEPS:
        raise ConfigError(f"{steps} steps of {h:g} over [{ref.t0:g}, {ref.tf:g}]: more than {MAX_STEPS}; give a larger --dt")
    return (ref.tf - ref.t0) / steps, steps


def simulate_tracking(cert, ref, tube, n: int = 50, seed: int = 0, dt: float | None = None,
                      p: torch.Tensor | None = None, progress=None) -> TrackedRun:
    """n rollouts of the tracking law from starts in the tube (module docstring)."""
    progress = progress or NullProgress()
    if tube.r0 is None:
        raise ConfigError(f"the reference {ref.name} has no certified tube: {tube.reason}")
    M = torch.tensor(tube.metric, dtype=DTYPE)
    if not math.isfinite(tube.r0):  # every start is certified: check these against their own bound
        tube = dataclasses.replace(tube, r0=UNBOUNDED_START)
    xd0, _ = ref.at(torch.tensor([ref.t0], dtype=DTYPE))
    x = tube_starts(M, xd0[0], tube.r0, n, seed)
    h, steps = _grid(cert, ref, dt)
    law = _Law(cert, ref, None if p is None else p.expand(n, -1), h, steps)
    keep = set(np.linspace(0, steps, min(steps + 1, MAX_SAMPLES)).round().astype(int).tolist())
    rec = _Record(cert, tube, M, n)
    err = torch.zeros(n, dtype=DTYPE)
    rec.check(0, ref.t0, x, law, err, True)
    scale = math.sqrt(float(torch.linalg.eigvalsh(M)[-1]))
    progress.start(total=steps, description="tracking")
    for k in range(1, steps + 1):
        t = ref.t0 + (k - 1) * h
        x_new = _step(law, t, x, h)
        if k in keep or k % DOUBLING_EVERY == 0:  # the step-doubling estimate, in M-norm
            half = _step(law, t + 0.5 * h, _step(law, t, x, 0.5 * h), 0.5 * h)
            err = (x_new - half).norm(dim=1) / 15.0 * scale
        x = x_new
        rec.check(k, ref.t0 + k * h, x, law, err, k in keep)
        if k % 200 == 0:
            progress.update(completed=k)
    progress.stop()
    return rec.result(ref, h)


class _Record:
    """The checks at every step and the samples kept."""

    def __init__(self, cert, tube, M: torch.Tensor, n: int):
        self.cert, self.tube, self.M = cert, tube, M
        self.U = cert.input_bounds
        self.bound_at = [None] * n
        self.limit_at = [None] * n
        self.worst = 0.0
        self.samples: list = []

    def check(self, k: int, t: float, x: torch.Tensor, law: _Law, err: torch.Tensor, keep: bool) -> None:
        j = law.index(t)
        xd, ud = law.xd[j:j + 1], law.ud[j:j + 1]
        e = _m_norm(self.M, x - xd)
        r = float(self.tube.radius(torch.tensor([t], dtype=DTYPE))[0])
        self.worst = max(self.worst, float((e / r).max()) if r > 0 else 0.0)
        over = e > r * (1 + REL_TOL) + err + ABS_TOL
        u = law.inputs(t, x)
        out = torch.zeros_like(over)
        if self.U is not None:
            tol = REL_TOL * (1 + self.U.abs().clamp(max=1e300))
            out = ((u < self.U[:, 0] - tol[:, 0]) | (u > self.U[:, 1] + tol[:, 1])).any(-1)
        for i in torch.nonzero(over).flatten().tolist():
            self.bound_at[i] = self.bound_at[i] if self.bound_at[i] is not None else t
        for i in torch.nonzero(out).flatten().tolist():
            self.limit_at[i] = self.limit_at[i] if self.limit_at[i] is not None else t
        if keep:
            self.samples.append((t, x.clone(), u.clone(), xd[0], ud[0], e, r))

    def result(self, ref, h: float) -> TrackedRun:
        t = np.array([s[0] for s in self.samples])
        spec = self.cert.system
        U = None if self.U is None else self.U.tolist()
        return TrackedRun(t, torch.stack([s[1] for s in self.samples], 1).numpy(),
                          torch.stack([s[2] for s in self.samples], 1).numpy(),
                          torch.stack([s[3] for s in self.samples]).numpy(), torch.stack([s[4] for s in self.samples]).numpy(),
                          torch.stack([s[5] for s in self.samples], 1).numpy(), np.array([s[6] for s in self.samples]),
                          h, self.worst, [(i, a) for i, a in enumerate(self.bound_at) if a is not None],
                          [(i, a) for i, a in enumerate(self.limit_at) if a is not None], U, spec.states, spec.inputs,
                          ref.path_states)
