"""The metric M = P^T P + eps I (certificate.metric: constant, the default): fixed in x, learned."""

from __future__ import annotations

import torch
from torch import nn

from ccmcert.model.metrics import DTYPE, FixedMetric, Tensor, factor


class ConstantMetric(FixedMetric):
    """M = P^T P + eps I: the float matrix this computes is the metric the certificate is about."""

    kind = "constant"

    def __init__(self, n: int, eps: float = 0.01, M0: Tensor | None = None):
        super().__init__()
        self.n, self.eps = n, float(eps)
        P = torch.eye(n, dtype=DTYPE) if M0 is None else factor(M0, self.eps)
        self.P = nn.Parameter(P.clone())

    def config(self) -> dict:
        return {"kind": self.kind, "n": self.n, "eps": self.eps}

    @classmethod
    def for_system(cls, spec, M0, seed):
        return cls(spec.n, spec.certificate.eps, M0)

    @classmethod
    def from_config(cls, cfg, spec, x_star):
        return cls(spec.n, cfg.get("eps", 0.01))

    def matrix(self) -> Tensor:
        return self.P.T @ self.P + self.eps * torch.eye(self.n, dtype=DTYPE)
