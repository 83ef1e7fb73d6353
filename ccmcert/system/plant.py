"""The plant xdot = f(x, p) + g(x, p) u of a `SystemSpec`, compiled: f, g and their derivatives
at points (batched float64) and their enclosures over boxes of states and of parameters.

Every method takes the states and, second, the uncertain parameters p (spec.uncertain; the
exact ones are folded into the expressions). At points, `p` is a (B, P) tensor or None for the
nominal values; over boxes, an Interval (B, P) or None for the whole parameter box, so that an
enclosure a caller asks for without naming p holds for every parameter value the certificate
claims. g may depend on x and p: `g_at`, `g_box`, and the closed-loop Jacobian's term
sum_j u_j dg_j/dx (`input_jacobian`, `input_jacobian_box`); `g` itself is g(x*) at the nominal
parameters (LQR's B, the metric's Ker(g^T)).
"""

from __future__ import annotations

from functools import cached_property

import casadi as ca
import numpy as np
import torch

from ccmcert.arith import affine as af
from ccmcert.arith import interval as iv
from ccmcert.arith._rounding import UNIT, up_sum
from ccmcert.system.compile import CompiledExpr
from ccmcert.errors import UnsupportedOpError
from ccmcert.arith.interval import Interval

# Operations whose derivative CasADi takes as zero across a jump (d|x|/dx = sign(x),
# d sign(x)/dx = 0): where df/dx uses one, its second derivatives say nothing about how
# df/dx varies, and no statement may rest on them (mean value forms, Lipschitz constants).
# atan2 jumps itself (by 2 pi across x <= 0, y = 0) while its derivative is continuous there:
# f is then not smooth either, and over a box where it may jump (CompiledExpr.jumps) the
# enclosures of its derivatives are the whole line (`_unless_jumps`).
NON_SMOOTH = frozenset({"fabs", "sign", "atan2"})

DTYPE = torch.float64
Tensor = torch.Tensor


class Plant:
    """f, df/dx, d2f/dx2 and g of a system, at points and over boxes (module docstring)."""

    def __init__(self, spec):
        self.spec = spec
        self.name = spec.name
        self.n, self.m = spec.n, spec.m
        self._xp = ca.vertcat(spec.x, spec.p)  # the compiled expressions' inputs: states, then parameters
        self._f = CompiledExpr(spec.f_xp, self._xp, f"{spec.name}.f")
        self._jac = CompiledExpr(ca.jacobian(spec.f_xp, spec.x), self._xp, f"{spec.name}.df/dx")
        self.g = torch.tensor(spec.g, dtype=DTYPE)  # (n, m): g(x*) at the nominal parameters
        self.g_varies = not spec.g_constant       # g depends on x or on an uncertain parameter
        if self.g_varies:
            self._g = CompiledExpr(spec.g_xp, self._xp, f"{spec.name}.g")
            # rows: the n*m entries of g (column-major, j*n + i), columns: d/dx_k
            self._dg = CompiledExpr(ca.jacobian(ca.vec(ca.densify(spec.g_xp)), spec.x), self._xp,
                                    f"{spec.name}.dg/dx")
        self.kernel = torch.tensor(spec.kernel, dtype=DTYPE)  # (n, n - m): a basis of Ker(g(x*)^T)
        self.x_star = torch.tensor(spec.x_star, dtype=DTYPE)
        self.u_star = torch.tensor(spec.u_star, dtype=DTYPE)
        # the file's x* enclosed, with the float x* (ccmcert.system.stated): what the residual at x* covers
        box = np.stack([spec.x_star, spec.x_star], axis=1) if spec.x_star_box is None else spec.x_star_box
        box = torch.tensor(box, dtype=DTYPE)
        self.x_star_box = torch.stack([torch.minimum(box[:, 0], self.x_star), torch.maximum(box[:, 1], self.x_star)], 1)
        self.domain = torch.tensor(spec.domain, dtype=DTYPE)
        limits = spec.input_bounds
        self.input_bounds = None if limits is None else torch.tensor(limits, dtype=DTYPE)  # (m, 2) or None
        self.parameters = tuple(spec.uncertain)  # the uncertain parameters, in the order of p
        self.p_nominal = torch.tensor([float(spec.parameters[k]) for k in self.parameters], dtype=DTYPE)
        self.p_box = torch.tensor([list(spec.uncertain[k]) for k in self.parameters], dtype=DTYPE).reshape(-1, 2)

    @property
    def uncertain(self) -> bool:
        return len(self.parameters) > 0

    def _points(self, x: Tensor, p: Tensor | None) -> Tensor:
        """(x, p) as the compiled expressions' input (B, n + P); None: the nominal parameters."""
        if not self.uncertain:
            return x
        if p is None:
            p = self.p_nominal.expand(x.shape[0], -1)
        return torch.cat([x, p.to(x.dtype)], -1)

    def _boxes(self, box: Interval, p: Interval | None) -> Interval:
        """(box, parameter box) as the compiled expressions' input; None: the whole parameter box."""
        if not self.uncertain:
            return box
        if p is None:
            B = box.lo.shape[0]
            p = Interval(self.p_box[:, 0].expand(B, -1), self.p_box[:, 1].expand(B, -1))
        return Interval(torch.cat([box.lo, p.lo], -1), torch.cat([box.hi, p.hi], -1))

    def sample_parameters(self, N: int, gen: torch.Generator) -> Tensor | None:
        """N points of the parameter box, uniform, its corners first (None: no uncertain parameter)."""
        if not self.uncertain:
            return None
        P = len(self.parameters)
        u = torch.rand(N, P, generator=gen, dtype=DTYPE)
        corners = torch.cartesian_prod(*[torch.tensor([0.0, 1.0], dtype=DTYPE)] * P).reshape(-1, P)
        k = min(N, corners.shape[0])
        u[:k] = corners[:k]
        return self.p_box[:, 0] + u * (self.p_box[:, 1] - self.p_box[:, 0])

    # ------------------------------------------------------------------ at points

    def f(self, x: Tensor, p: Tensor | None = None) -> Tensor:
        """(B, n) -> (B, n)"""
        return self._f(self._points(x, p))[..., 0]

    def jacobian(self, x: Tensor, p: Tensor | None = None) -> Tensor:
        """df/dx: (B, n) -> (B, n, n)"""
        return self._jac(self._points(x, p))

    def hessian(self, x: Tensor, p: Tensor | None = None) -> Tensor:
        """d(df/dx)_ij / dx_k: (B, n) -> (B, n, n, n) indexed [b, i, j, k]."""
        B, n = x.shape[0], self.n
        return self._hess(self._points(x, p)).reshape(B, n, n, n).transpose(1, 2)

    def g_at(self, x: Tensor, p: Tensor | None = None) -> Tensor:
        """g(x, p): (B, n) -> (B, n, m)."""
        if not self.g_varies:
            return self.g.expand(x.shape[0], self.n, self.m)
        return self._g(self._points(x, p))

    def input_jacobian(self, x: Tensor, u: Tensor, p: Tensor | None = None) -> Tensor:
        """sum_j u_j dg_j/dx at the points x with inputs u (B, m): (B, n, n); 0 for a constant g."""
        B, n, m = x.shape[0], self.n, self.m
        if not self.g_varies:
            return torch.zeros(B, n, n, dtype=DTYPE)
        dg = self._dg(self._points(x, p)).reshape(B, m, n, n)  # [b, j, i, k]
        return torch.einsum("bjik,bj->bik", dg, u)

    def saturate(self, u: Tensor) -> Tensor:
        """u clipped to the actuator limits (unchanged where there are none): (B, m) -> (B, m)."""
        if self.input_bounds is None:
            return u
        return torch.minimum(torch.maximum(u, self.input_bounds[:, 0]), self.input_bounds[:, 1])

    def closed_loop(self, x: Tensor, u: Tensor, p: Tensor | None = None) -> Tensor:
        """xdot = f(x, p) + g(x, p) u: (B, n), (B, m) -> (B, n)."""
        if not self.g_varies:
            return self.f(x, p) + u @ self.g.T
        return self.f(x, p) + (self.g_at(x, p) @ u.unsqueeze(-1))[..., 0]

    # --------------------------------------------------------------- over boxes

    def f_box(self, box: Interval, p: Interval | None = None) -> Interval:
        """Enclosure of f over each box (B, n) -> (B, n)."""
        r = self._f.interval(self._boxes(box, p))
        return Interval(r.lo[..., 0], r.hi[..., 0])

    def jacobian_box(self, box: Interval, p: Interval | None = None) -> Interval:
        """Enclosure of df/dx over each box (B, n) -> (B, n, n); the whole line over a box where f
        may jump (`_unless_jumps`)."""
        boxes = self._boxes(box, p)
        return _unless_jumps(self._f, boxes, self._jac.interval(boxes))

    def hessian_box(self, box: Interval, p: Interval | None = None) -> Interval:
        """Enclosure of d(df/dx)_ij / dx_k as (B, n, n, n) indexed [b, i, j, k]; the whole line
        over a box where f may jump."""
        boxes = self._boxes(box, p)
        r = _unless_jumps(self._f, boxes, self._hess.interval(boxes))  # (B, n*n, n), row j*n + i (column-major vec)
        B, n = r.lo.shape[0], self.n
        shape = lambda t: t.reshape(B, n, n, n).transpose(1, 2)  # noqa: E731  -> [b, i, j, k]
        return Interval(shape(r.lo), shape(r.hi))

    def g_box(self, box: Interval, p: Interval | None = None) -> Interval:
        """Enclosure of g over each box (B, n) -> (B, n, m) (a point for a constant g)."""
        if not self.g_varies:
            g = self.g.expand(box.lo.shape[0], self.n, self.m)
            return Interval(g, g)
        return self._g.interval(self._boxes(box, p))

    def input_jacobian_box(self, box: Interval, u: Interval, p: Interval | None = None) -> Interval:
        """Enclosure of sum_j u_j dg_j/dx over each box for u in `u` (B, m): (B, n, n)."""
        B, n, m = box.lo.shape[0], self.n, self.m
        if not self.g_varies:
            z = torch.zeros(B, n, n, dtype=DTYPE)
            return Interval(z, z)
        boxes = self._boxes(box, p)
        dg = _unless_jumps(self._g, boxes, self._dg.interval(boxes))  # (B, n*m, n): row j*n + i, column k
        # entry (i, k) = sum_j dg_ij/dx_k u_j: the rows regrouped as (B, n, n, m) [b, i, k, j]
        lo = dg.lo.reshape(B, m, n, n).permute(0, 2, 3, 1)
        hi = dg.hi.reshape(B, m, n, n).permute(0, 2, 3, 1)
        uu = Interval(u.lo[:, None, :, None], u.hi[:, None, :, None])  # (B, 1, m, 1)
        r = iv.matmul(Interval(lo, hi), uu)  # (B, n, n, 1)
        return Interval(r.lo[..., 0], r.hi[..., 0])

    def jacobian_affine(self, box: Interval, p: Interval | None = None) -> af.Affine | None:
        """df/dx over each box as an affine form in the box's coordinates (B, n, n; n symbols):

            df/dx(x) = df/dx(c) + sum_k d(df/dx)/dx_k(xi) (x_k - c_k),  xi in B,

        with df/dx(c) enclosed at the centre and the second derivatives over the box, their
        midpoints the linear part and their radii the error. None unless `smooth`."""
        if not self.smooth:
            return None
        c, r = box.mid, box.rad
        J0 = self.jacobian_box(Interval(c, c), p)  # an interval where the parameters are
        H = self.hessian_box(box, p)  # [b, i, j, k]
        G = H.mid * r[:, None, None, :]
        e = J0.rad + (H.rad * r[:, None, None, :]).sum(-1) + UNIT * af.l1(G)
        e = torch.where(torch.isfinite(e) & torch.isfinite(J0.mid), e, torch.full_like(e, float("inf")))
        return af.Affine(J0.mid, G, up_sum(e, 2 * self.n + 2))

    # ----------------------------------------------------------------- structure

    @cached_property
    def _hess(self) -> CompiledExpr:
        J = ca.densify(ca.jacobian(self.spec.f_xp, self.spec.x))
        # rows: the n*n entries of df/dx (column-major), columns: d/dx_k
        H = ca.jacobian(ca.vec(J), self.spec.x)
        return CompiledExpr(H, self._xp, f"{self.spec.name}.d2f/dx2")

    @cached_property
    def jacobian_varies_along(self) -> Tensor:
        """(n,) bool: the states df/dx depends on (and g and dg/dx where g varies), read from the
        CasADi graph: along the others the plant's part of A(x) is constant."""
        spec = self.spec
        J = ca.jacobian(spec.f_xp, spec.x)
        if self.g_varies:
            J = ca.horzcat(J, ca.densify(spec.g_xp), ca.jacobian(ca.vec(ca.densify(spec.g_xp)), spec.x))
        return torch.tensor([bool(ca.depends_on(J, spec.x[k])) for k in range(self.n)])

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


def _unless_jumps(expr: CompiledExpr, boxes: Interval, r: Interval) -> Interval:
    """r, an enclosure of a derivative of `expr` over each box (B, ...), or the whole line over
    the boxes where `expr` may jump (CompiledExpr.jumps: atan2 across its cut): CasADi's derivative
    is continuous there and misses the jump, so no mean value form or contraction condition
    may rest on it (fails closed, as a pole does)."""
    if not expr.may_jump:
        return r
    mask = expr.jumps(boxes).reshape(-1, *[1] * (r.lo.dim() - 1))
    return Interval(torch.where(mask, -torch.inf, r.lo), torch.where(mask, torch.inf, r.hi))
