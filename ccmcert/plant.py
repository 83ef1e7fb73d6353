"""The plant xdot = f(x, p) + g(x, p) u of a `SystemSpec`, compiled: f, g and their derivatives
at points (batched float64) and their enclosures over boxes of states and of parameters.

Every method takes the states and, second, the parameters: `p` is an Interval of shape (B, P)
or None for the nominal values. Today every parameter is a point, folded into the expressions
when the file is parsed, and g is constant; a parameter box other than the nominal point is
refused (it would otherwise be silently ignored). Interval parameters and g(x) are additions
to this class, not rewrites of its callers.
"""

from __future__ import annotations

from functools import cached_property

import casadi as ca
import torch

from . import affine as af
from ._rounding import UNIT, up_sum
from .compile import CompiledExpr
from .errors import ConfigError, UnsupportedOpError
from .interval import Interval

# Operations whose derivative CasADi takes as zero across a jump (d|x|/dx = sign(x),
# d sign(x)/dx = 0): where df/dx uses one, its second derivatives say nothing about how
# df/dx varies, and no statement may rest on them (mean value forms, Lipschitz constants).
NON_SMOOTH = frozenset({"fabs", "sign"})

DTYPE = torch.float64
Tensor = torch.Tensor


class Plant:
    """f, df/dx, d2f/dx2 and g of a system, at points and over boxes (module docstring)."""

    def __init__(self, spec):
        self.spec = spec
        self.name = spec.name
        self.n, self.m = spec.n, spec.m
        self._f = CompiledExpr(spec.f, spec.x, f"{spec.name}.f")
        self._jac = CompiledExpr(spec.jacobian, spec.x, f"{spec.name}.df/dx")
        self.g = torch.tensor(spec.g, dtype=DTYPE)  # (n, m): constant
        self.kernel = torch.tensor(spec.kernel, dtype=DTYPE)  # (n, n - m): a basis of Ker(g^T)
        self.x_star = torch.tensor(spec.x_star, dtype=DTYPE)
        self.u_star = torch.tensor(spec.u_star, dtype=DTYPE)
        self.domain = torch.tensor(spec.domain, dtype=DTYPE)
        limits = spec.input_bounds
        self.input_bounds = None if limits is None else torch.tensor(limits, dtype=DTYPE)  # (m, 2) or None
        self.parameters = tuple(spec.parameters)
        self.p_nominal = torch.tensor([float(v) for v in spec.parameters.values()], dtype=DTYPE)

    def _nominal(self, p) -> None:
        """Fail closed on parameters (a box, or points) this plant cannot take into account."""
        if p is None:
            return
        lo, hi = (p.lo, p.hi) if isinstance(p, Interval) else (p, p)
        if not (bool((lo == self.p_nominal).all()) and bool((hi == self.p_nominal).all())):
            raise ConfigError(f"{self.name}: the parameters are folded into f at their nominal values "
                              f"{self.p_nominal.tolist()}; another parameter box cannot be enclosed")

    # ------------------------------------------------------------------ at points

    def f(self, x: Tensor, p: Tensor | None = None) -> Tensor:
        """(B, n) -> (B, n)"""
        self._nominal(p)
        return self._f(x)[..., 0]

    def jacobian(self, x: Tensor, p: Tensor | None = None) -> Tensor:
        """df/dx: (B, n) -> (B, n, n)"""
        self._nominal(p)
        return self._jac(x)

    def hessian(self, x: Tensor, p: Tensor | None = None) -> Tensor:
        """d(df/dx)_ij / dx_k: (B, n) -> (B, n, n, n) indexed [b, i, j, k]."""
        self._nominal(p)
        B, n = x.shape[0], self.n
        return self._hess(x).reshape(B, n, n, n).transpose(1, 2)

    def saturate(self, u: Tensor) -> Tensor:
        """u clipped to the actuator limits (unchanged where there are none): (B, m) -> (B, m)."""
        if self.input_bounds is None:
            return u
        return torch.minimum(torch.maximum(u, self.input_bounds[:, 0]), self.input_bounds[:, 1])

    def closed_loop(self, x: Tensor, u: Tensor, p: Tensor | None = None) -> Tensor:
        """xdot = f(x) + g u: (B, n), (B, m) -> (B, n)."""
        return self.f(x, p) + u @ self.g.T

    # --------------------------------------------------------------- over boxes

    def f_box(self, box: Interval, p: Interval | None = None) -> Interval:
        """Enclosure of f over each box (B, n) -> (B, n)."""
        self._nominal(p)
        r = self._f.interval(box)
        return Interval(r.lo[..., 0], r.hi[..., 0])

    def jacobian_box(self, box: Interval, p: Interval | None = None) -> Interval:
        """Enclosure of df/dx over each box (B, n) -> (B, n, n)."""
        self._nominal(p)
        return self._jac.interval(box)

    def hessian_box(self, box: Interval, p: Interval | None = None) -> Interval:
        """Enclosure of d(df/dx)_ij / dx_k as (B, n, n, n) indexed [b, i, j, k]."""
        self._nominal(p)
        r = self._hess.interval(box)  # (B, n*n, n), row index j*n + i (column-major vec)
        B, n = r.lo.shape[0], self.n
        shape = lambda t: t.reshape(B, n, n, n).transpose(1, 2)  # noqa: E731  -> [b, i, j, k]
        return Interval(shape(r.lo), shape(r.hi))

    def jacobian_affine(self, box: Interval, p: Interval | None = None) -> af.Affine | None:
        """df/dx over each box as an affine form in the box's coordinates (B, n, n; n symbols):

            df/dx(x) = df/dx(c) + sum_k d(df/dx)/dx_k(xi) (x_k - c_k),  xi in B,

        with df/dx(c) enclosed at the centre and the second derivatives over the box, their
        midpoints the linear part and their radii the error. None unless `smooth`."""
        if not self.smooth:
            return None
        self._nominal(p)
        c, r = box.mid, box.rad
        J0 = self._jac.interval(Interval(c, c))
        H = self.hessian_box(box)  # [b, i, j, k]
        G = H.mid * r[:, None, None, :]
        e = J0.rad + (H.rad * r[:, None, None, :]).sum(-1) + UNIT * af.l1(G)
        e = torch.where(torch.isfinite(e) & torch.isfinite(J0.mid), e, torch.full_like(e, float("inf")))
        return af.Affine(J0.mid, G, up_sum(e, 2 * self.n + 2))

    # ----------------------------------------------------------------- structure

    @cached_property
    def _hess(self) -> CompiledExpr:
        J = ca.densify(self.spec.jacobian)
        # rows: the n*n entries of df/dx (column-major), columns: d/dx_k
        H = ca.jacobian(ca.vec(J), self.spec.x)
        return CompiledExpr(H, self.spec.x, f"{self.spec.name}.d2f/dx2")

    @cached_property
    def smooth(self) -> bool:
        """df/dx is continuously differentiable wherever it is defined, so d2f/dx2 bounds
        its variation: no |.| or sign in f or df/dx, and d2f/dx2 has an interval rule for
        every operation it uses."""
        if NON_SMOOTH & (self._f.op_names | self._jac.op_names):
            return False
        try:
            self._hess
        except UnsupportedOpError:
            return False
        return True
