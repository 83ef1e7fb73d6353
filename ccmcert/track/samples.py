"""A reference from samples: a CSV of t, the states and the inputs (a planner's output), taken as
the piecewise-linear interpolant through them (docs/tracking.md, "Sampled references").

The header names `t` and every state and input of the system, in any order. Every value is read
at its exact decimal and enclosed by the two float64 numbers around it; the times must increase
strictly. Between two samples the reference is the straight line between them: x_d and u_d are
linear in t and xdot_d is the constant slope (x_{k+1} - x_k) / (t_{k+1} - t_k), so the claim is
about that interpolant, which is continuous and piecewise C^1, all the tube argument needs. A
segment is a piece k and a range [a, b] of its fraction lambda = (t - t_k) / (t_{k+1} - t_k);
over it x_d lies in x_k + [a, b] (x_{k+1} - x_k), and the residual slope - f(x_d, p) - g(p) u_d
is enclosed by interval arithmetic over that box and the parameter box.
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from fractions import Fraction

import torch

from ccmcert.arith import interval as iv
from ccmcert.arith.interval import Interval
from ccmcert.errors import SpecError, shown
from ccmcert.system.stated import Toward, rounded
from ccmcert.track.reference import Segments, read_text

DTYPE = torch.float64
MAX_ROWS = 1_000_000


@dataclass(frozen=True)
class SampledReference:
    """The piecewise-linear reference through a CSV's samples (module docstring)."""

    name: str
    path: str
    states: tuple
    path_states: tuple | None
    times: Interval     # (N,) the sample times, enclosed
    x: Interval         # (N, n)
    u: Interval         # (N, m)
    plant: object
    p_box: torch.Tensor

    @property
    def t0(self) -> float:
        return float(self.times.lo[0])

    @property
    def tf(self) -> float:
        return float(self.times.hi[-1])

    @property
    def t0_box(self) -> tuple[float, float]:
        return float(self.times.lo[0]), float(self.times.hi[0])

    def at(self, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The interpolant at the times t (B,), in float64 (for rollouts)."""
        knots = self.times.mid
        k = (torch.searchsorted(knots, t.to(DTYPE), right=True) - 1).clamp(0, knots.numel() - 2)
        lam = ((t - knots[k]) / (knots[k + 1] - knots[k])).clamp(0.0, 1.0)[:, None]
        x, u = self.x.mid, self.u.mid
        return x[k] + lam * (x[k + 1] - x[k]), u[k] + lam * (u[k + 1] - u[k])

    def initial(self, k: int) -> torch.Tensor:
        """Each piece, cut into equal parts so that there are at least k segments: (S, 3) rows
        (piece, a, b)."""
        pieces = self.times.lo.numel() - 1
        per = max(1, -(-k // pieces))
        idx = torch.arange(pieces, dtype=DTYPE).repeat_interleave(per)
        part = torch.arange(per, dtype=DTYPE).repeat(pieces)
        return torch.stack([idx, part / per, (part + 1) / per], -1)

    @staticmethod
    def halves(seg: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mid = 0.5 * (seg[:, 1] + seg[:, 2])
        return torch.stack([seg[:, 0], seg[:, 1], mid], -1), torch.stack([seg[:, 0], mid, seg[:, 2]], -1)

    def enclose(self, seg: torch.Tensor) -> Segments:
        k = seg[:, 0].long()
        lam = Interval(seg[:, 1:2], seg[:, 2:3])  # exact: dyadic fractions of a piece
        t = _along(self.times[k][:, None], self.times[k + 1][:, None], lam)
        x = _along(self.x[k], self.x[k + 1], lam)
        u = _along(self.u[k], self.u[k + 1], lam)
        dt = iv.sub(self.times[k + 1], self.times[k])
        slope = iv.div(iv.sub(self.x[k + 1], self.x[k]), Interval(dt.lo[:, None], dt.hi[:, None]))
        P = self.p_box.shape[0]
        pb = None if P == 0 else Interval(self.p_box[:, 0].expand(k.numel(), P), self.p_box[:, 1].expand(k.numel(), P))
        f = self.plant.f_box(x, pb)
        g = self.plant.g_box(x, pb) if self.plant.g_varies else self.plant.g
        uc = Interval(u.lo[..., None], u.hi[..., None])
        gu = iv.matmul(g, uc) if isinstance(g, Interval) else iv.matmul_point(g, uc)
        e = iv.sub(iv.sub(slope, f), Interval(gu.lo[..., 0], gu.hi[..., 0]))
        return Segments(t.lo[:, 0], t.hi[:, 0], x, u, e)


def _along(a: Interval, b: Interval, lam: Interval) -> Interval:
    """a + lam (b - a), for every a, b in their enclosures and lam in [0, 1]."""
    return iv.add(a, iv.mul(lam, iv.sub(b, a)))


def _enclosed(text: str, path: str, where: str) -> tuple[float, float]:
    try:
        q = Fraction(text.strip().replace("_", ""))
    except (ValueError, ZeroDivisionError):
        raise SpecError(path, where, f"{shown(text)} is not a number") from None
    lo, hi = rounded(q, Toward.DOWN), rounded(q, Toward.UP)
    if not (abs(lo) < float("inf") and abs(hi) < float("inf")):
        raise SpecError(path, where, f"{shown(text)} is out of the range of float64")
    return lo, hi


def _columns(header: list, spec, path: str) -> list:
    want = ("t", *spec.states, *spec.inputs)
    names = [h.strip() for h in header]
    unknown = [h for h in names if h not in want]
    missing = [h for h in want if h not in names]
    if unknown or missing or len(set(names)) != len(names):
        raise SpecError(path, "(header)", f"expected the columns t, {', '.join(spec.states + spec.inputs)} once each "
                        f"(any order); unknown: {unknown}, missing: {missing}")
    return [names.index(h) for h in want]


def load_samples(path: str, spec) -> SampledReference:
    """Read a CSV reference for the system `spec` (module docstring)."""
    rows = list(csv.reader(io.StringIO(read_text(path))))
    rows = [r for r in rows if r and not r[0].lstrip().startswith("#")]
    if len(rows) < 3:
        raise SpecError(path, "(rows)", "expected a header and at least two samples")
    if len(rows) > MAX_ROWS:
        raise SpecError(path, "(rows)", f"has more than {MAX_ROWS} samples")
    order = _columns(rows[0], spec, path)
    values = torch.empty(len(rows) - 1, len(order), 2, dtype=DTYPE)
    for i, row in enumerate(rows[1:], start=2):
        if len(row) != len(rows[0]):
            raise SpecError(path, f"line {i}", f"has {len(row)} fields, the header {len(rows[0])}")
        for j, c in enumerate(order):
            values[i - 2, j] = torch.tensor(_enclosed(row[c], path, f"line {i}, column {rows[0][c].strip()}"))
    times = Interval(values[:, 0, 0], values[:, 0, 1])
    step = times.lo[1:] > times.hi[:-1]
    if not bool(step.all()):
        k = int(torch.nonzero(~step)[0]) + 3
        raise SpecError(path, f"line {k}", "the times must increase strictly")
    n = spec.n
    x = Interval(values[:, 1:1 + n, 0], values[:, 1:1 + n, 1])
    u = Interval(values[:, 1 + n:, 0], values[:, 1 + n:, 1])
    p_box = torch.tensor([list(spec.uncertain[k]) for k in spec.uncertain], dtype=DTYPE).reshape(-1, 2)
    name = str(path).rsplit("/", 1)[-1].rsplit(".", 1)[0]
    return SampledReference(name, str(path), spec.states, None, times, x, u, spec.plant, p_box)
