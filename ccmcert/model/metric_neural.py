"""The neural metric M(x) = Gamma(y)^T Gamma(y) + eps I of y = V^T (x - x*) (certificate.metric:
neural, certificate.metric_width hidden units): it varies with x, but never along g's columns."""

from __future__ import annotations

import math

import torch
from torch import nn

from ccmcert.arith import interval as iv
from ccmcert.arith._rounding import TINY, UNIT, gamma, nan_matmul, up
from ccmcert.arith.interval import Interval
from ccmcert.model.metrics import DTYPE, FlowBox, Metric, MetricEnclosure, Tensor, factor
from ccmcert.model.nets import MAX_WIDTH, linear_init


class NeuralMetric(Metric):
    """M(x) = Gamma(y)^T Gamma(y) + eps I, y = V^T (x - x*), Gamma(y) = Gamma_0 + mat(W_2 tanh(W_1 y + b_1))."""

    kind = "neural"
    fixed_kind = False

    def __init__(self, n: int, kernel: Tensor, x_star: Tensor, hidden: int = 16,
                 eps: float = 0.01, M0: Tensor | None = None, seed: int = 0):
        super().__init__()
        gen = torch.Generator().manual_seed(seed + 1)
        self.n, self.r, self.hidden, self.eps = n, kernel.shape[1], int(hidden), float(eps)
        self.register_buffer("kernel", kernel.to(DTYPE).clone())
        self.register_buffer("x_star", x_star.to(DTYPE).clone())
        self.W1, self.b1 = linear_init(self.r, self.hidden, gen)
        self.W2 = nn.Parameter(torch.zeros(n * n, self.hidden, dtype=DTYPE))
        base = factor(M0, self.eps) if M0 is not None else torch.eye(n, dtype=DTYPE)
        self.G0 = nn.Parameter(base.clone())

    def config(self) -> dict:
        return {"kind": self.kind, "n": self.n, "eps": self.eps, "hidden": self.hidden, "r": self.r}

    @classmethod
    def for_system(cls, spec, M0, seed):
        plant = spec.plant
        return cls(spec.n, plant.kernel, plant.x_star, spec.certificate.metric_width, spec.certificate.eps, M0, seed)

    @classmethod
    def from_config(cls, cfg, spec, x_star):
        hidden = cfg.get("hidden")
        if not isinstance(hidden, int) or isinstance(hidden, bool) or not 0 < hidden <= MAX_WIDTH:
            raise ValueError(f"field metric.config.hidden = {hidden!r} must be a positive integer of at most {MAX_WIDTH}")
        return cls(spec.n, torch.tensor(spec.kernel, dtype=DTYPE), x_star, hidden, cfg.get("eps", 0.01))

    def check_loaded(self, spec, x_star):
        kernel = torch.tensor(spec.kernel, dtype=DTYPE)
        if not torch.allclose(self.kernel, kernel, atol=1e-12):
            raise ValueError("metric.state.kernel is not the basis of Ker(g^T) of the embedded system")
        # The claim is about M(V^T (x - x*)) with the system's own V, whose V^T g is zero to
        # round-off; the file's copy is only checked, never used.
        with torch.no_grad():
            self.kernel.copy_(kernel)
        if not torch.equal(self.x_star, x_star):
            raise ValueError("metric.state.x_star disagrees with field 'x_star'")

    @classmethod
    def check_system(cls, kernel):
        if kernel.shape[1] == 0:
            return "neural needs m < n: with g of full row rank, Ker(g^T) = {0} and the metric must be constant"
        return None

    # ------------------------------------------------------------------ at points

    def _gamma(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Gamma (B, n, n) and dGamma/dy (B, r, n, n)."""
        y = (x - self.x_star) @ self.kernel
        h = torch.tanh(y @ self.W1.T + self.b1)
        B = x.shape[0]
        gamma = self.G0 + (h @ self.W2.T).reshape(B, self.n, self.n)
        dh = (1.0 - h * h).unsqueeze(-1) * self.W1  # (B, H, r)
        dgamma = torch.einsum("kh,bhl->blk", self.W2, dh).reshape(B, self.r, self.n, self.n)
        return gamma, dgamma

    def forward(self, x: Tensor) -> Tensor:
        gamma, _ = self._gamma(x)
        return gamma.transpose(-1, -2) @ gamma + self.eps * torch.eye(self.n, dtype=DTYPE)

    def dmetric(self, x: Tensor) -> Tensor:
        """dM/dy_l: (B, r, n, n)."""
        gamma, dgamma = self._gamma(x)
        g = gamma.unsqueeze(1)
        return dgamma.transpose(-1, -2) @ g + g.transpose(-1, -2) @ dgamma

    def mdot(self, x: Tensor, xdot: Tensor) -> Tensor:
        """Mdot = sum_l dM/dy_l ydot_l, ydot = V^T xdot, along the closed loop's xdot = f + g u
        (where V^T g = 0 exactly, the u part drops out; a float basis may leave ~1e-16)."""
        ydot = xdot @ self.kernel
        return torch.einsum("blij,bl->bij", self.dmetric(x), ydot)

    def fixed(self):
        return None

    def contraction_at(self, x, A, rho, xdot):
        M = self(x)
        MA = M @ A
        return MA + MA.transpose(-1, -2) + 2.0 * rho * M + self.mdot(x, xdot())

    # ---------------------------------------------------------------- over boxes

    def kernel_residual(self, g: Tensor) -> Tensor:
        """An entry-wise upper bound of |V^T g| (r, m): exactly 0 when V is made of unit vectors
        on the rows where g is zero (spec.py does so whenever it can); about 1e-16 |g| for a
        basis from the SVD."""
        V = self.kernel
        res = ((V.T @ g).abs() + gamma(V.shape[0]) * (V.abs().T @ g.abs())) * (1.0 + 4 * UNIT)
        touch = ((V != 0).to(DTYPE).T @ (g != 0).to(DTYPE)) > 0  # some product V_ki g_kj is non-zero
        return torch.where(touch, res + 1e-300, res)  # (underflow); exactly 0 where no product is

    def _gamma_box(self, box: Interval) -> tuple[Interval, Interval]:
        """Gamma and 1 - tanh^2 of the hidden layer over each box."""
        B, n = box.lo.shape[0], self.n
        xs = iv.sub(box, iv.point(self.x_star.expand_as(box.lo)))
        y = iv.matmul_point(self.kernel.T, Interval(xs.lo.unsqueeze(-1), xs.hi.unsqueeze(-1)))
        pre = iv.add(iv.matmul_point(self.W1, y), iv.point(self.b1.unsqueeze(-1)))  # (B, H, 1)
        h = iv.tanh(pre)
        dh = iv.sub(iv.point(torch.ones_like(h.lo)), iv.sq(h))  # 1 - tanh^2, (B, H, 1)
        gamma_flat = iv.matmul_point(self.W2, h)  # (B, n*n, 1)
        gamma = iv.add(iv.point(self.G0.expand(B, n, n)),
                       Interval(gamma_flat.lo.reshape(B, n, n), gamma_flat.hi.reshape(B, n, n)))
        return gamma, dh

    def _ydot_box(self, flow: FlowBox) -> Interval:
        """ydot = V^T f(x) + (V^T g) u(x) over the box; the second term is enclosed with u's
        enclosure where V^T g is not exactly 0, and is the whole line without one (fail closed)."""
        f_box = flow.f
        ydot = iv.matmul_point(self.kernel.T, Interval(f_box.lo.unsqueeze(-1), f_box.hi.unsqueeze(-1)))  # (B, r, 1)
        if isinstance(flow.g, Interval):  # g varies: V^T g(x) is not 0 away from x*
            res = iv.matmul_point(self.kernel.T, flow.g).mag  # (B, r, m), >= |V^T g|
        else:
            res = self.kernel_residual(flow.g)
        if bool((res > 0).any()):
            if flow.u is None:
                ydot = iv.whole(ydot.lo)
            else:
                u_box = flow.u()
                extra = up(nan_matmul(res, u_box.mag.unsqueeze(-1)))  # >= |(V^T g) u|
                ydot = iv.outward(ydot.lo - extra, ydot.hi + extra)
        return ydot

    def enclose(self, box, flow=None):
        """Enclosures of M and, given the flow, Mdot over each box (interval forward mode)."""
        B, n, r = box.lo.shape[0], self.n, self.r
        gamma_, dh = self._gamma_box(box)
        eye = self.eps * torch.eye(n, dtype=DTYPE)
        gammaT = Interval(gamma_.lo.transpose(-1, -2), gamma_.hi.transpose(-1, -2))
        M = iv.add(iv.matmul(gammaT, gamma_), iv.point(eye.expand(B, n, n)))
        if flow is None:
            return MetricEnclosure(M)
        ydot = self._ydot_box(flow)
        mdot = iv.point(torch.zeros(B, n, n, dtype=DTYPE))
        for l in range(r):
            dpre = iv.mul(dh, iv.point(self.W1[:, l].reshape(1, -1, 1).expand_as(dh.lo)))  # (B, H, 1)
            dg_flat = iv.matmul_point(self.W2, dpre)
            dg = Interval(dg_flat.lo.reshape(B, n, n), dg_flat.hi.reshape(B, n, n))
            dgT = Interval(dg.lo.transpose(-1, -2), dg.hi.transpose(-1, -2))
            dM = iv.add(iv.matmul(dgT, gamma_), iv.matmul(gammaT, dg))
            yl = Interval(ydot.lo[:, l, 0].reshape(B, 1, 1), ydot.hi[:, l, 0].reshape(B, 1, 1))
            mdot = iv.add(mdot, iv.mul(dM, Interval(yl.lo.expand(B, n, n), yl.hi.expand(B, n, n))))
        return MetricEnclosure(M, mdot)

    def centred(self, box, centre, A_box, rho, flow):
        Mc = self(centre)
        me = self.enclose(box, flow())
        dM = iv.sub(me.M, iv.point(Mc))
        dMA = iv.matmul(dM, A_box())
        return Mc, iv.add(iv.add(iv.sym(dMA), me.mdot), iv.scale(2.0 * rho, dM))

    def eig_bounds(self, domain, plant):
        """Gershgorin's discs of the enclosure of M over the domain, and M >= eps I."""
        whole = Interval(domain[None, :, 0], domain[None, :, 1])
        with torch.no_grad():
            Mb = self.enclose(whole).M
        Mb = Interval(Mb.lo[0], Mb.hi[0])
        rad_off = Mb.mag.sum(-1) - Mb.mag.diagonal()
        # the round-off of the disc sums is relative to their terms, not to the (cancelling) result
        err = gamma(self.n + 1) * (Mb.mag.diagonal() + rad_off) + TINY
        m_hi = float((Mb.hi.diagonal() + rad_off + err).max())
        m_lo = float((Mb.lo.diagonal() - rad_off - err).min())
        return max(m_lo, self.eps), m_hi if math.isfinite(m_hi) else math.inf

    def varies_along(self):
        return (self.kernel != 0).any(dim=1)

    def working_words(self):
        n = self.n
        return 12 * n**3 * (self.r + 2) + 12 * self.hidden * n * n
