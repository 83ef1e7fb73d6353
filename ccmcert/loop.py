"""The closed loop a certificate is about: a plant, a controller, a metric and a rate, frozen.

    xdot = F(x) = f(x) + g(x) u(x),   A(x) = dF/dx = df/dx + sum_j u_j(x) dg_j/dx + g(x) du/dx,
    Q(x) = Mdot(x) + M(x) A(x) + A(x)^T M(x) + 2 rho M(x),

for every value of the uncertain parameters p (ccmcert.plant: None at points is the nominal p,
over boxes the whole parameter box).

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

    def xdot(self, x: Tensor, p: Tensor | None = None) -> Tensor:
        """F(x) = f(x) + g(x) u(x): (B, n) -> (B, n)."""
        return self.plant.closed_loop(x, self.controller(x), p)

    def jacobian(self, x: Tensor, p: Tensor | None = None) -> Tensor:
        """A(x) = df/dx + sum_j u_j dg_j/dx + g(x) du/dx at points: (B, n) -> (B, n, n)."""
        plant = self.plant
        A = plant.jacobian(x, p) + plant.g_at(x, p) @ self.controller.jacobian(x)
        if plant.g_varies:
            A = A + plant.input_jacobian(x, self.controller(x), p)
        return A

    def q_matrix(self, x: Tensor, p: Tensor | None = None) -> Tensor:
        """Q(x) exactly (to float64 round-off): (B, n) -> (B, n, n)."""
        Q = self.metric.contraction_at(x, self.jacobian(x, p), self.rho, lambda: self.xdot(x, p))
        return 0.5 * (Q + Q.transpose(-1, -2))

    def lambda_max(self, x: Tensor, p: Tensor | None = None) -> Tensor:
        return torch.linalg.eigvalsh(self.q_matrix(x, p))[..., -1]

    def flow_box(self, box: Interval, p: Interval | None = None) -> FlowBox:
        """f over each box, g (a matrix, or its enclosure where it varies), and u's enclosure on
        demand: what the metric's Mdot needs."""
        plant = self.plant
        g = plant.g_box(box, p) if plant.g_varies else plant.g
        return FlowBox(plant.f_box(box, p), g, lambda: controller_value_box(self.controller, box))

    def residual(self, p: Interval | None = None) -> float:
        """A sound bound of |f(x*) + g(x*) u(x*)|_2 over the parameter box `p` (None: all of it;
        ccmcert.equilibrium)."""
        xs = self.plant.x_star[None]
        box = Interval(xs, xs)
        with torch.no_grad():
            f_star = self.plant.f_box(box, p)
            u_star = controller_value_box(self.controller, box)
            g = self.plant.g_box(box, p)[0] if self.plant.g_varies else self.plant.g
        return equilibrium.residual_bound(f_star[0], g, u_star[0])

    def nominal_residual(self) -> float:
        """The residual at the nominal parameters (the one that must be negligible)."""
        pn = self.plant.p_nominal[None]
        return self.residual(Interval(pn, pn) if self.plant.uncertain else None)
