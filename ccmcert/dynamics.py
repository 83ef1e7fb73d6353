"""The open-loop dynamics of a `SystemSpec`, compiled: f, df/dx and d2f/dx2 as
batched float64 torch functions and as interval enclosures over boxes."""

from __future__ import annotations

from functools import cached_property

import casadi as ca
import torch

from .compile import CompiledExpr
from .interval import Interval

DTYPE = torch.float64


class Dynamics:
    def __init__(self, spec):
        self.spec = spec
        self.n, self.m = spec.n, spec.m
        self._f = CompiledExpr(spec.f, spec.x, f"{spec.name}.f")
        self._jac = CompiledExpr(spec.jacobian, spec.x, f"{spec.name}.df/dx")
        self.g = torch.tensor(spec.g, dtype=DTYPE)
        self.kernel = torch.tensor(spec.kernel, dtype=DTYPE)
        self.x_star = torch.tensor(spec.x_star, dtype=DTYPE)
        self.u_star = torch.tensor(spec.u_star, dtype=DTYPE)
        self.domain = torch.tensor(spec.domain, dtype=DTYPE)

    @cached_property
    def _hess(self) -> CompiledExpr:
        J = ca.densify(self.spec.jacobian)
        # rows: the n*n entries of df/dx (column-major), columns: d/dx_k
        H = ca.jacobian(ca.vec(J), self.spec.x)
        return CompiledExpr(H, self.spec.x, f"{self.spec.name}.d2f/dx2")

    def f(self, x: torch.Tensor) -> torch.Tensor:
        """(B, n) -> (B, n)"""
        return self._f(x)[..., 0]

    def jacobian(self, x: torch.Tensor) -> torch.Tensor:
        """df/dx: (B, n) -> (B, n, n)"""
        return self._jac(x)

    def closed_loop(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return self.f(x) + u @ self.g.T

    def f_interval(self, box: Interval) -> Interval:
        r = self._f.interval(box)
        return Interval(r.lo[..., 0], r.hi[..., 0])

    def jacobian_interval(self, box: Interval) -> Interval:
        return self._jac.interval(box)

    def hessian_interval(self, box: Interval) -> Interval:
        """Enclosure of d(df/dx)_ij / dx_k as (B, n, n, n) indexed [b, i, j, k]."""
        r = self._hess.interval(box)  # (B, n*n, n), row index j*n + i (column-major vec)
        B, n = r.lo.shape[0], self.n
        shape = lambda t: t.reshape(B, n, n, n).transpose(1, 2)  # noqa: E731  -> [b, i, j, k]
        return Interval(shape(r.lo), shape(r.hi))

    def hessian(self, x: torch.Tensor) -> torch.Tensor:
        B, n = x.shape[0], self.n
        return self._hess(x).reshape(B, n, n, n).transpose(1, 2)
