"""What a box of a region certificate must satisfy, and who evaluates it.

An `Obligation` gives, for each box, an upper bound of one quantity (`bounds`), a threshold the
bound must reach for the box to discharge it (a leaf), a sound lower bound of the quantity at
points with the level above which a point refutes the claim (`refute`, `refuted_above`), and a
score the split choice minimises. The branch and bound (ccmcert.search) asks a list of them
and takes the worst; today there is one, contraction, and input bounds on a region or
invariance are further entries of the list.

An evaluator computes the bounds of a list of obligations over many boxes. `InProcess` runs
them here in batches; a process pool or a cluster backend is another evaluator with the same
`bounds` method and the same batches, so the results do not depend on which one ran.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, Sequence

import torch

from .bounds import bytes_per_box, lambda_max_lower, q_enclosure_at, q_upper_bound
from .interval import Interval
from .loop import ClosedLoop

Tensor = torch.Tensor
DTYPE = torch.float64


class Obligation(Protocol):
    name: str
    threshold: float        # a box whose bound is <= threshold discharges the obligation
    refuted_above: float    # a point whose sound lower bound is > this refutes the claim

    def bounds(self, box: Interval) -> Tensor: ...
    def refute(self, x: Tensor) -> Tensor: ...
    def violation(self, x: Tensor, low: float) -> tuple[str, float]: ...
    def bytes_per_box(self) -> int: ...
    def varies_along(self) -> Tensor: ...


@dataclass(frozen=True, eq=False)
class Contraction:
    """Q(x) <= -delta I on the box: the bound is q_upper_bound (Rohn's test where the cheaper
    ones leave the box above -delta); a point refutes it where lambda_max(Q(x)) > 0 provably."""

    loop: ClosedLoop
    delta: float
    name: str = "contraction"

    @property
    def threshold(self) -> float:
        return -self.delta

    refuted_above = 0.0

    def bounds(self, box: Interval) -> Tensor:
        with torch.no_grad():
            return q_upper_bound(self.loop, box, rohn_above=-self.delta)

    def refute(self, x: Tensor) -> Tensor:
        """Sound lower bounds of lambda_max(Q(x)), computed only where the float value is positive
        (elsewhere -inf: the float value ranks, the interval bound decides)."""
        with torch.no_grad():
            lam = self.loop.lambda_max(x)
            low = torch.full_like(lam, -float("inf"))
            suspect = torch.nonzero(lam > 0).flatten()
            if suspect.numel():
                low[suspect] = lambda_max_lower(q_enclosure_at(self.loop, x[suspect]))
        return low

    def violation(self, x: Tensor, low: float) -> tuple[str, float]:
        """What a refuting point x (n,) shows, and the float value of the quantity there."""
        with torch.no_grad():
            lam = float(self.loop.lambda_max(x[None])[0])
        return (f"lambda_max(Q(x)) >= {low:.6g} > 0 at x = {x.tolist()} (a sound lower bound): the closed loop "
                f"does not contract at rate {self.loop.rho} there"), lam

    def bytes_per_box(self) -> int:
        return bytes_per_box(self.loop)

    def varies_along(self) -> Tensor:
        """(n,) bool: the states the bound may depend on (ClosedLoop.varies_along)."""
        with torch.no_grad():
            return self.loop.varies_along()


def boxes_interval(boxes: Tensor) -> Interval:
    """(N, n, 2) -> Interval of (N, n)."""
    return Interval(boxes[:, :, 0], boxes[:, :, 1])


@dataclass(frozen=True)
class InProcess:
    """Evaluates obligations here, `batch` boxes per torch call."""

    batch: int

    def bounds(self, obligations: Sequence[Obligation], boxes: Tensor) -> Tensor:
        """(N, n, 2) -> (N, K): each obligation's bound on each box."""
        out = []
        for s in range(0, boxes.shape[0], self.batch):
            box = boxes_interval(boxes[s:s + self.batch])
            out.append(torch.stack([ob.bounds(box) for ob in obligations], dim=-1))
        return torch.cat(out) if out else torch.zeros(0, len(obligations), dtype=DTYPE)
