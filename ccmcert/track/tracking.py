"""`track`: does a certificate's controller, shifted by the reference, track it? (docs/tracking.md,
docs/theory.md section 11.)

The tracking law is u(t, x) = u_d(t) + pi(x) - pi(x_d(t)). With a g that does not vary with the
state and a constant metric M, the shifted loop's Jacobian in x is the certificate's, so
Q <= -delta I on X (re-checked by `verify`) gives, while the segment from x_d(t) to x(t) lies in X,

    d/dt |x - x_d|_M <= -rho |x - x_d|_M + E,   E >= sup |e(t, p)|_M + sup |E_w w|_M,

with e the reference's residual (ccmcert.track.reference) and E_w w the file's disturbance; so
|x(t) - x_d(t)|_M <= r(t) = exp(-rho s) r0 + (1 - exp(-rho s)) E / rho, s = t - t0, as long as
the M-ball of radius r(t) about x_d(t) stays in X (a box: convex), which holds where x_d keeps
an M-distance r(t) from X's boundary, and the inputs stay in U where u_d keeps the bound of
|pi(x) - pi(x_d)| over the ball from the limits. Both are checked on time segments, refined
where the residual is largest; the answer is the largest initial error r0 for which every
segment passes, found by bisection and then checked once more (that last check is the proof;
r(t) is rounded up by TUBE_SLACK, the margins down).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field

import torch

from ccmcert.arith import interval as iv
from ccmcert.arith.interval import Interval
from ccmcert.model.enclosures import controller_jacobian_box
from ccmcert.region.region import inverse_diagonal_upper
from ccmcert.region.tube import disturbance_gain
from ccmcert.run import Run
from ccmcert.system.equilibrium import metric_norm_bounds
from ccmcert.track.reference import Segments, loads_reference, read_text
from ccmcert.track.samples import load_samples

DTYPE = torch.float64
CERTIFIED, NOT_CERTIFIED = "TRACKING CERTIFIED", "NOT CERTIFIED"
TUBE_SLACK = 1e-12     # relative: r(t) and the input deviations are rounded up by this much, margins down
SPLIT_SHARE = 0.5      # a refinement round splits the segments whose residual is above this share of the largest
MIN_GAIN = 0.02        # ... and stops when the largest falls by less than this share in a round
OFFSET_SHARE = 1e-6    # ... or when the residual's offset is below this share of x_d's M-distance to X's boundary
MAX_ROUNDS = 40        # refinement rounds at most (a singularity stays unbounded however fine the segments)
BISECTIONS = 30        # steps of the search for the largest r0 the input limits allow


@dataclass(frozen=True)
class TrackOptions:
    """What to check: the initial error r0 to certify (None: the largest), the time segments
    to start from and the most to refine to, and whether the certificate is verified first."""

    r0: float | None = None
    segments: int = 512
    max_segments: int = 1 << 15
    verify: bool = True


@dataclass(frozen=True)
class Margin:
    """The smallest margin of a kind, where (the start of its time segment) and on what."""

    value: float
    t: float
    what: str


@dataclass(frozen=True)
class TrackingResult:
    verdict: str
    reason: str
    reference: str
    t0: float
    tf: float
    rho: float
    r0: float | None = None             # the initial M-distance certified
    residual: float | None = None       # sup |e|_M over the span and the parameter box
    disturbance: float = 0.0            # sup |E_w w|_M
    offset: float | None = None         # (residual + disturbance) / rho
    state_margin: Margin | None = None  # M-distance of x_d to X's boundary less r(t), smallest
    input_margin: Margin | None = None  # distance of u_d to the limits less the deviation bound, smallest
    segments: int = 0
    metric: list | None = None
    certificate: dict = field(default_factory=dict)
    seconds: float = 0.0

    @property
    def certified(self) -> bool:
        return self.verdict == CERTIFIED

    def radius(self, t: torch.Tensor) -> torch.Tensor:
        """The certified bound r(t) of |x(t) - x_d(t)|_M (module docstring)."""
        return _radius(self.r0, self.offset, self.rho, t.to(DTYPE) - self.t0)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["certified"] = self.certified
        return d


def load_reference(path, spec):
    """A reference file for the system `spec`: CSV samples (ccmcert.track.samples) by the suffix
    .csv, else YAML (ccmcert.track.reference)."""
    if str(path).lower().endswith(".csv"):
        return load_samples(str(path), spec)
    return loads_reference(read_text(path), spec, str(path))


def _radius(r0: float, offset: float, rho: float, s: torch.Tensor) -> torch.Tensor:
    if math.isinf(r0):  # every start (a global certificate)
        return torch.full_like(s, math.inf)
    decay = torch.exp(-rho * s)
    return (r0 * decay + offset * -torch.expm1(-rho * s)) * (1.0 + TUBE_SLACK) + 1e-300


def why_not_applicable(cert) -> str | None:
    """Why the tracking argument does not apply to a certificate, or None (module docstring)."""
    spec = cert.system
    import casadi as ca
    if ca.depends_on(ca.vec(ca.densify(spec.g_xp)), spec.x):
        return ("g depends on the state: u = pi(x) + v(t) then adds sum_j v_j dg_j/dx to the closed loop's "
                "Jacobian, which the certificate does not bound; tracking with g(x) needs the control contraction "
                "metric's geodesic controller (Manchester and Slotine 2017), which ccmcert does not build")
    if cert.metric.fixed() is None:
        g = torch.tensor(spec.g, dtype=DTYPE)
        along = bool((cert.metric.kernel_residual(g) > 0).any()) if hasattr(cert.metric, "kernel_residual") else True
        if along:
            return ("the metric varies along g's columns (its basis V of Ker(g^T) has V^T g != 0 to round-off): "
                    "u = pi(x) + v(t) then adds dM/dx (g v) to Mdot, which the certificate does not bound")
        return (f"the metric varies with x ({cert.metric.kind}): the tube of a state-dependent metric needs "
                "geodesic distances and Mdot along the residual, which ccmcert does not bound; tracking is "
                "certified for constant metrics (docs/tracking.md)")
    return None


def _not_certified(ref, cert, reason: str, t_start: float, **extra) -> TrackingResult:
    return TrackingResult(NOT_CERTIFIED, reason, ref.name, ref.t0, ref.tf, cert.rho,
                          seconds=time.time() - t_start, **extra)


def _finite(s: Segments) -> torch.Tensor:
    return (torch.isfinite(s.x.lo).all(-1) & torch.isfinite(s.x.hi).all(-1) & torch.isfinite(s.u.lo).all(-1)
            & torch.isfinite(s.u.hi).all(-1) & torch.isfinite(s.e.lo).all(-1) & torch.isfinite(s.e.hi).all(-1))


def refine(ref, M: torch.Tensor, options: TrackOptions, enough) -> tuple[Segments, torch.Tensor]:
    """Segments of [t0, tf] and the residual's M-norm bound on each (S,): uniform, then the
    segments whose residual is within SPLIT_SHARE of the largest (or not finite) are halved
    until `enough(segments, largest)`, or the largest stops falling, or the budget (segments,
    MAX_ROUNDS) is spent."""
    desc = ref.initial(max(1, options.segments))
    best = math.inf
    for _ in range(MAX_ROUNDS):
        seg = ref.enclose(desc)
        res = torch.where(_finite(seg), metric_norm_bounds(seg.e, M), torch.full_like(seg.lo, math.inf))
        worst = float(res.max())
        split = ~(res < SPLIT_SHARE * worst) if math.isfinite(worst) else ~torch.isfinite(res)
        stalled = math.isfinite(worst) and (worst > (1.0 - MIN_GAIN) * best or enough(seg, worst))
        if stalled or desc.shape[0] + int(split.sum()) > options.max_segments:
            return seg, res
        best = min(best, worst)
        left, right = ref.halves(desc[split])
        desc = torch.cat([desc[~split], left, right])  # in no order: every report takes the earliest (_first)
    return seg, res


def _scales(M: torch.Tensor) -> torch.Tensor:
    """s_i >= sqrt((M^-1)_ii): an M-ball of radius r reaches r s_i along state i."""
    return iv.sqrt(iv.point(inverse_diagonal_upper(M))).hi


def _distances(v: Interval, bounds: torch.Tensor) -> torch.Tensor:
    """Lower bounds of v.lo - lo and hi - v.hi for each side [lo, hi] of `bounds` (k, 2), as
    (S, 2k): +inf on an infinite side, -inf where anything is NaN (fail closed)."""
    lo, hi = bounds[:, 0].expand_as(v.lo), bounds[:, 1].expand_as(v.hi)
    below = torch.where(torch.isinf(lo) & (lo < 0), math.inf, iv.sub(Interval(v.lo, v.lo), iv.point(lo)).lo)
    above = torch.where(torch.isinf(hi) & (hi > 0), math.inf, iv.sub(iv.point(hi), Interval(v.hi, v.hi)).lo)
    sides = torch.stack([below, above], -1).reshape(below.shape[0], -1)
    return torch.where(torch.isnan(sides), -math.inf, sides)


def state_margins(seg: Segments, domain: torch.Tensor, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Lower bounds of x_d(T)'s M-distance to X's boundary (S,), and the side that binds (S,):
    2 i for state i's lower bound, 2 i + 1 for its upper."""
    sides = _distances(seg.x, domain)  # (S, 2n)
    scale = s.repeat_interleave(2)
    dist = iv.div(Interval(sides, sides), iv.point(scale.expand_as(sides))).lo
    dist = torch.where(torch.isinf(sides), sides, dist)  # an infinite side stays infinitely far
    m, side = dist.min(-1)
    return m, side


def input_margins(cert, seg: Segments, r_seg: torch.Tensor, s: torch.Tensor,
                  U: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Lower bounds of u_d(T)'s distance to the limits less the bound of |pi(x) - pi(x_d)| over
    the tube (S,), and the side that binds (S,) (2 j lower, 2 j + 1 upper)."""
    reach = iv.point(r_seg[:, None] * s * (1.0 + TUBE_SLACK))
    box = Interval(iv.sub(Interval(seg.x.lo, seg.x.lo), reach).lo, iv.add(Interval(seg.x.hi, seg.x.hi), reach).hi)
    with torch.no_grad():
        J = controller_jacobian_box(cert.controller, box)  # (S, m, n)
    dev = (J.mag * s).sum(-1) * r_seg[:, None] * (1.0 + 4 * TUBE_SLACK) + 1e-300  # (S, m)
    room = _distances(seg.u, U)  # (S, 2m)
    sides = iv.sub(Interval(room, room), Interval(dev.repeat_interleave(2, -1), dev.repeat_interleave(2, -1))).lo
    sides = torch.where(torch.isinf(room) & (room > 0), math.inf, sides)  # an unlimited side
    return torch.where(torch.isnan(sides), -math.inf, sides).min(-1)


def _largest_r0(seg: Segments, m: torch.Tensor, offset: float, rho: float, t0_box: tuple) -> float:
    """The largest r0 with r <= m at both ends of every segment's elapsed time (r is monotone):
    an estimate, which the final check at the r0 chosen decides."""
    out = math.inf
    for s in _elapsed(seg, t0_box):
        allowed = (m / (1.0 + TUBE_SLACK) - offset * -torch.expm1(-rho * s)) * torch.exp(rho * s)
        out = min(out, float(allowed.min()))
    return out * (1.0 - 4 * TUBE_SLACK) if out > 0 else out


def _elapsed(seg: Segments, t0_box: tuple) -> tuple[torch.Tensor, torch.Tensor]:
    """Enclosures [s_lo, s_hi] of the time since the start over each segment (S,), rounded outward."""
    s_lo = iv.sub(Interval(seg.lo, seg.lo), iv.point(torch.full_like(seg.lo, t0_box[1]))).lo.clamp(min=0.0)
    s_hi = iv.sub(Interval(seg.hi, seg.hi), iv.point(torch.full_like(seg.hi, t0_box[0]))).hi
    return s_lo, s_hi


def _segment_radius(seg: Segments, r0: float, offset: float, rho: float, t0_box: tuple) -> torch.Tensor:
    """max r(s) over each segment's elapsed time: r is monotone in s."""
    s_lo, s_hi = _elapsed(seg, t0_box)
    return torch.maximum(_radius(r0, offset, rho, s_lo), _radius(r0, offset, rho, s_hi))


@dataclass(frozen=True)
class _Problem:
    """What the margins of one reference on one certificate are computed from."""

    cert: object
    seg: Segments
    offset: float
    scales: torch.Tensor
    state: torch.Tensor        # (S,) x_d's M-distance to X's boundary
    state_side: torch.Tensor   # (S,)
    limits: torch.Tensor | None
    t0_box: tuple

    def r_seg(self, r0: float) -> torch.Tensor:
        return _segment_radius(self.seg, r0, self.offset, self.cert.rho, self.t0_box)

    def inputs_ok(self, r0: float) -> bool:
        if self.limits is None:
            return True
        value, _ = input_margins(self.cert, self.seg, self.r_seg(r0), self.scales, self.limits)
        return bool((value >= 0).all())


def _first(mask: torch.Tensor, seg: Segments) -> int:
    """The earliest segment where mask holds."""
    idx = torch.nonzero(mask).flatten()
    return int(idx[torch.argmin(seg.lo[idx])])


def _side_name(names: tuple, side: int, what: tuple) -> str:
    return f"{names[side // 2]} {what[side % 2]}"


def _largest_input_r0(pb: _Problem, upper: float) -> float:
    """The largest r0 <= upper whose tube keeps the inputs within their limits (bisection; -1
    where not even r0 = 0 does)."""
    if not pb.inputs_ok(0.0):
        return -1.0
    if pb.inputs_ok(upper):
        return upper
    lo, hi = 0.0, upper
    if not math.isfinite(hi):
        hi = 1.0
        while pb.inputs_ok(hi) and hi < 1e300:
            lo, hi = hi, 2.0 * hi
    for _ in range(BISECTIONS):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if pb.inputs_ok(mid) else (lo, mid)
    return lo


def _margins(pb: _Problem, r0: float) -> tuple[Margin, Margin | None]:
    """The smallest state and input margins at r0, with the time and the side of each."""
    spec, seg = pb.cert.system, pb.seg
    r = pb.r_seg(r0)
    room = torch.where(torch.isinf(pb.state) & (pb.state > 0), math.inf, pb.state - r)  # X unbounded: any r fits
    k = int(torch.argmin(room))
    state = Margin(float(room[k]), float(seg.lo[k]),
                   _side_name(spec.states, int(pb.state_side[k]), ("lower bound", "upper bound")))
    if pb.limits is None:
        return state, None
    value, side = input_margins(pb.cert, seg, r, pb.scales, pb.limits)
    j = int(torch.argmin(value))
    return state, Margin(float(value[j]), float(seg.lo[j]),
                         _side_name(spec.inputs, int(side[j]), ("lower limit", "upper limit")))


def _problem(cert, ref, options: TrackOptions) -> tuple[_Problem | None, dict]:
    """Segments, residual and margins of x_d; None with the reason where the reference is not
    finite somewhere."""
    M = cert.metric.fixed().detach().to(DTYPE)
    s = _scales(M)

    def enough(seg: Segments, worst: float) -> bool:  # the offset is a negligible share of x_d's room in X
        room = float(state_margins(seg, cert.domain, s)[0].min())
        return worst / cert.rho <= OFFSET_SHARE * room if room > 0 else False

    seg, res = refine(ref, M, options, enough)
    bad = ~(_finite(seg) & torch.isfinite(res))
    facts = {"segments": int(seg.lo.numel()), "metric": M.tolist()}
    if bool(bad.any()):
        k = _first(bad, seg)
        return None, {**facts, "reason": f"the reference is not finite near t = {float(seg.lo[k]):.6g}: x_d, its "
                      "derivative, u_d or the residual has no finite enclosure there (a function leaves its smooth "
                      "domain, or the expression is undefined)"}
    residual = float(res.max())
    d = cert.system.disturbance
    sigma = 0.0 if d is None else disturbance_gain(M, Interval(*(torch.tensor(e, dtype=DTYPE) for e in d["enclosure"]))) * float(d["bound"])
    offset = (residual + sigma) / cert.rho * (1.0 + TUBE_SLACK)
    m, side = state_margins(seg, cert.domain, s)
    pb = _Problem(cert, seg, offset, s, m, side, cert.input_bounds, ref.t0_box)
    return pb, {**facts, "residual": residual, "disturbance": sigma, "offset": offset}


def _choose_r0(pb: _Problem, ref, options: TrackOptions) -> tuple[float | None, str | None]:
    """The r0 to certify, or None with the reason none can be."""
    spec, seg = pb.cert.system, pb.seg
    out = pb.state < 0
    k = _first(out, seg) if bool(out.any()) else int(torch.argmin(pb.state))
    where = _side_name(spec.states, int(pb.state_side[k]), ("lower bound", "upper bound"))
    if bool(out.any()):
        return None, f"the reference leaves X at t = {float(seg.lo[k]):.6g} ({where})"
    r_x = _largest_r0(seg, pb.state, pb.offset, pb.cert.rho, ref.t0_box)
    if r_x < 0:
        return None, (f"the residual offset {pb.offset:.4g} (sup |e|_M / rho) is larger than x_d's M-distance to X's "
                      f"boundary, {float(pb.state[k]):.4g} at t = {float(seg.lo[k]):.6g} ({where})")
    upper = r_x if options.r0 is None else options.r0
    if options.r0 is not None and options.r0 > r_x:
        return None, f"the initial error r0 = {options.r0:g} asked for is more than X allows along the reference, {r_x:.4g}"
    r0 = _largest_input_r0(pb, upper)
    if r0 < 0 or (options.r0 is not None and r0 < options.r0):
        r = pb.r_seg(0.0 if r0 < 0 else options.r0)
        value, side = input_margins(pb.cert, seg, r, pb.scales, pb.limits)
        j = _first(value < 0, seg)
        what = _side_name(spec.inputs, int(side[j]), ("lower limit", "upper limit"))
        return None, (f"the input margin is negative at t = {float(seg.lo[j]):.6g} ({what}: {float(value[j]):.4g}): "
                      "u_d, with the bound of |pi(x) - pi(x_d)| over the tube, leaves the limits")
    return r0, None


def track(cert, ref, options: TrackOptions | None = None, run: Run | None = None) -> TrackingResult:
    """TRACKING CERTIFIED with the tube, or NOT CERTIFIED with the reason (module docstring)."""
    from ccmcert.artifact.verify import Options, verify_certificate
    options, run = options or TrackOptions(), run or Run()
    t_start = time.time()
    why = why_not_applicable(cert)
    if why is not None:
        return _not_certified(ref, cert, why, t_start)
    summary = {}
    if options.verify:
        checked = verify_certificate(cert, Options(), run)
        summary = {"verdict": checked.report.verdict, "reason": checked.report.reason}
        if not checked.report.certified:
            return _not_certified(ref, cert, f"the certificate itself is not certified: {checked.report.reason}",
                                  t_start, certificate=summary)
    pb, facts = _problem(cert, ref, options)
    if pb is None:
        reason = facts.pop("reason")
        return _not_certified(ref, cert, reason, t_start, certificate=summary, **facts)
    r0, why = _choose_r0(pb, ref, options)
    if r0 is None:
        state, inp = _margins(pb, 0.0)
        return _not_certified(ref, cert, why, t_start, certificate=summary, state_margin=state, input_margin=inp, **facts)
    state, inp = _margins(pb, r0)
    ok = r0 > 0 or options.r0 == 0
    ok = ok and state.value >= 0 and (inp is None or inp.value >= 0)
    reason = (f"every start within M-distance {r0:.4g} of x_d(t0) stays within exp(-rho s) r0 + "
              f"(1 - exp(-rho s)) {facts['offset']:.3g} of x_d(t) on [{ref.t0:g}, {ref.tf:g}], inside X"
              + ("" if inp is None else " and within the input limits"))
    if not ok:
        reason = "no initial error r0 > 0 keeps the tube inside X and the inputs within their limits"
    return TrackingResult(CERTIFIED if ok else NOT_CERTIFIED, reason, ref.name, ref.t0, ref.tf, cert.rho, r0=r0,
                          state_margin=state, input_margin=inp, certificate=summary, seconds=time.time() - t_start,
                          **facts)
