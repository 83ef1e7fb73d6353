"""The closed loop a certificate is about: a plant, a controller, a metric and a rate, frozen.

    xdot = F(x) = f(x) + g(x) u(x),   A(x) = dF/dx = df/dx + sum_j u_j(x) dg_j/dx + g(x) du/dx,
    Q(x) = Mdot(x) + M(x) A(x) + A(x)^T M(x) + 2 rho M(x),

for every value of the uncertain parameters p (ccmcert.system.plant: None at points is the nominal p,
over boxes the whole parameter box).

Every setting of a computation on it (the leaf margin, Rohn's switch, budgets) is an argument
of that computation, never an attribute set on the loop.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ccmcert.system import equilibrium
from ccmcert.model.enclosures import controller_value_box
from ccmcert.arith.interval import Interval
from ccmcert.model.metrics import FlowBox, Metric
from ccmcert.model.nets import Controller
from ccmcert.system.plant import Plant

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

    def varies_along(self) -> Tensor:
        """(n,) bool: the states Q(x) may depend on, the sides worth cutting in the branch and bound
        (the choice never affects soundness). For a constant metric and a constant g, Q varies
        only with df/dx and du/dx: the plant's states and, where the network's output is not zero,
        the states its first layer reads. Otherwise every state (u and f enter Q)."""
        plant, ctrl = self.plant, self.controller
        if plant.g_varies or self.metric.fixed() is None:
            return torch.ones(plant.n, dtype=torch.bool)
        out = plant.jacobian_varies_along.clone()
        layers = ctrl.layers()
        if layers and float(ctrl.scale) != 0.0 and bool((ctrl.W_o != 0).any()):
            out |= (layers[0][0] != 0).any(dim=0)
        return out

    def flow_box(self, box: Interval, p: Interval | None = None, g: Interval | None = None,
                 u: Interval | None = None) -> FlowBox:
        """f over each box, g (a matrix, or its enclosure where it varies), and u's enclosure on
        demand: what the metric's Mdot needs. `g` and `u`, where given, are those enclosures
        already computed over the same boxes (the caller's, reused)."""
        plant = self.plant
        if plant.g_varies and g is None:
            g = plant.g_box(box, p)
        u_box = (lambda: u) if u is not None else (lambda: controller_value_box(self.controller, box))
        return FlowBox(plant.f_box(box, p), g if plant.g_varies else plant.g, u_box)

    def residual(self, p: Interval | None = None) -> float:
        """A sound bound of |f(x*) + g(x*) u(x*)|_2 over the parameter box `p` (None: all of it;
        ccmcert.system.equilibrium)."""
        return equilibrium.residual_bound(*self._at_x_star(p))

    def residual_vector(self, p: Interval | None = None) -> Interval:
        """An enclosure of F(x*) = f(x*) + g(x*) u(x*) over the parameter box (n,)."""
        return equilibrium.residual_enclosure(*self._at_x_star(p))

    def nominal_residual(self) -> float:
        """The residual at the nominal parameters (the one that must be negligible)."""
        pn = self.plant.p_nominal[None]
        return self.residual(Interval(pn, pn) if self.plant.uncertain else None)

    def _at_x_star(self, p: Interval | None):
        """f(x*), g(x*) and u(x*) enclosed over the enclosure of the file's x* (ccmcert.system.stated), each
        as the hull over a partition of the parameter box
        (PARAMETER_PIECES pieces in all), which keeps the dependency effect of interval
        arithmetic (m in both numerator and denominator, say) from inflating the residual."""
        plant = self.plant
        pb = _parameter_pieces(plant.p_box) if p is None and plant.uncertain else p
        k = 1 if pb is None else pb.lo.shape[0]
        xb = plant.x_star_box  # the file's x* and its float, enclosed
        box = Interval(xb[None, :, 0].expand(k, -1), xb[None, :, 1].expand(k, -1))
        with torch.no_grad():
            f_star = _hull(plant.f_box(box, pb))
            u_star = controller_value_box(self.controller, box[:1])[0]
            g = _hull(plant.g_box(box, pb)) if plant.g_varies else plant.g
        return f_star, g, u_star


PARAMETER_PIECES = 4096  # sub-boxes of the parameter box behind the residual at x*


def _parameter_pieces(p_box: Tensor) -> Interval:
    """An equal partition of the parameter box (P, 2) into at most PARAMETER_PIECES sub-boxes."""
    P = p_box.shape[0]
    per = max(1, int(PARAMETER_PIECES ** (1.0 / P)))
    edges = [p_box[i, 0] + (p_box[i, 1] - p_box[i, 0]) * torch.arange(per + 1, dtype=p_box.dtype) / per for i in range(P)]
    for e, i in zip(edges, range(P)):  # the end points exactly the box's
        e[0], e[-1] = p_box[i, 0], p_box[i, 1]
    lo = torch.cartesian_prod(*[e[:-1] for e in edges]).reshape(-1, P)
    hi = torch.cartesian_prod(*[e[1:] for e in edges]).reshape(-1, P)
    return Interval(lo, hi)


def _hull(r: Interval) -> Interval:
    """The hull over the first (pieces) axis."""
    return Interval(r.lo.min(0).values, r.hi.max(0).values)
