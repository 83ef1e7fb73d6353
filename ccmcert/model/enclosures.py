"""Enclosures of the controller over boxes: Algorithm 1 (global element-wise bounds of du/dx,
for all x in R^n), and per box the interval bound propagation of u and du/dx, the affine form of
du/dx (first-order Taylor model), and their intersection (docs/theory.md, sections 3 and 5.1).
"""

from __future__ import annotations

import math

import torch

from ccmcert.model import activation as act
from ccmcert.arith import affine as af
from ccmcert.arith import interval as iv
from ccmcert.arith._rounding import UNIT, gamma
from ccmcert.arith.interval import Interval
from ccmcert.model.nets import Controller

Tensor = torch.Tensor
DTYPE = torch.float64


# ------------------------------------------------------------------ Algorithm 1


def algorithm1(ctrl: Controller) -> Interval:
    """Global element-wise bounds of du/dx (paper, Algorithm 1), for all x in R^n.

    L = U = I; per layer Func1 with W_l then Func2 with the slope bounds (alpha, 1);
    finally Func1 with W_o, the output scale s and the linear part -K.
    """
    n = ctrl.n
    I = torch.eye(n, dtype=DTYPE)
    J = Interval(I, I)
    for W, _ in ctrl.layers():
        J = iv.matmul_point(W, J)
        J = iv.slope_diag(ctrl.alpha, 1.0, J)
    J = iv.scale(ctrl.scale, iv.matmul_point(ctrl.W_o, J))
    return iv.add(J, iv.point(-ctrl.K))


def one_layer_terms(ctrl: Controller) -> Tensor:
    """For one hidden layer, du/dx = -K + s sum_i C[:, i] sigma'(pre_i) with the point
    matrix C[(j, k), i] = W_o[j, i] W_1[i, k], shape (m n, h). Each entry of C is one
    rounded product: callers allow gamma_(h+1) instead of gamma_h for the sums with it."""
    (W, _), = ctrl.layers()
    return (ctrl.W_o.unsqueeze(-1) * W.unsqueeze(0)).permute(0, 2, 1).reshape(ctrl.m * ctrl.n, -1)


def pre_activation(W: Tensor, b: Tensor, z: Interval) -> Interval:
    """W z + b over z (B, k) -> (B, h), in midpoint-radius form: with z in [c - r, c + r] the
    exact range is W c + b +- |W| r (the same as Func1's endpoint form), in three matrix
    products. Round-off: gamma_(k+1) of the magnitudes of W c + b, gamma_k of |W| r, and the
    two roundings of c +- r; NaN (from 0 * inf) becomes the whole line. Boxes with an infinite
    side take `_pre_activation_unbounded`."""
    finite = iv.bounded_rows(z)
    if bool(finite.all()):
        return _pre_activation_bounded(W, b, z)
    f2 = finite[:, None]
    safe = Interval(torch.where(f2, z.lo, torch.zeros_like(z.lo)), torch.where(f2, z.hi, torch.zeros_like(z.hi)))
    inside, outside = _pre_activation_bounded(W, b, safe), _pre_activation_unbounded(W, b, z)
    return Interval(torch.where(f2, inside.lo, outside.lo), torch.where(f2, inside.hi, outside.hi))


def _pre_activation_unbounded(W: Tensor, b: Tensor, z: Interval) -> Interval:
    """W z + b where some z_k has an infinite end (docs/theory.md 10.1), in endpoint form: an end
    of a neuron's range is -inf (+inf) where a nonzero weight meets an infinite end of z in that
    direction, else the finite sum over the finite ends. The infinite ends never enter the
    arithmetic (they are replaced by 0 and flagged), so the bounds and their gradients stay
    free of inf - inf and 0 * inf."""
    Wp, Wm = W.clamp(min=0.0), W.clamp(max=0.0)
    lo_inf, hi_inf = torch.isinf(z.lo), torch.isinf(z.hi)
    zlo = torch.where(lo_inf, torch.zeros_like(z.lo), z.lo)
    zhi = torch.where(hi_inf, torch.zeros_like(z.hi), z.hi)
    lo = zlo @ Wp.T + zhi @ Wm.T + b
    hi = zhi @ Wp.T + zlo @ Wm.T + b
    err = gamma(W.shape[-1] + 1) * (torch.maximum(zlo.abs(), zhi.abs()) @ W.abs().T + b.abs())
    down_inf = (lo_inf.to(W.dtype) @ (Wp > 0).to(W.dtype).T + hi_inf.to(W.dtype) @ (Wm < 0).to(W.dtype).T) > 0
    up_inf = (hi_inf.to(W.dtype) @ (Wp > 0).to(W.dtype).T + lo_inf.to(W.dtype) @ (Wm < 0).to(W.dtype).T) > 0
    r = iv.outward(lo - err, hi + err)
    return Interval(torch.where(down_inf, torch.full_like(r.lo, -math.inf), r.lo),
                    torch.where(up_inf, torch.full_like(r.hi, math.inf), r.hi))


def _pre_activation_bounded(W: Tensor, b: Tensor, z: Interval) -> Interval:
    """`pre_activation` on bounded boxes (midpoint-radius form)."""
    c, r = z.mid, z.rad
    absW = W.abs()
    k = W.shape[-1]
    pm = c @ W.T + b
    pr = r @ absW.T
    err = gamma(k + 1) * (c.abs() @ absW.T + b.abs()) + gamma(k) * pr
    err = err + 2.0 * UNIT * (pm.abs() + pr + err)
    return iv.outward(pm - pr - err, pm + pr + err)


def jacobian_natural(ctrl: Controller, box: Interval) -> tuple[Interval, list[Interval]]:
    """Interval bound propagation of du/dx, and the pre-activation intervals per layer."""
    B = box.lo.shape[0]
    if len(ctrl.hidden) == 1:
        # sum_i C[:, i] [sigma'](pre_i): the same enclosure as the factor-by-factor products
        # below (each term takes its extreme alone either way), as two (m n, h) matrix products.
        W, b = ctrl.layers()[0]
        pre = pre_activation(W, b, box)
        slope = act.activation_slope(pre, ctrl.alpha)  # (B, h), > 0
        # s C and -K folded in: each entry of s C is two rounded products (gamma_(h+2)), and
        # the addition of -K one more rounding on the magnitudes.
        C = ctrl.scale * one_layer_terms(ctrl)
        Cp, Cm = C.clamp(min=0.0), C.clamp(max=0.0)
        K = ctrl.K.reshape(1, -1)
        lo = slope.lo @ Cp.T + slope.hi @ Cm.T - K
        hi = slope.hi @ Cp.T + slope.lo @ Cm.T - K
        err = gamma(C.shape[-1] + 2) * (slope.hi @ C.abs().T)
        err = err + 2.0 * UNIT * (torch.maximum(lo.abs(), hi.abs()) + K.abs() + err)
        J = iv.outward(lo - err, hi + err)
        return Interval(J.lo.reshape(B, ctrl.m, ctrl.n), J.hi.reshape(B, ctrl.m, ctrl.n)), [pre]
    z = box
    J: Interval | None = None
    pres: list[Interval] = []
    for W, b in ctrl.layers():
        pre = pre_activation(W, b, z)
        pres.append(pre)
        slope = act.activation_slope(pre, ctrl.alpha)
        if J is None:
            WJ = iv.point(W.expand(B, *W.shape))
        else:
            WJ = iv.matmul_point(W, J)
        J = iv.mul(Interval(slope.lo.unsqueeze(-1), slope.hi.unsqueeze(-1)), WJ)
        z = act.activation(pre, ctrl.alpha)
    if J is None:
        out = iv.point(ctrl.W_o.expand(B, *ctrl.W_o.shape))
    else:
        out = iv.matmul_point(ctrl.W_o, J)
    return iv.add(iv.scale(ctrl.scale, out), iv.point(-ctrl.K)), pres


def _rows(a: af.Affine) -> af.Affine:
    """A per-neuron form (B, h) as a column (B, h, 1), to scale the rows of a matrix."""
    return af.Affine(a.c.unsqueeze(-1), a.G.unsqueeze(-2), a.e.unsqueeze(-1),
                     None if a.g1 is None else a.g1.unsqueeze(-1))


def controller_jacobian_affine(ctrl: Controller, box: Interval, pres: list[Interval] | None = None) -> af.Affine:
    """du/dx over each box as an affine form in the box's coordinates: (B, m, n) with n noise symbols.

    The same forward pass as the interval propagation, in affine arithmetic: the
    pre-activations are affine in x, sigma and sigma' are linearised by the mean value
    theorem (with sigma' and sigma'' enclosed over the pre-activation's range, tightened by
    `pres`), and the products D_l (W_l T_{l-1}) keep their linear parts. The error is
    second order in the box's width, so on small boxes the enclosure approaches the true
    range of each entry (docs/theory.md, section 5)."""
    alpha = ctrl.alpha
    layers = ctrl.layers()
    z = af.from_box(box)
    T: af.Affine | None = None
    for l, (W, b) in enumerate(layers):
        p = af.linear(W, z, b)  # (B, h)
        P = p.interval() if pres is None else intersect(p.interval(), pres[l])
        t, finite = af.grid(P)  # one grid and one logistic evaluation serve sigma and sigma'
        s = torch.sigmoid(t)
        d = act.linearise_slope(p, t, finite, s, alpha)
        if len(layers) == 1:  # du/dx = -K + s C d: one product with the (m n, h) term matrix
            B, n = box.lo.shape
            J = af.linear(one_layer_terms(ctrl), d, extra_terms=1)
            J = af.Affine(J.c.reshape(B, ctrl.m, n), J.G.reshape(B, ctrl.m, n, -1), J.e.reshape(B, ctrl.m, n))
            return af.scale_add(ctrl.scale, J, -ctrl.K)
        T = af.mul_point(_rows(d), W) if T is None else af.mul(_rows(d), af.linear(W, T))
        if l + 1 < len(layers):
            z = act.linearise_value(p, t, finite, s, alpha)
    if T is None:
        B, n = box.lo.shape
        T = af.Affine(torch.eye(n, dtype=DTYPE).expand(B, n, n), torch.zeros(B, n, n, n, dtype=DTYPE),
                      torch.zeros(B, n, n, dtype=DTYPE))
    return af.scale_add(ctrl.scale, af.linear(ctrl.W_o, T), -ctrl.K)


def controller_jacobian_box(ctrl: Controller, box: Interval, affine: bool = True) -> Interval:
    """Enclosure of du/dx over each box (B, n) -> (B, m, n).

    Interval bound propagation gives each neuron's pre-activation interval [l, h];
    sigma' is increasing, so its slope lies in [sigma'(l), sigma'(h)] within (alpha, 1).
    Never looser than Algorithm 1, and shrinks to the point Jacobian with the box. With
    `affine`, intersected with the affine form's enclosure (`controller_jacobian_affine`):
    both contain every du/dx(x), x in B, so their intersection does too."""
    nat, pres = jacobian_natural(ctrl, box)
    if not affine:
        return nat
    return intersect(nat, controller_jacobian_affine(ctrl, box, pres).interval())


def intersect(a: Interval, b: Interval) -> Interval:
    """The intersection of two enclosures of the same quantity."""
    return Interval(torch.maximum(a.lo, b.lo), torch.minimum(a.hi, b.hi))


def controller_value_box(ctrl: Controller, box: Interval) -> Interval:
    """Enclosure of u(x) over each box (B, n) -> (B, m), by interval propagation."""
    def network(z: Interval) -> Interval:
        for W, b in ctrl.layers():
            z = act.activation(pre_activation(W, b, z), ctrl.alpha)
        out = iv.add(iv.matmul_point(ctrl.W_o, Interval(z.lo.unsqueeze(-1), z.hi.unsqueeze(-1))),
                     iv.point(ctrl.b_o.unsqueeze(-1)))
        return Interval(out.lo[..., 0], out.hi[..., 0])

    xs = iv.sub(box, iv.point(ctrl.x_star.expand_as(box.lo)))
    lin = iv.matmul_point(-ctrl.K, Interval(xs.lo.unsqueeze(-1), xs.hi.unsqueeze(-1)))
    lin = Interval(lin.lo[..., 0], lin.hi[..., 0])
    N = network(box)
    if not ctrl.anchor:
        return iv.add(lin, iv.scale(ctrl.scale, N))
    star = ctrl.x_star[None].expand_as(box.lo)
    N_star = network(Interval(star, star))
    u = iv.add(lin, iv.scale(ctrl.scale, iv.sub(N, N_star)))
    return iv.add(u, iv.point(ctrl.u_star.expand_as(u.lo)))
