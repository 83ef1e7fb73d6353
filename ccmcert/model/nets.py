"""The slope-restricted controller (paper, eq. (controller)). All float64, no global torch flags.

Controller (docs/theory.md, section 8):

    u(x) = u* - K (x - x*) + s (N(x) - N(x*))      (anchor: the equilibrium holds exactly)
    u(x) =      - K (x - x*) + s N(x)              (anchor off: the paper's form, trained with l1)
    N(x) = W_o z_L + b_o,  z_l = sigma(W_l z_{l-1} + b_l),  sigma the smooth leaky ReLU.

K is zero without prestabilization, else the LQR gain of the linearization at x*.
The contraction metrics are in ccmcert/model/metrics.py.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from ccmcert.model.activation import leaky_softplus, leaky_softplus_slope

MAX_LAYERS, MAX_WIDTH = 16, 4096  # the largest network a file may declare (hidden layers, units per layer)

DTYPE = torch.float64


def linear_init(i: int, o: int, gen: torch.Generator, gain: float = 1.0) -> tuple[nn.Parameter, nn.Parameter]:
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
            W, b = linear_init(width, h, gen)
            b.data = 0.5 * torch.randn(h, generator=gen, dtype=DTYPE)
            self.weights.append(W)
            self.biases.append(b)
            width = h
        W_o, b_o = linear_init(width, m, gen, gain=out_gain)
        self.W_o, self.b_o = W_o, b_o
        self.register_buffer("x_star", x_star.to(DTYPE).clone())
        self.register_buffer("u_star", u_star.to(DTYPE).clone())
        self.register_buffer("K", (torch.zeros(m, n, dtype=DTYPE) if K is None else K.to(DTYPE).clone()))

    def config(self) -> dict:
        return {"n": self.n, "m": self.m, "hidden": list(self.hidden), "alpha": self.alpha,
                "scale": self.scale, "anchor": self.anchor}

    @classmethod
    def from_config(cls, cfg: dict, x_star: torch.Tensor, u_star: torch.Tensor) -> "Controller":
        """The controller a `config()` describes, before its state is loaded (the caller checks
        the config first where it comes from a file)."""
        return cls(cfg["n"], cfg["m"], tuple(cfg["hidden"]), cfg["alpha"], x_star, u_star, None, cfg["scale"],
                   bool(cfg.get("anchor", True)))

    def zero_network(self, bias: bool = True) -> None:
        """u = u* - K (x - x*) (with anchor): the network's output weights (and its bias) set to zero."""
        with torch.no_grad():
            self.W_o.zero_()
            if bias:
                self.b_o.zero_()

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

    def frozen(self):
        """`forward` for fixed weights with N(x*) computed once (a simulation calls it at every
        step): the same operations in the same order, so the same values."""
        if not self.anchor:
            return self.forward
        with torch.no_grad():
            n_star = self.network(self.x_star[None])

        def u(x: torch.Tensor) -> torch.Tensor:
            lin = -(x - self.x_star) @ self.K.T
            return self.u_star + lin + self.scale * (self.network(x) - n_star)
        return u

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
