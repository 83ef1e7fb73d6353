"""The metric M = I (certificate.metric: identity): fixed, never trained."""

from __future__ import annotations

import torch

from ccmcert.model.metrics import DTYPE, FixedMetric, Tensor


class IdentityMetric(FixedMetric):
    """M = I."""

    kind = "identity"
    learned = False

    def __init__(self, n: int):
        super().__init__()
        self.n = n

    def config(self) -> dict:
        return {"kind": self.kind, "n": self.n}

    @classmethod
    def for_system(cls, spec, M0, seed):
        return cls(spec.n)

    @classmethod
    def from_config(cls, cfg, spec, x_star):
        return cls(spec.n)

    def matrix(self) -> Tensor:
        return torch.eye(self.n, dtype=DTYPE)
