"""The closed loop a certificate is about: a plant, a controller, a metric and a rate, frozen.

    xdot = F(x) = f(x) + g u(x),   A(x) = dF/dx = df/dx + g du/dx,
    Q(x) = Mdot(x) + M(x) A(x) + A(x)^T M(x) + 2 rho M(x).

Every setting of a computation on it (the leaf margin, Rohn's switch, budgets) is an argument
of that computation, never an attribute set on the loop.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from . import equilibrium
from .enclosures import controller_value_box
from .interval import Interval
from .metrics import FlowBox, Metric
from .nets import Controller
from .plant import Plant

Tensor = torch.Tensor


@dataclass(frozen=True, eq=False)
class ClosedLoop:
    plant: Plant
    controller: Controller
    metric: Metric
    rho: float

    def xdot(self, x: Tensor) -> Tensor:
        """F(x) = f(x) + g u(x): (B, n) -> (B, n)."""
        return self.plant.closed_loop(x, self.controller(x))

    def q_matrix(self, x: Tensor) -> Tensor:
        """Q(x) exactly (to float64 round-off): (B, n) -> (B, n, n)."""
        plant = self.plant
        A = plant.jacobian(x) + plant.g @ self.controller.jacobian(x)
        Q = self.metric.contraction_at(x, A, self.rho, lambda: self.xdot(x))
        return 0.5 * (Q + Q.transpose(-1, -2))

    def lambda_max(self, x: Tensor) -> Tensor:
        return torch.linalg.eigvalsh(self.q_matrix(x))[..., -1]

    def flow_box(self, box: Interval) -> FlowBox:
        """f over each box, g, and u's enclosure on demand: what the metric's Mdot needs."""
        return FlowBox(self.plant.f_box(box), self.plant.g, lambda: controller_value_box(self.controller, box))

    def residual(self) -> float:
        """A sound bound of |f(x*) + g u(x*)|_2 (ccmcert.equilibrium)."""
        xs = self.plant.x_star[None]
        with torch.no_grad():
            f_star = self.plant.f_box(Interval(xs, xs))
            u_star = controller_value_box(self.controller, Interval(xs, xs))
        return equilibrium.residual_bound(f_star[0], self.plant.g, u_star[0])
