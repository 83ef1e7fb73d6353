"""The linear part of the controller and the warm start of the metric (controller.prestabilize):

- `lqr`: LQR on the linearization at x*, its Riccati metric (ccmcert.design.lqr);
- `lmi`: the robust linear feedback and constant metric of the contraction LMI on samples of
  the open-loop Jacobian over X (ccmcert.design.synthesis), the network starting at output zero, so
  that it only has to add what the linear controller lacks; LQR where the LMI is infeasible
  or the solver fails, with the reason;
- `auto` (the default): LQR first, kept where its linear controller alone is certified on X (no
  SDP is solved then); else the LMI design where it is feasible, and LQR; training keeps the
  first whose linear controller alone is certified on X, else the one certifying more of X;
- with actuator limits (input_bounds), `auto` and `lmi` try first the classical invariant
  ellipsoid: the largest ellipsoid (max log det W) that the robust feedback keeps invariant
  with |u_j - u*_j| <= ubar_j on it (synthesis.invariant_ellipsoid_lmi), and training keeps
  the candidate whose certified region under the limits is the largest;
- `none`: no linear part.

Either way the linear controller alone (network output zero) is put through the verifier on X:
the baseline every training report gives, so that a user sees what the network added.
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass, replace

import numpy as np
import torch

from ccmcert.design import lqr
from ccmcert.errors import ConfigError

DTYPE = torch.float64
BASELINE_MAX_BOXES = 20_000  # per BASELINE_TIME seconds
BASELINE_TIME = 30.0  # seconds the verifier may spend on the linear baseline, at least
BASELINE_TIME_MAX, BASELINE_SHARE = 60.0, 1 / 15  # a long run gives each baseline up to 1/15 of its time
PROBE_MAX_BOXES, PROBE_TIME = 2_000, 1.5  # auto's LQR-first probe: certified at once, or on to the LMI


@dataclass(frozen=True)
class Prestabilization:
    """What the controller's linear part is and where it came from."""

    kind: str                       # lmi | lqr | none: what was used
    K: torch.Tensor | None          # (m, n)
    M0: torch.Tensor | None         # the metric's warm start (n, n)
    zero_network: bool              # start the network at output zero
    message: str
    lmi: dict | None = None         # the LMI's margin, solver, time, where it was tried
    baseline: dict | None = None    # the linear controller alone on X (`with_baseline`)

    def summary(self) -> dict:
        return {"kind": self.kind, "message": self.message, "lmi": self.lmi, "baseline": self.baseline,
                "K": None if self.K is None else self.K.tolist()}


def _lqr(spec, message: str = "") -> Prestabilization:
    found = lqr.prestabilizing(spec, spec.certificate.rho)
    if found is None:
        return Prestabilization("none", None, None, False, (message + "; " if message else "") +
                                "LQR failed too (the linearization is not stabilizable): no linear part")
    K, M0 = found
    return Prestabilization("lqr", K, M0, False, message or "LQR on the linearization at x*, Riccati metric")


AUTO_MAX_STATES = 12  # the high-gain SDP's size limit (its timings: docs/performance.md, Constants)
SAMPLE_WORK = 12_800  # Jacobian samples x n^2 of the LMI (the grid is coarsened beyond it): an SDP's cost


def _budget(n: int) -> int:
    return max(4, SAMPLE_WORK // (n * n))


def _samples(spec):
    """The grid of synthesis.jacobian_samples with as many points per coordinate (5 to 2) as the
    budget allows, else random states of X."""
    from ccmcert.design import synthesis

    for points in (5, 4, 3, 2):
        try:
            samples = synthesis.jacobian_samples(spec, points=points)
        except ConfigError:  # the grid alone is over synthesis.MAX_SAMPLES
            continue
        if len(samples.A) <= _budget(spec.n):
            return samples
    return synthesis.random_samples(spec, _budget(spec.n))


def _input_matrices(spec, samples) -> np.ndarray:
    """B of the LMIs: g at each sample where g varies, else the constant g."""
    return samples.B if samples.B is not None else np.asarray(spec.g, dtype=float)


def _design(spec, samples):
    """The roundest metric with a scale-free margin of half the rate, else a tenth of it (the
    gain bounded, |Y|_F <= 1000); else the margin-maximising design (synthesis.py); the last
    result says why where none is feasible."""
    from ccmcert.design import synthesis

    B, rho = _input_matrices(spec, samples), spec.certificate.rho
    for extra in (0.5 * rho, 0.1 * rho):
        res = synthesis.conditioned_contraction_lmi(samples.A, B, rho, extra)
        if res.feasible:
            return res
    return synthesis.robust_contraction_lmi(samples.A, B, rho)


def high_gain(spec) -> Prestabilization | None:
    """The high-gain design (synthesis.high_gain_contraction_lmi: no gain bound; on a bounded X
    feasible wherever any controller is with a constant metric of cond <= 1000, up to a margin
    in the rate; docs/theory.md 8.3), which `auto` tries after the `candidates` where none of
    them certifies X alone: for a constant g, no input limits (its gains saturate any
    actuator) and a metric that starts from its M (not `identity`), at a margin of the rate,
    else a tenth of it; None where it does not apply or is infeasible on the samples."""
    from ccmcert.design import synthesis

    if (spec.controller.prestabilize != "auto" or spec.input_bounds is not None or spec.n > AUTO_MAX_STATES
            or not spec.metric_kind.learned):
        return None
    try:
        samples = _samples(spec)
        if samples.B is not None:
            return None
        rho = spec.certificate.rho
        for extra in (rho, 0.1 * rho):
            found = _lmi(spec, samples, lambda: synthesis.high_gain_contraction_lmi(samples.A, spec.g, rho, extra))
            if found.kind == "lmi":
                return found
    except (ImportError, ConfigError):  # no cvxpy, or no samples of df/dx
        return None
    return None


def _lmi(spec, samples, design=None) -> Prestabilization:
    t0 = time.perf_counter()
    res = _design(spec, samples) if design is None else design()
    info = {"feasible": res.feasible, "margin": res.margin, "samples": res.samples, "covers": samples.covers,
            "solver": res.solver, "seconds": time.perf_counter() - t0, "message": res.message,
            "cond_M": float(np.linalg.cond(res.M)) if res.M is not None else None}
    if not res.feasible:
        return replace(_lqr(spec, res.message), lmi=info)
    M0 = torch.tensor(res.M / np.linalg.eigvalsh(res.M)[0], dtype=DTYPE)  # scale free: lambda_min 1 >> eps
    return Prestabilization("lmi", torch.tensor(res.K, dtype=DTYPE), M0, True, res.message, lmi=info)


def _ellipsoid(spec, samples) -> Prestabilization | None:
    """The invariant-ellipsoid design under the input limits (module docstring), or None where
    it is infeasible (the reason is in the message of the design tried next)."""
    from ccmcert.design import synthesis

    t0 = time.perf_counter()
    half = synthesis.box_half_widths(spec.domain, spec.x_star)
    res = synthesis.invariant_ellipsoid_lmi(samples.A, _input_matrices(spec, samples), spec.certificate.rho,
                                            spec.u_star, spec.input_bounds, half)
    if not res.feasible:
        return None
    info = {"feasible": True, "design": "invariant ellipsoid", "volume": res.volume, "samples": len(samples.A),
            "covers": samples.covers, "solver": res.solver, "seconds": time.perf_counter() - t0,
            "message": res.message, "cond_M": float(np.linalg.cond(res.M))}
    M0 = torch.tensor(res.M / np.linalg.eigvalsh(res.M)[0], dtype=DTYPE)
    return Prestabilization("lmi", torch.tensor(res.K, dtype=DTYPE), M0, True, res.message, lmi=info)


def lqr_first(spec) -> Prestabilization:
    """Under `auto` without input limits, the design tried before any SDP: LQR, kept where its
    linear controller alone certifies X (why LQR first: docs/performance.md, Constants)."""
    return _lqr(spec, "auto tried LQR first: its linear controller alone certifies X, so no LMI design was solved")


def prestabilize(spec) -> Prestabilization:
    """The linear part named by controller.prestabilize (`auto`: the first of `candidates`)."""
    return candidates(spec)[0]


def candidates(spec) -> list[Prestabilization]:
    """The linear parts to try, best first: for `auto` the LMI design (where feasible) and LQR,
    of which training keeps the first whose linear controller alone certifies X, else the one
    that certifies more of it (`train`); for the others the one they name."""
    kind = spec.controller.prestabilize
    if kind == "none":
        return [Prestabilization("none", None, None, False, "no linear part (controller.prestabilize: none)")]
    if kind == "lqr":
        return [_lqr(spec)]
    if kind == "auto" and spec.n > AUTO_MAX_STATES:
        return [_lqr(spec, f"LQR (auto skips the LMI design above {AUTO_MAX_STATES} states, where its SDP takes tens "
                           "of seconds: controller.prestabilize: lmi asks for it)")]
    try:
        samples = _samples(spec)
        first = _lmi(spec, samples)
        limited = _ellipsoid(spec, samples) if spec.input_bounds is not None else None
    except ImportError as exc:  # cvxpy or its solver missing
        return [_lqr(spec, f"the LMI needs cvxpy with Clarabel ({exc}); fall back to LQR")]
    except ConfigError as exc:  # no samples of df/dx (an unbounded side df/dx depends on)
        return [_lqr(spec, f"no LMI design ({exc}); LQR on the linearization at x*")]
    designs = [d for d in (limited, first if first.kind == "lmi" else None) if d is not None]
    if not designs:
        return [first]  # LQR, with the LMI's reason
    if kind == "auto":
        designs.append(_lqr(spec, "LQR (auto: tried after the LMI designs)"))
    return designs


def linear_part(loop):
    """The loop with the network's output weights zeroed: its linear controller alone (with
    anchor, u = u* - K (x - x*); the same function for any output scale)."""
    from ccmcert.model.loop import ClosedLoop

    ctrl = copy.deepcopy(loop.controller)
    ctrl.zero_network()
    return ClosedLoop(loop.plant, ctrl, loop.metric, loop.rho)


def baseline_time(time_limit: float | None) -> float:
    """Seconds for one baseline of a run of `time_limit` seconds: BASELINE_TIME, and up to
    BASELINE_TIME_MAX for long runs (the measurement that set them: docs/performance.md, Constants)."""
    if time_limit is None:
        return BASELINE_TIME
    return min(BASELINE_TIME_MAX, max(BASELINE_TIME, BASELINE_SHARE * float(time_limit)))


def with_baseline(pre: Prestabilization, loop, max_memory: int | None = None, backend=None, probe: bool = False,
                  seconds: float = BASELINE_TIME):
    """The verifier on the linear controller alone (`linear_part`), on X, within `seconds` (and
    BASELINE_MAX_BOXES per BASELINE_TIME of them), on the workers of `backend`
    (ccmcert.parallel.parallel.Backend) if given; returns the prestabilization with the baseline's
    summary, and the verifier's report (None without a linear part). `probe` gives it the small
    budget of auto's LQR-first check (PROBE_MAX_BOXES, PROBE_TIME)."""
    from ccmcert.claims.required import region_search

    if pre.K is None:
        return replace(pre, baseline={"verdict": "none", "reason": "no linear part"}), None
    cert = loop.plant.spec.certificate
    boxes = PROBE_MAX_BOXES if probe else int(BASELINE_MAX_BOXES * seconds / BASELINE_TIME)
    lin, budget = linear_part(loop), min(cert.max_boxes, boxes)
    rep = region_search(lin, loop.plant.domain, cert.delta, budget, cert.max_depth,
                        time_limit=PROBE_TIME if probe else seconds, max_memory=max_memory, backend=backend)
    ev = rep.evidence
    baseline = {"verdict": rep.verdict.value, "rho": loop.rho, "seconds": rep.seconds,
                "boxes": ev.get("boxes"), "leaves": ev.get("leaves"),
                "certified_fraction": ev.get("certified_fraction", 0.0), "reason": rep.reason}
    if rep.certified:
        baseline["region_volume"] = region_volume(linear_part(loop))
    return replace(pre, baseline=baseline), rep


def region_volume(loop) -> float:
    """The volume of the certified region of a loop certified on X (under the input limits)."""
    from ccmcert.region.region import Region, region_of_attraction

    with torch.no_grad():
        roa = region_of_attraction(loop, loop.plant.domain, loop.plant.x_star, loop.residual())
    return 0.0 if roa is None else Region.of(roa).volume
