"""The contraction obligation: Q(x) <= -delta I on every leaf box (docs/theory.md, section 5).

Q(x) = Mdot + Sym[M (df/dx + g du/dx)] + 2 rho M. The bound on a box is ccmcert.claims.bounds'
q_upper_bound (Rohn's test where the cheaper ones leave the box above -delta); a point refutes
the claim where a sound lower bound of lambda_max(Q(x)) is positive. On an unbounded box whose
bound no split can improve, `unfinishable` says why (ccmcert.claims.globality), and the search stops.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch

from ccmcert.claims.bounds import bytes_per_box, lambda_max_lower, q_enclosure_at, q_upper_bound
from ccmcert.claims.globality import Unfinishable, unbounded_failure
from ccmcert.arith.interval import Interval
from ccmcert.model.loop import ClosedLoop
from ccmcert.claims.obligations import register

Tensor = torch.Tensor


@register("contraction")
@dataclass(frozen=True, eq=False)
class Contraction:
    """Q(x) <= -delta I on the box (module docstring)."""

    loop: ClosedLoop
    delta: float
    name: str = "contraction"
    quantity = "lambda_max(Q)"
    refuted_above = 0.0

    @property
    def threshold(self) -> float:
        return -self.delta

    def claim(self) -> str:
        return f"lambda_max(Q) <= -{self.delta:g}"

    def summary(self) -> dict:
        return {"delta": self.delta}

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

    def unfinishable(self, boxes: Tensor, bounds: Tensor, sides: Tensor | None) -> Unfinishable | None:
        """Why no split of these unbounded boxes can finish, if so (ccmcert.claims.globality)."""
        return unbounded_failure(self.loop, boxes, bounds, sides)

    def describe(self, loop_index: Callable[[ClosedLoop], int]) -> dict:
        return {"loop": loop_index(self.loop), "delta": float(self.delta), "name": self.name}

    @classmethod
    def from_description(cls, d: dict, loops) -> "Contraction":
        return cls(loops[d["loop"]], d["delta"], d["name"])
