"""Certificates on unbounded domains (docs/theory.md, section 10): why an unbounded box can fail
for good, and the structural reason a constant metric cannot contract on all of a line.

The branch and bound cuts an unbounded side into a bounded piece and a half-line
(ccmcert.claims.proof.split_points), so a half-line is always left. Where an enclosure over such a box
is not finite (a polynomial of an unbounded state in df/dx, or a metric whose Mdot carries the
unbounded flow), every later half-line inherits it: no split can finish, and the search ends
UNKNOWN at once with `unbounded_failure`'s reason instead of spending its budget. So does a
half-line beyond FAR_END from x*, along a side the bound depends on, that still fails: on a
quadrant such as (-inf, -a] x [a, inf) the network's slopes span [alpha, 1] however far out it
starts, so its bound stops improving.

`constant_metric_obstruction` says when no constant metric M > 0 and no controller of
ccmcert's class can contract on X, whatever the weights: along a line x* + t e_k inside X on
which df/dx = D0 + t D1 is affine (a quadratic f), Q(x)/t -> Sym[M D1] as t -> +-inf, because
du/dx stays bounded for any fixed weights (Algorithm 1) and g is constant; Q < 0 for all t
needs Sym[M D1] <= 0 and >= 0, so Sym[M D1] = 0: D1 is then skew for the inner product of M,
hence diagonalisable with imaginary eigenvalues. A D1 with an eigenvalue off the imaginary axis,
or a nonzero nilpotent D1, rules every M out. This is an explanation attached to an UNKNOWN,
never a verdict; its numerical tests use margins (RAY, TOL) and claim nothing where in doubt.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ccmcert.arith.interval import Interval
from ccmcert.model.loop import ClosedLoop

DTYPE = torch.float64
Tensor = torch.Tensor
RAY = 1e3     # the distance along a line at which df/dx's growth is read
TOL = 1e-7    # relative agreement asked of the growth D1 read at several distances
FAR_END = 1e9  # a half-line box that still fails beyond this distance from 0 ends the search


def _unbounded_entries(loop: ClosedLoop, box: Interval) -> list[str]:
    """The entries of df/dx whose enclosure over the box (one box) is not finite."""
    J = loop.plant.jacobian_box(box)
    bad = ~(torch.isfinite(J.lo[0]) & torch.isfinite(J.hi[0]))
    states = loop.plant.spec.states
    return [f"df_{i + 1}/d{states[j]}" for i, j in zip(*torch.nonzero(bad, as_tuple=True))]


def _far_tail(boxes: Tensor, x_star: Tensor, sides: Tensor) -> Tensor:
    """(N, n, 2) -> (N,) whether a box is a half-line beyond FAR_END from x* along one of the
    `sides` (n,) the bound depends on: cuts along a side it does not depend on never help, and
    there the other sides' cuts decide."""
    lo, hi = boxes[..., 0], boxes[..., 1]
    far = (torch.isinf(hi) & (lo - x_star >= FAR_END)) | (torch.isinf(lo) & (x_star - hi >= FAR_END))
    return (far & sides).any(-1)


def _cause(loop: ClosedLoop, box: Interval) -> str:
    """Why the bound over one unbounded box is not finite."""
    entries = _unbounded_entries(loop, box)
    if entries:
        return (f"the enclosure of {', '.join(entries[:4])} is not finite there (a term that grows without bound on "
                "an unbounded side, such as a polynomial of an unbounded state)")
    if loop.metric.fixed() is not None:
        return "an enclosure of Q over it is not finite (the controller's or the input matrix's terms)"
    f = loop.plant.f_box(box)
    if not bool(torch.isfinite(f.lo).all() & torch.isfinite(f.hi).all()):
        return ("the metric depends on x, and its derivative along the flow, Mdot, carries the unbounded flow f(x) + "
                "g u(x) (use certificate.metric: constant on an unbounded domain)")
    return "the enclosure of the metric that depends on x, or of its Mdot, is not finite there"


@dataclass(frozen=True)
class Unfinishable:
    """Why no partition of an unbounded X can finish, and the constant-metric obstruction on X
    where one is proved (`constant_metric_obstruction`), or None."""

    why: str
    obstruction: str | None = None

    @property
    def reason(self) -> str:
        return self.why + (f". Moreover {self.obstruction}" if self.obstruction else "")


def unbounded_failure(loop: ClosedLoop, boxes: Tensor, bounds: Tensor, sides: Tensor | None = None) -> Unfinishable | None:
    """Why no split can finish (module docstring), if some unbounded box among `boxes`
    (N, n, 2) has a non-finite bound, or is a half-line beyond FAR_END along one of the `sides`
    the bound depends on (default `loop.varies_along()`) that still fails; else None."""
    unbounded = torch.isinf(boxes).flatten(1).any(1)
    stuck = unbounded & ~torch.isfinite(bounds)
    sides = loop.varies_along() if sides is None else sides
    far = _far_tail(boxes, loop.plant.x_star, sides) & torch.isfinite(bounds)
    if bool(stuck.any()):
        i = int(torch.nonzero(stuck)[0])
        box = Interval(boxes[i:i + 1, :, 0], boxes[i:i + 1, :, 1])
        why = (f"the unbounded box {_shown(boxes[i])} has no finite bound of lambda_max(Q): {_cause(loop, box)}; every "
               "cut of an unbounded side leaves a half-line that inherits it, so no partition of X can finish")
    elif bool(far.any()):
        i = int(torch.nonzero(far)[0])
        why = (f"the half-line box {_shown(boxes[i])}, beyond {FAR_END:g} from x*, still has lambda_max(Q) <= "
               f"{float(bounds[i]):.4g} and no better: cutting further out does not tighten it (on a quadrant the "
               "network's slopes span [alpha, 1] however far out), so no partition of X can finish; a smaller "
               "network part or a bounded domain may certify")
    else:
        return None
    return Unfinishable(why, constant_metric_obstruction(loop))


def _shown(box: Tensor) -> list:
    return [[float(a), float(b)] for a, b in box.tolist()]


def _growth(loop: ClosedLoop, k: int) -> Tensor | None:
    """D1 if df/dx(x* + t e_k) = D0 + t D1 for the t probed (both signs, several distances)."""
    plant = loop.plant
    ts = torch.tensor([-2 * RAY, -RAY, 0.0, RAY, 2 * RAY], dtype=DTYPE)
    x = plant.x_star.expand(ts.shape[0], -1).clone()
    x[:, k] += ts
    with torch.no_grad():
        J = plant.jacobian(x)
    if not bool(torch.isfinite(J).all()):
        return None
    slopes = [(J[i + 1] - J[i]) / (ts[i + 1] - ts[i]) for i in range(4)]
    D1 = slopes[2]
    size = float(D1.abs().max())
    scale = float(J.abs().max())
    if not size > TOL * max(1.0, scale) / RAY:
        return None  # no growth along this line
    if any(float((s - D1).abs().max()) > TOL * max(size, 1e-300) for s in slopes):
        return None  # not affine along the line: claim nothing
    return D1


def _no_skew_metric(D1: Tensor) -> str | None:
    """Why no M > 0 has Sym[M D1] = 0 (module docstring), or None if that is not clear."""
    ev = torch.linalg.eigvals(D1)
    size = float(D1.abs().max())
    off = float(ev.real.abs().max())
    if off > 1e-6 * size:
        return f"it has an eigenvalue of real part {off:.3g} != 0"
    n = D1.shape[0]
    power = torch.linalg.matrix_power(D1 / size, n)
    if float(power.abs().max()) < 1e-9:
        return "it is nilpotent and not zero"
    return None


def constant_metric_obstruction(loop: ClosedLoop) -> str | None:
    """The no-go statement for a constant metric on X (module docstring), or None."""
    plant, dom = loop.plant, loop.plant.domain
    if loop.metric.fixed() is None or plant.g_varies or plant.uncertain:
        return None
    states = plant.spec.states
    for k in range(plant.n):
        if not (math.isinf(float(dom[k, 0])) and math.isinf(float(dom[k, 1]))):
            continue  # the line x* + t e_k must lie in X in both directions
        D1 = _growth(loop, k)
        if D1 is None:
            continue
        why = _no_skew_metric(D1)
        if why is None:
            continue
        shown = [[round(float(v), 6) for v in row] for row in D1]
        return (f"no constant metric and no controller of this class contract on X, whatever the weights: along the "
                f"line x* + t e_{states[k]}, df/dx = D0 + t D1 with D1 = {shown}, while du/dx stays bounded "
                "(Algorithm 1) and g is constant, so Q(x)/t -> Sym[M D1] as t -> +-inf; Q < 0 on the whole line needs "
                f"Sym[M D1] = 0, and no M > 0 gives that, because {why} (docs/theory.md 10.3)")
    return None
