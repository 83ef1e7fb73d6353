"""The slope-restricted controller (paper, eq. (controller)) and the contraction metrics
(identity, constant, neural; docs/theory.md, section 2). All float64, no global torch flags.

Controller (docs/theory.md, section 8):

    u(x) = u* - K (x - x*) + s (N(x) - N(x*))      (anchor: the equilibrium holds exactly)
    u(x) =      - K (x - x*) + s N(x)              (anchor off: the paper's form, trained with l1)
    N(x) = W_o z_L + b_o,  z_l = sigma(W_l z_{l-1} + b_l),  sigma the smooth leaky ReLU.

K is zero without prestabilization, else the LQR gain of the linearization at x*.

Metrics: M = I; M = P^T P + eps I; and the neural contraction metric
M(x) = Gamma(y)^T Gamma(y) + eps I of y = V^T (x - x*), V a basis of Ker(g^T), so that
dM/dx . g = 0 for any weights and Mdot = sum_l dM/dy_l (v_l^T f(x)) does not depend on u.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from .activation import leaky_softplus, leaky_softplus_slope

DTYPE = torch.float64


def _linear(i: int, o: int, gen: torch.Generator, gain: float = 1.0) -> tuple[nn.Parameter, nn.Parameter]:
    W = torch.randn(o, i, generator=gen, dtype=DTYPE) * (gain / math.sqrt(i))
    return nn.Parameter(W), nn.Parameter(torch.zeros(o, dtype=DTYPE))


class Controller(nn.Module):
    def __init__(self, n: int, m: int, hidden: tuple[int, ...], alpha: float, x_star: torch.Tensor,
                 u_star: torch.Tensor, K: torch.Tensor | None = None, scale: float = 1.0,
                 anchor: bool = True, seed: int = 0, out_gain: float = 0.1):
        super().__init__()
        gen = torch.Generator().manual_seed(seed)
        self.n, self.m, self.hidden, self.alpha = n, m, tuple(hidden), float(alpha)
        self.scale, self.anchor = float(scale), bool(anchor)
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        width = n
        for h in self.hidden:
            W, b = _linear(width, h, gen)
            b.data = 0.5 * torch.randn(h, generator=gen, dtype=DTYPE)
            self.weights.append(W)
            self.biases.append(b)
            width = h
        W_o, b_o = _linear(width, m, gen, gain=out_gain)
        self.W_o, self.b_o = W_o, b_o
        self.register_buffer("x_star", x_star.to(DTYPE).clone())
        self.register_buffer("u_star", u_star.to(DTYPE).clone())
        self.register_buffer("K", (torch.zeros(m, n, dtype=DTYPE) if K is None else K.to(DTYPE).clone()))

    def config(self) -> dict:
        return {"n": self.n, "m": self.m, "hidden": list(self.hidden), "alpha": self.alpha,
                "scale": self.scale, "anchor": self.anchor}

    def layers(self) -> list[tuple[torch.Tensor, torch.Tensor]]:
        return [(W, b) for W, b in zip(self.weights, self.biases)]

    def network(self, x: torch.Tensor) -> torch.Tensor:
        z = x
        for W, b in self.layers():
            z = leaky_softplus(z @ W.T + b, self.alpha)
        return z @ self.W_o.T + self.b_o

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """The whole control input, prestabilization included: (B, n) -> (B, m)."""
        lin = -(x - self.x_star) @ self.K.T
        if self.anchor:
            return self.u_star + lin + self.scale * (self.network(x) - self.network(self.x_star[None]))
        return lin + self.scale * self.network(x)

    def jacobian(self, x: torch.Tensor) -> torch.Tensor:
        """du/dx = -K + s W_o D_L W_L ... D_1 W_1 (paper, eq. (Jacobian)): (B, n) -> (B, m, n)."""
        B = x.shape[0]
        J = torch.eye(self.n, dtype=DTYPE).expand(B, self.n, self.n)
        z = x
        for W, b in self.layers():
            pre = z @ W.T + b
            J = leaky_softplus_slope(pre, self.alpha).unsqueeze(-1) * (W @ J)
            z = leaky_softplus(pre, self.alpha)
        return -self.K + self.scale * (self.W_o @ J)


class IdentityMetric(nn.Module):
    kind = "identity"

    def __init__(self, n: int):
        super().__init__()
        self.n = n

    def config(self) -> dict:
        return {"kind": self.kind, "n": self.n}

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.eye(self.n, dtype=DTYPE).expand(x.shape[0], self.n, self.n)

    def mdot(self, x: torch.Tensor, f_x: torch.Tensor) -> torch.Tensor:
        return torch.zeros(x.shape[0], self.n, self.n, dtype=DTYPE)

    @property
    def constant(self) -> bool:
        return True


class ConstantMetric(IdentityMetric):
    """M = P^T P + eps I."""

    kind = "constant"

    def __init__(self, n: int, eps: float = 0.01, M0: torch.Tensor | None = None):
        super().__init__(n)
        self.eps = float(eps)
        if M0 is None:
            P = torch.eye(n, dtype=DTYPE)
        else:
            shifted = M0.to(DTYPE) - self.eps * torch.eye(n, dtype=DTYPE)
            evals, evecs = torch.linalg.eigh(0.5 * (shifted + shifted.T))
            P = (evecs * evals.clamp(min=1e-6).sqrt()) @ evecs.T
        self.P = nn.Parameter(P.clone())

    def config(self) -> dict:
        return {"kind": self.kind, "n": self.n, "eps": self.eps}

    def matrix(self) -> torch.Tensor:
        return self.P.T @ self.P + self.eps * torch.eye(self.n, dtype=DTYPE)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.matrix().expand(x.shape[0], self.n, self.n)


class NeuralMetric(nn.Module):
    """M(x) = Gamma(y)^T Gamma(y) + eps I, y = V^T (x - x*), Gamma(y) = Gamma_0 + mat(W_2 tanh(W_1 y + b_1))."""

    kind = "neural"
    constant = False

    def __init__(self, n: int, kernel: torch.Tensor, x_star: torch.Tensor, hidden: int = 16,
                 eps: float = 0.01, M0: torch.Tensor | None = None, seed: int = 0):
        super().__init__()
        gen = torch.Generator().manual_seed(seed + 1)
        self.n, self.r, self.hidden, self.eps = n, kernel.shape[1], int(hidden), float(eps)
        self.register_buffer("kernel", kernel.to(DTYPE).clone())
        self.register_buffer("x_star", x_star.to(DTYPE).clone())
        self.W1, self.b1 = _linear(self.r, self.hidden, gen)
        self.W2 = nn.Parameter(torch.zeros(n * n, self.hidden, dtype=DTYPE))
        base = ConstantMetric(n, eps, M0).P.detach() if M0 is not None else torch.eye(n, dtype=DTYPE)
        self.G0 = nn.Parameter(base.clone())

    def config(self) -> dict:
        return {"kind": self.kind, "n": self.n, "eps": self.eps, "hidden": self.hidden, "r": self.r}

    def _gamma(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Gamma (B, n, n) and dGamma/dy (B, r, n, n)."""
        y = (x - self.x_star) @ self.kernel
        h = torch.tanh(y @ self.W1.T + self.b1)
        B = x.shape[0]
        gamma = self.G0 + (h @ self.W2.T).reshape(B, self.n, self.n)
        dh = (1.0 - h * h).unsqueeze(-1) * self.W1  # (B, H, r)
        dgamma = torch.einsum("kh,bhl->blk", self.W2, dh).reshape(B, self.r, self.n, self.n)
        return gamma, dgamma

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        gamma, _ = self._gamma(x)
        return gamma.transpose(-1, -2) @ gamma + self.eps * torch.eye(self.n, dtype=DTYPE)

    def dmetric(self, x: torch.Tensor) -> torch.Tensor:
        """dM/dy_l: (B, r, n, n)."""
        gamma, dgamma = self._gamma(x)
        g = gamma.unsqueeze(1)
        return dgamma.transpose(-1, -2) @ g + g.transpose(-1, -2) @ dgamma

    def mdot(self, x: torch.Tensor, xdot: torch.Tensor) -> torch.Tensor:
        """Mdot = sum_l dM/dy_l ydot_l, ydot = V^T xdot, along the closed loop's xdot = f + g u
        (where V^T g = 0 exactly, the u part drops out; a float basis may leave ~1e-16)."""
        ydot = xdot @ self.kernel
        return torch.einsum("blij,bl->bij", self.dmetric(x), ydot)


def make_metric(kind: str, n: int, eps: float, kernel: torch.Tensor, x_star: torch.Tensor,
                M0: torch.Tensor | None = None, hidden: int = 16, seed: int = 0) -> nn.Module:
    if kind == "identity":
        return IdentityMetric(n)
    if kind == "constant":
        return ConstantMetric(n, eps, M0)
    if kind == "neural":
        return NeuralMetric(n, kernel, x_star, hidden, eps, M0, seed)
    raise ValueError(f"unknown metric kind {kind!r}")
