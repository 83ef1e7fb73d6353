"""Contraction metrics (docs/theory.md, section 2): M = I, M = P^T P + eps I, and the neural
metric M(x) = Gamma(y)^T Gamma(y) + eps I of y = V^T (x - x*), V a basis of Ker(g^T), so that
dM/dx . g = 0 for any weights and Mdot = sum_l dM/dy_l (v_l^T xdot) does not depend on u where
V^T g = 0 exactly.

`Metric` is the interface every other module uses: the metric at points and its share of Q(x),
its enclosures over boxes (`enclose`, `centred`), bounds of its eigenvalues over a domain, and
the coordinates it varies along; and, for a kind as a whole, how it is built for a system
(`for_system`, the warm start from a linear design's M0), rebuilt from a record (`from_config`,
`check_loaded`) and what a system must offer it (`check_system`). `FixedMetric` (abstract) holds
what a metric that does not depend on x does. The kinds are one module each (metric_identity,
metric_constant, metric_neural), listed in ccmcert.model.metric_kinds; no other module asks which
kind of metric it holds, only what it is (`fixed`: M does not depend on x; `learned`: training
moves it).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch
from torch import nn

from ccmcert.arith import interval as iv
from ccmcert.arith._rounding import eig_slack
from ccmcert.arith.interval import Interval

DTYPE = torch.float64
Tensor = torch.Tensor


@dataclass(frozen=True)
class FlowBox:
    """What a metric's Mdot needs of the closed loop over a box: f's enclosure, g, and u's
    enclosure on demand (only when V^T g is not exactly 0)."""

    f: Interval                              # (B, n)
    g: Tensor | Interval                     # (n, m), or its enclosure (B, n, m) where g varies
    u: Callable[[], Interval] | None = None  # () -> (B, m)


@dataclass(frozen=True)
class MetricEnclosure:
    """M over a box, Mdot over it (None: Mdot = 0), and the float matrix itself where M is fixed."""

    M: Interval
    mdot: Interval | None = None
    exact: Tensor | None = None

    def times(self, X: Interval) -> Interval:
        """An enclosure of M X."""
        return iv.matmul_point(self.exact, X) if self.exact is not None else iv.matmul(self.M, X)

    def plus_mdot(self, Y: Interval, factor: float = 1.0) -> Interval:
        """Y + factor Mdot (Y itself where Mdot = 0)."""
        if self.mdot is None:
            return Y
        return iv.add(Y, self.mdot if factor == 1.0 else iv.scale(factor, self.mdot))


class Metric(nn.Module):
    """The interface of a contraction metric (abstract)."""

    kind: str
    n: int
    fixed_kind: bool = True    # M does not depend on x, for every member of the kind
    learned: bool = True       # training moves it (identity: no)

    def config(self) -> dict:
        raise NotImplementedError

    @classmethod
    def for_system(cls, spec, M0: Tensor | None, seed: int) -> "Metric":
        """The kind's metric for training on `spec`, warm-started from a linear design's M0."""
        raise NotImplementedError

    @classmethod
    def from_config(cls, cfg: dict, spec, x_star: Tensor) -> "Metric":
        """The kind's metric with a record's config, before its state is loaded; ValueError names
        the config field that is wrong."""
        raise NotImplementedError

    def check_loaded(self, spec, x_star: Tensor) -> None:
        """After a record's state is loaded: ValueError where it disagrees with the system."""

    @classmethod
    def check_system(cls, kernel) -> str | None:
        """Why a system whose Ker(g^T) has the basis `kernel` (n, r) cannot use the kind, or None."""
        return None

    def fixed(self) -> Tensor | None:
        """The matrix M where M does not depend on x, else None."""
        raise NotImplementedError

    def contraction_at(self, x: Tensor, A: Tensor, rho: float, xdot: Callable[[], Tensor]) -> Tensor:
        """Mdot + M A + A^T M + 2 rho M at the points x (B, n), for the closed-loop Jacobians A
        (B, n, n) and, on demand, the closed loop's xdot (B, n)."""
        raise NotImplementedError

    def enclose(self, box: Interval, flow: FlowBox | None = None) -> MetricEnclosure:
        """M (and, given the flow, Mdot) over each box (B, n)."""
        raise NotImplementedError

    def centred(self, box: Interval, centre: Tensor, A_box: Callable[[], Interval], rho: float,
                flow: Callable[[], FlowBox]) -> tuple[Tensor, Interval | None]:
        """The centred form of Q's metric terms over each box: M at the centre (B, n, n) and an
        enclosure of the remainder Sym[(M - Mc) A] + Mdot + 2 rho (M - Mc) (None: zero)."""
        raise NotImplementedError

    def eig_bounds(self, domain: Tensor, plant) -> tuple[float, float]:
        """m- <= lambda_min(M(x)) and lambda_max(M(x)) <= m+ for every x in the domain (n, 2)."""
        raise NotImplementedError

    def varies_along(self) -> Tensor:
        """(n,) bool: the coordinates M depends on."""
        raise NotImplementedError

    def working_words(self) -> int:
        """Extra float64 words per box that the metric's enclosures take (memory planning)."""
        raise NotImplementedError


class FixedMetric(Metric):
    """A metric that does not depend on x (abstract: `matrix` is the subclass's)."""

    def matrix(self) -> Tensor:
        raise NotImplementedError

    def forward(self, x: Tensor) -> Tensor:
        return self.matrix().expand(x.shape[0], self.n, self.n)

    def fixed(self) -> Tensor:
        return self.matrix()

    def mdot(self, x: Tensor, xdot: Tensor) -> Tensor:
        """Mdot = 0."""
        return torch.zeros(x.shape[0], self.n, self.n, dtype=DTYPE)

    def contraction_at(self, x, A, rho, xdot):
        M = self(x)
        MA = M @ A
        return MA + MA.transpose(-1, -2) + 2.0 * rho * M

    def enclose(self, box, flow=None):
        M = self.matrix()
        return MetricEnclosure(iv.point(M.expand(box.lo.shape[0], self.n, self.n)), None, M)

    def centred(self, box, centre, A_box, rho, flow):
        B = centre.shape[0]
        return self(centre[:1]).expand(B, self.n, self.n), None

    def eig_bounds(self, domain, plant):
        M = self.matrix().detach()
        ev, slack = torch.linalg.eigvalsh(M), float(eig_slack(M))
        return float(ev[0]) - slack, float(ev[-1]) + slack

    def varies_along(self):
        return torch.zeros(self.n, dtype=torch.bool)

    def working_words(self):
        return 0


def factor(M0: Tensor, eps: float) -> Tensor:
    """A symmetric P with P^T P = M0 - eps I (eigenvalues clamped at 1e-6): the warm start of a metric."""
    n = M0.shape[0]
    shifted = M0.to(DTYPE) - eps * torch.eye(n, dtype=DTYPE)
    evals, evecs = torch.linalg.eigh(0.5 * (shifted + shifted.T))
    return (evecs * evals.clamp(min=1e-6).sqrt()) @ evecs.T
