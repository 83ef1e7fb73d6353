"""A second, toy kind of obligation for the contract test (tests/test_obligations.py): the whole
kind is this module and its `@register` line, as a new obligation of ccmcert would be.

Parabola(c, k): x_k - x_k^2 <= c on every leaf. Its maximum is 1/4 (at x_k = 1/2), so it holds
on any X for c >= 1/4 and fails near x_k = 1/2 for c < 1/4. On a box [a, b] the bound
b - min x_k^2 is loose by the interval dependency (on [-1, 1]: 1 against 1/4), so the search
must split along x_k, and along x_k only (`varies_along`)."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ccmcert.arith._rounding import down, up
from ccmcert.claims.obligations import register


@register("parabola")
@dataclass(frozen=True, eq=False)
class Parabola:
    c: float
    k: int = 0
    n: int = 2
    name: str = "parabola"
    quantity = "x_k - x_k^2"
    refuted_above = 0.0

    @property
    def threshold(self) -> float:
        return 0.0

    def claim(self) -> str:
        return f"x_{self.k} - x_{self.k}^2 <= {self.c:g}"

    def summary(self) -> dict:
        return {"parabola_c": self.c}

    def bounds(self, box):
        lo, hi = box.lo[:, self.k], box.hi[:, self.k]
        sq_min = torch.where((lo <= 0) & (hi >= 0), torch.zeros_like(lo), down(torch.minimum(lo * lo, hi * hi)))
        return up(up(hi - sq_min) - self.c)

    def refute(self, x):
        v = x[:, self.k]
        return down(down(v - up(v * v)) - self.c)

    def violation(self, x, low: float):
        v = float(x[self.k])
        return f"x_{self.k} - x_{self.k}^2 - {self.c:g} >= {low:.6g} > 0 at x = {x.tolist()}", v - v * v - self.c

    def bytes_per_box(self) -> int:
        return 256

    def varies_along(self):
        return torch.arange(self.n) == self.k

    def describe(self, loop_index) -> dict:
        return {"c": self.c, "k": self.k, "n": self.n, "name": self.name}

    @classmethod
    def from_description(cls, d: dict, loops):
        return cls(d["c"], d["k"], d["n"], d["name"])
