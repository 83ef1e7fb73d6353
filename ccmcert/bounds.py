"""Bounds: Algorithm 1 (global element-wise bounds of du/dx), per-box enclosures of the
ingredients of Q(x), the exact Q(x) at points, and the structured definiteness test.

    Q(x) = Mdot(x) + Sym[M(x) A(x)] + 2 rho M(x),   A(x) = df/dx(x) + g du/dx(x)

`q_upper_bound` returns, for each box B, a number that is >= lambda_max(Q(x)) for
every x in B (docs/theory.md, section 5): Q is affine in the entries of df/dx and du/dx,
which range over their enclosures; the matrix is rotated into the eigenbasis of Q
at the box centre and tested with lambda_max of the rotated centre-radius form's
majorant diag(C) + |offdiag C| + R and, where that fails and n is small, Rohn's exact
vertex test.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import torch

from . import activation as act
from . import affine as af
from . import equilibrium
from . import interval as iv
from ._rounding import TINY, UNIT, eig_slack, gamma, nan_matmul, up, up_sum
from .interval import Interval
from .nets import Controller, NeuralMetric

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


def _one_layer_terms(ctrl: Controller) -> Tensor:
    """For one hidden layer, du/dx = -K + s sum_i C[:, i] sigma'(pre_i) with the point
    matrix C[(j, k), i] = W_o[j, i] W_1[i, k], shape (m n, h). Each entry of C is one
    rounded product: callers allow gamma_(h+1) instead of gamma_h for the sums with it."""
    (W, _), = ctrl.layers()
    return (ctrl.W_o.unsqueeze(-1) * W.unsqueeze(0)).permute(0, 2, 1).reshape(ctrl.m * ctrl.n, -1)


def _pre_activation(W: Tensor, b: Tensor, z: Interval) -> Interval:
    """W z + b over z (B, k) -> (B, h), in midpoint-radius form: with z in [c - r, c + r] the
    exact range is W c + b +- |W| r (the same as Func1's endpoint form), in three matrix
    products. Round-off: gamma_(k+1) of the magnitudes of W c + b, gamma_k of |W| r, and the
    two roundings of c +- r; NaN (from 0 * inf) becomes the whole line."""
    c, r = z.mid, z.rad
    absW = W.abs()
    k = W.shape[-1]
    pm = c @ W.T + b
    pr = r @ absW.T
    err = gamma(k + 1) * (c.abs() @ absW.T + b.abs()) + gamma(k) * pr
    err = err + 2.0 * UNIT * (pm.abs() + pr + err)
    return iv.outward(pm - pr - err, pm + pr + err)


def _jacobian_natural(ctrl: Controller, box: Interval) -> tuple[Interval, list[Interval]]:
    """Interval bound propagation of du/dx, and the pre-activation intervals per layer."""
    B = box.lo.shape[0]
    if len(ctrl.hidden) == 1:
        # sum_i C[:, i] [sigma'](pre_i): the same enclosure as the factor-by-factor products
        # below (each term takes its extreme alone either way), as two (m n, h) matrix products.
        W, b = ctrl.layers()[0]
        pre = _pre_activation(W, b, box)
        slope = act.activation_slope(pre, ctrl.alpha)  # (B, h), > 0
        # s C and -K folded in: each entry of s C is two rounded products (gamma_(h+2)), and
        # the addition of -K one more rounding on the magnitudes.
        C = ctrl.scale * _one_layer_terms(ctrl)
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
        pre = _pre_activation(W, b, z)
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
            J = af.linear(_one_layer_terms(ctrl), d, extra_terms=1)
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
    nat, pres = _jacobian_natural(ctrl, box)
    if not affine:
        return nat
    return intersect(nat, controller_jacobian_affine(ctrl, box, pres).interval())


def intersect(a: Interval, b: Interval) -> Interval:
    """The intersection of two enclosures of the same quantity."""
    return Interval(torch.maximum(a.lo, b.lo), torch.minimum(a.hi, b.hi))


# ------------------------------------------------------- metric over boxes


def controller_value_box(ctrl: Controller, box: Interval) -> Interval:
    """Enclosure of u(x) over each box (B, n) -> (B, m), by interval propagation."""
    def network(z: Interval) -> Interval:
        for W, b in ctrl.layers():
            z = act.activation(_pre_activation(W, b, z), ctrl.alpha)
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


def kernel_residual(metric: NeuralMetric, g: Tensor) -> Tensor:
    """An entry-wise upper bound of |V^T g| (r, m) for the metric's basis V of Ker(g^T):
    exactly 0 when V is made of unit vectors on the rows where g is zero (spec.py does so
    whenever it can); about 1e-16 |g| for a basis from the SVD."""
    V = metric.kernel
    res = ((V.T @ g).abs() + gamma(V.shape[0]) * (V.abs().T @ g.abs())) * (1.0 + 4 * UNIT)
    touch = ((V != 0).to(DTYPE).T @ (g != 0).to(DTYPE)) > 0  # some product V_ki g_kj is non-zero
    return torch.where(touch, res + 1e-300, res)  # (underflow); exactly 0 where no product is


def neural_metric_box(metric: NeuralMetric, box: Interval, f_box: Interval, g: Tensor,
                      ctrl: Controller | None = None) -> tuple[Interval, Interval]:
    """Enclosures of M and Mdot over each box (interval forward mode): (B, n, n) each.

    Mdot = sum_l dM/dy_l ydot_l with ydot = V^T (f(x) + g u(x)) = V^T f(x) + (V^T g) u(x):
    the second term vanishes when V^T g = 0 exactly; otherwise it is enclosed with an
    enclosure of u over the box from `ctrl`, and without a controller Mdot is the whole line
    (fail closed; callers that want M alone pass none)."""
    B, n, r = box.lo.shape[0], metric.n, metric.r
    xs = iv.sub(box, iv.point(metric.x_star.expand_as(box.lo)))
    y = iv.matmul_point(metric.kernel.T, Interval(xs.lo.unsqueeze(-1), xs.hi.unsqueeze(-1)))
    pre = iv.add(iv.matmul_point(metric.W1, y), iv.point(metric.b1.unsqueeze(-1)))  # (B, H, 1)
    h = iv.tanh(pre)
    dh = iv.sub(iv.point(torch.ones_like(h.lo)), iv.sq(h))  # 1 - tanh^2, (B, H, 1)
    gamma_flat = iv.matmul_point(metric.W2, h)  # (B, n*n, 1)
    gamma = iv.add(iv.point(metric.G0.expand(B, n, n)),
                   Interval(gamma_flat.lo.reshape(B, n, n), gamma_flat.hi.reshape(B, n, n)))
    eye = metric.eps * torch.eye(n, dtype=DTYPE)
    gammaT = Interval(gamma.lo.transpose(-1, -2), gamma.hi.transpose(-1, -2))
    M = iv.add(iv.matmul(gammaT, gamma), iv.point(eye.expand(B, n, n)))
    # ydot = V^T f(x) + (V^T g) u(x) over the box
    ydot = iv.matmul_point(metric.kernel.T, Interval(f_box.lo.unsqueeze(-1), f_box.hi.unsqueeze(-1)))  # (B, r, 1)
    res = kernel_residual(metric, g)
    if bool((res > 0).any()):
        if ctrl is None:
            ydot = iv.whole(ydot.lo)
        else:
            u_box = controller_value_box(ctrl, box)
            extra = up(nan_matmul(res, u_box.mag.unsqueeze(-1)))  # >= |(V^T g) u|
            ydot = iv.outward(ydot.lo - extra, ydot.hi + extra)
    mdot = iv.point(torch.zeros(B, n, n, dtype=DTYPE))
    for l in range(r):
        dpre = iv.mul(dh, iv.point(metric.W1[:, l].reshape(1, -1, 1).expand_as(dh.lo)))  # (B, H, 1)
        dg_flat = iv.matmul_point(metric.W2, dpre)
        dg = Interval(dg_flat.lo.reshape(B, n, n), dg_flat.hi.reshape(B, n, n))
        dgT = Interval(dg.lo.transpose(-1, -2), dg.hi.transpose(-1, -2))
        dM = iv.add(iv.matmul(dgT, gamma), iv.matmul(gammaT, dg))
        yl = Interval(ydot.lo[:, l, 0].reshape(B, 1, 1), ydot.hi[:, l, 0].reshape(B, 1, 1))
        mdot = iv.add(mdot, iv.mul(dM, Interval(yl.lo.expand(B, n, n), yl.hi.expand(B, n, n))))
    return M, mdot


# ------------------------------------------------------------- Q at points


@dataclass
class ClosedLoop:
    """What the certificate is about: dynamics, controller, metric and rate."""

    dynamics: object
    controller: Controller
    metric: torch.nn.Module
    rho: float
    delta: float = 0.0  # the leaf margin: Rohn's test runs only where the cheap bound misses it

    def q_matrix(self, x: torch.Tensor) -> torch.Tensor:
        """Q(x) exactly (to float64 round-off): (B, n) -> (B, n, n)."""
        dyn = self.dynamics
        A = dyn.jacobian(x) + dyn.g @ self.controller.jacobian(x)
        M = self.metric(x)
        MA = M @ A
        Q = MA + MA.transpose(-1, -2) + 2.0 * self.rho * M
        if not self.metric.constant:  # Mdot along the closed loop, xdot = f + g u
            Q = Q + self.metric.mdot(x, dyn.f(x) + self.controller(x) @ dyn.g.T)
        return 0.5 * (Q + Q.transpose(-1, -2))

    def lambda_max(self, x: torch.Tensor) -> torch.Tensor:
        return torch.linalg.eigvalsh(self.q_matrix(x))[..., -1]


def q_enclosure_at(loop: ClosedLoop, x: Tensor) -> Interval:
    """An enclosure of Q(x) at the points x (B, n): every term by outward-rounded interval
    arithmetic on the degenerate boxes [x, x]. A counterexample rests on it, not on the float
    value of Q(x), which may cancel terms far larger than itself."""
    dyn, ctrl, metric = loop.dynamics, loop.controller, loop.metric
    box = Interval(x, x)
    du, _ = _jacobian_natural(ctrl, box)
    A = iv.add(dyn.jacobian_interval(box), iv.matmul_point(dyn.g, du))
    if metric.constant:
        M = metric(x[:1])[0]  # the float matrix the certificate is about
        return iv.add(iv.sym(iv.matmul_point(M, A)), iv.scale(2.0 * loop.rho, iv.point(M.expand_as(A.lo))))
    M_box, mdot = neural_metric_box(metric, box, dyn.f_interval(box), dyn.g, ctrl)
    return iv.add(iv.add(iv.sym(iv.matmul(M_box, A)), mdot), iv.scale(2.0 * loop.rho, M_box))


def lambda_max_lower(Q: Interval) -> Tensor:
    """A lower bound of lambda_max(S) for every symmetric S in Q (B, n, n): the Rayleigh quotient
    v^T S v / v^T v at the top eigenvector v of the midpoint (any v gives a lower bound), bounded
    below by interval arithmetic. -inf where Q is not finite."""
    mid = 0.5 * (Q.mid + Q.mid.transpose(-1, -2))
    finite = torch.isfinite(Q.lo).flatten(1).all(1) & torch.isfinite(Q.hi).flatten(1).all(1)
    mid = torch.where(finite[:, None, None], mid, torch.zeros_like(mid))
    v = torch.linalg.eigh(mid)[1][..., -1]  # (B, n)
    w = v.unsqueeze(-1) * v.unsqueeze(-2)
    terms = torch.where(w >= 0, w * Q.lo, w * Q.hi)
    n = v.shape[-1]
    mag = (w.abs() * Q.mag).flatten(1).sum(1)
    num = terms.flatten(1).sum(1) - gamma(n * n + 2) * mag - TINY
    vv = v.square().sum(1)
    den = torch.where(num > 0, vv * (1.0 + gamma(n + 1)), vv * (1.0 - gamma(n + 1)))
    low = num / den
    low = low - low.abs() * UNIT
    return torch.where(finite & torch.isfinite(low), low, torch.full_like(low, -math.inf))


def metric_eig_bounds(metric, domain: Tensor, dyn) -> tuple[float, float]:
    """m- <= lambda_min(M(x)) and lambda_max(M(x)) <= m+ for every x in the domain: for a
    constant metric from the eigenvalues of the float matrix and the solver's error bound, for a
    neural metric from Gershgorin's discs of its enclosure over the domain (and M >= eps I)."""
    if metric.constant:
        M = metric(domain[None, :, 0].clamp(-1e300, 1e300))[0].detach()
        ev, slack = torch.linalg.eigvalsh(M), float(eig_slack(M))
        return float(ev[0]) - slack, float(ev[-1]) + slack
    whole = Interval(domain[None, :, 0], domain[None, :, 1])
    with torch.no_grad():
        Mb, _ = neural_metric_box(metric, whole, dyn.f_interval(whole), dyn.g)  # M only
    Mb = Interval(Mb.lo[0], Mb.hi[0])
    rad_off = Mb.mag.sum(-1) - Mb.mag.diagonal()
    m_hi = float((Mb.hi.diagonal() + rad_off).max()) * (1.0 + gamma(metric.n)) + TINY
    m_lo = float((Mb.lo.diagonal() - rad_off).min())
    m_lo = m_lo - abs(m_lo) * gamma(metric.n) - TINY
    return max(m_lo, metric.eps), m_hi


def closed_loop_residual(loop: ClosedLoop) -> float:
    """A sound bound of |f(x*) + g u(x*)|_2 for the certificate's controller (ccmcert.equilibrium)."""
    dyn = loop.dynamics
    xs = dyn.x_star[None]
    with torch.no_grad():
        f_star = dyn.f_interval(Interval(xs, xs))
        u_star = controller_value_box(loop.controller, Interval(xs, xs))
    return equilibrium.residual_bound(f_star[0], dyn.g, u_star[0])


# ------------------------------------------------- the structured region test


SIGNIFICANT = 1e-9  # weights below this share of the batch's largest get the cheap bound


def _sym_abs_terms(a: torch.Tensor, b: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """An entry-wise upper bound of sum_{i,j} w[:, i, j] |a_i b_j^T + b_j a_i^T| with
    a (B, n, I), b (B, n, J), w (B, I, J) >= 0.

    Exact (each rank-two term's absolute value) for the pairs (i, j) whose weight is
    significant somewhere in the batch; for the others, |a_i b_j^T + b_j a_i^T| <=
    |a_i| |b_j|^T + |b_j| |a_i|^T, which sums by matrix products. Constant entries of df/dx
    carry only round-off-sized weights, so on sparse Jacobians most pairs take the cheap path."""
    peak = w.amax(0)  # (I, J)
    sig = (peak > SIGNIFICANT * peak.max()) | ~torch.isfinite(peak)
    ii, jj = sig.nonzero(as_tuple=True)
    R = torch.zeros(a.shape[0], a.shape[1], b.shape[1], dtype=a.dtype)
    if ii.numel():
        T = torch.einsum("bpk,bqk->bkpq", a[:, :, ii], b[:, :, jj])
        T = (T + T.transpose(-1, -2)).abs()
        R = torch.einsum("bk,bkpq->bpq", w[:, ii, jj], T)
    if ii.numel() < sig.numel():
        rest = torch.where(sig, torch.zeros_like(w), w)
        A, Bm = a.abs(), b.abs()
        cheap = A @ rest @ Bm.transpose(-1, -2)
        R = R + cheap + cheap.transpose(-1, -2)
    return R


def _rohn_lambda_max(C: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
    """max over sign vectors z (z_1 = 1) of lambda_max(C + T_z R T_z): exact lambda_max bound
    of the symmetric interval matrix [C - R, C + R] (Rohn 1994)."""
    n = C.shape[-1]
    signs = torch.tensor([(1.0,) + s for s in itertools.product((1.0, -1.0), repeat=n - 1)], dtype=DTYPE)
    zz = signs.unsqueeze(-1) * signs.unsqueeze(-2)  # (S, n, n)
    mats = C.unsqueeze(1) + zz.unsqueeze(0) * R.unsqueeze(1)  # (B, S, n, n)
    lam = torch.linalg.eigvalsh(mats)[..., -1]
    norm = mats.flatten(-2).norm(dim=-1)
    lam = torch.where(torch.isfinite(mats).flatten(-2).all(-1), lam + 16 * n * UNIT * norm + 1e-300,
                      torch.full_like(lam, float("inf")))  # eigvalsh may hide a NaN
    return lam.max(dim=1).values


ROHN_MAX_N = 8


def _deviation(a: Interval, c: Tensor) -> Tensor:
    """A bound of |v - c| over v in a (rounded up)."""
    return up(torch.maximum(a.hi - c, c - a.lo))


def _affine_radius(Mc: Tensor, g: Tensor, V: Tensor, VtM: Tensor, VtMg: Tensor, df_aff: af.Affine | None,
                   du_aff: af.Affine, df_r: Tensor, ok: Tensor) -> Tensor:
    """The radius of V^T (Q(x) - Q_c) V over the box from the affine forms (inf where
    they are not usable): with df/dx = c + sum_k G_k eps_k + d and du/dx likewise,

        Q(x) - Q_c = sum_k eps_k Q_k + Sym[M d_df] + Sym[M g d_du],  Q_k = Sym[M (G_df,k + g G_du,k)],

    so |V^T (Q(x) - Q_c) V| <= sum_k |V^T Q_k V| + the interval terms of the errors, plus
    the round-off of forming and rotating the Q_k. Without an affine form of df/dx (a
    non-smooth f) its interval radius stands in as the error and G_df = 0."""
    Gdu = g @ du_aff.G.movedim(-1, 1)  # (B, k, n, n): g G_du,k
    A_k = Gdu if df_aff is None else df_aff.G.movedim(-1, 1) + Gdu
    MA = Mc.unsqueeze(1) @ A_k
    Q_k = MA + MA.transpose(-1, -2)
    Vt = V.transpose(-1, -2)
    R = (Vt.unsqueeze(1) @ Q_k @ V.unsqueeze(1)).abs().sum(1)
    e_df = df_r if df_aff is None else df_aff.e
    R = R + _sym_abs_terms(VtM, Vt, e_df) + _sym_abs_terms(VtMg, Vt, du_aff.e)
    n = Mc.shape[-1]
    # The round-off of forming Q_k = Sym[M A_k] and of the rotations (V^T M, V^T M g included),
    # for the linear parts and for the error terms: |M| times their sizes, made symmetric as
    # the error Delta + Delta^T of a symmetrised product is.
    size = A_k.abs().sum(1) if df_aff is None else af.l1(df_aff.G) + g.abs() @ af.l1(du_aff.G)
    H = Mc.abs() @ (size + e_df + g.abs() @ du_aff.e)
    mags = H + H.transpose(-1, -2) + Q_k.abs().sum(1)
    absV = V.abs()
    R = R + (6 * n + 12) * UNIT * (absV.transpose(-1, -2) @ mags @ absV)
    R = up_sum(R, n * n + A_k.shape[1] + 8)
    usable = ok[:, None, None] & torch.isfinite(R)
    return torch.where(usable, R, torch.full_like(R, float("inf")))


def q_upper_bound(loop: ClosedLoop, box: Interval, df: Interval | None = None, train: bool = False,
                  affine: bool = True) -> torch.Tensor:
    """Upper bound of lambda_max(Q(x)) over each box (B, n) -> (B,). Sound (docs/theory.md).

    `train=True` keeps the bound differentiable for the learner: the rotation V is
    detached (the bound holds for any invertible V) and Rohn's test is skipped.
    `affine=True` adds the affine forms of df/dx and du/dx: the radius of V^T Q V about its
    centre is then the element-wise smaller of the interval radius and the affine one."""
    dyn, ctrl, metric = loop.dynamics, loop.controller, loop.metric
    B, n = box.lo.shape
    rho = loop.rho
    g = dyn.g
    if df is None:
        df = dyn.jacobian_interval(box)  # (B, n, n)
    du, pres = _jacobian_natural(ctrl, box)  # (B, m, n)
    du_aff = df_aff = None
    if affine:
        du_aff = controller_jacobian_affine(ctrl, box, pres)
        du = intersect(du, du_aff.interval())
        df_aff = dyn.jacobian_affine(box)
    centre = box.mid

    # The metric at the centre; for a neural metric, the enclosed remainder
    # Sym[(M - Mc) A] + Mdot + 2 rho (M - Mc) goes into the radius (centred form).
    if metric.constant:
        Mc = metric(centre[:1]).expand(B, n, n)
        rem = None
    else:
        Mc = metric(centre)
        f_box = dyn.f_interval(box)
        M_box, mdot_box = neural_metric_box(metric, box, f_box, g, ctrl)
        dM = iv.sub(M_box, iv.point(Mc))
        A_box = iv.add(df, iv.matmul_point(g, du))
        dMA = iv.matmul(dM, A_box)
        rem = iv.add(iv.add(iv.sym(dMA), mdot_box), iv.scale(2.0 * rho, dM))

    # Two centres for the rotated test, each box keeping the smaller bound: the intervals'
    # midpoints (best on wide boxes, where the value at the box centre may sit far from the
    # middle of an interval), and the affine forms' centres, the values at the box centre
    # (best on small boxes, where the affine radius is second order).
    ub, C, R, bad = _rotated_bound(loop, Mc, df.mid, du.mid, df.rad, du.rad, rem, None, train)
    bad_all = bad  # boxes with no usable centre
    others = []  # the centre not taken, for a second try of Rohn's test
    if du_aff is not None:
        ok = torch.isfinite(du_aff.c).flatten(1).all(1)
        df_c = df.mid
        if df_aff is not None:
            ok &= torch.isfinite(df_aff.c).flatten(1).all(1)
            df_c = torch.where(ok[:, None, None], df_aff.c, df_c)
        du_c = torch.where(ok[:, None, None], du_aff.c, du.mid)
        ub2, C2, R2, bad2 = _rotated_bound(loop, Mc, df_c, du_c, _deviation(df, df_c), _deviation(du, du_c), rem,
                                           (df_aff, du_aff, ok), train)
        take = (ub2 < ub) & ~bad2
        t3 = take[:, None, None]
        others.append((torch.where(t3, C, C2), torch.where(t3, R, R2), torch.where(take, bad, bad2)))
        ub = torch.where(take, ub2, ub)
        C, R = torch.where(t3, C2, C), torch.where(t3, R2, R)
        bad, bad_all = torch.where(take, bad2, bad), bad & bad2
    if n <= ROHN_MAX_N and not train:
        for Ck, Rk, bad_k in [(C, R, bad)] + others:
            todo = (ub > -loop.delta) & ~bad_k
            if bool(todo.any()):
                ub = ub.clone()
                ub[todo] = torch.minimum(ub[todo], _rohn_lambda_max(Ck[todo], Rk[todo]))
    ub = torch.where(bad_all, torch.full_like(ub, float("inf")), ub)
    return torch.where(torch.isnan(ub), torch.full_like(ub, float("inf")), ub)


def _rotated_bound(loop: ClosedLoop, Mc: Tensor, df_c: Tensor, du_c: Tensor, df_r: Tensor, du_r: Tensor,
                   rem: Interval | None, aff: tuple | None, train: bool) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The rotated centre-radius test about the centres df_c, du_c of df/dx and du/dx, whose
    deviations over the box are at most df_r, du_r (and, with `aff` = (df form or None,
    du form, usable), also as the affine forms say): the bound lambda_max(X) per box, the
    rotated centre C and radius R (for Rohn's test) and the boxes with non-finite data."""
    g, rho = loop.dynamics.g, loop.rho
    B, n = df_c.shape[0], df_c.shape[-1]
    A_c = df_c + g @ du_c
    MA = Mc @ A_c
    Q_c = MA + MA.transpose(-1, -2) + 2.0 * rho * Mc
    if rem is not None:
        Q_c = Q_c + rem.mid
    Q_c = 0.5 * (Q_c + Q_c.transpose(-1, -2))
    bad = ~torch.isfinite(Q_c).flatten(1).all(1) | ~torch.isfinite(df_r).flatten(1).all(1) | ~torch.isfinite(du_r).flatten(1).all(1)
    Q_c = torch.where(bad[:, None, None], torch.zeros_like(Q_c), Q_c)
    df_r = torch.where(bad[:, None, None], torch.zeros_like(df_r), df_r)
    du_r = torch.where(bad[:, None, None], torch.zeros_like(du_r), du_r)
    if rem is not None:
        rem = Interval(torch.where(bad[:, None, None], torch.zeros_like(rem.lo), rem.lo),
                       torch.where(bad[:, None, None], torch.zeros_like(rem.hi), rem.hi))

    _, V = torch.linalg.eigh(Q_c.detach())  # any invertible V: congruence keeps definiteness
    Vt = V.transpose(-1, -2)
    C = Vt @ Q_c @ V
    VtM = Vt @ Mc  # columns a_i = V^T M e_i
    VtMg = VtM @ g
    R = _sym_abs_terms(VtM, Vt, df_r)  # df entries (i, j): Sym[M e_i e_j^T]
    R = R + _sym_abs_terms(VtMg, Vt, du_r)  # du entries (a, j): Sym[M g e_a e_j^T]
    absV = V.abs()
    if aff is not None:
        df_aff, du_aff, ok = aff
        R = torch.minimum(R, _affine_radius(Mc, g, V, VtM, VtMg, df_aff, du_aff, df_r, ok))
    # Round-off of Q_c and C: |fl - exact| <= gamma (|V|^T G |V|), G >= |terms| of Q_c.
    # G bounds the magnitudes summed while forming Q_c (A_c = df_c + g du_c included).
    # Symmetric, as the error of a symmetrised product is; the radii are included for the
    # round-off of V^T M and V^T M g that multiplies them in R.
    H = Mc.abs() @ (df_c.abs() + df_r + g.abs() @ (du_c.abs() + du_r))
    G = H + H.transpose(-1, -2) + 2.0 * rho * Mc.abs()
    if rem is not None:
        R = R + absV.transpose(-1, -2) @ rem.rad @ absV
        G = G + rem.mid.abs()
    G = torch.where(bad[:, None, None], torch.zeros_like(G), G)
    R = R + (6 * n + 12) * UNIT * (absV.transpose(-1, -2) @ (G + Q_c.abs()) @ absV)
    R = R * (1.0 + 4 * (n * n + 8) * UNIT) + 1e-300  # round-off of the non-negative sums in R
    R = 0.5 * (R + R.transpose(-1, -2))

    # For every unit v and symmetric E with |E| <= R: v^T (C + E) v <= |v|^T X |v| with
    # X = diag(C) + |offdiag(C)| + R, so lambda_max <= lambda_max(X) (X has non-negative
    # off-diagonals: the Collatz-Wielandt bound). It is no larger than Gershgorin's row sums
    # of X nor than lambda_max(C) + lambda_max(R), and where the eigenvalues of C are apart
    # the off-diagonal radii enter only to second order. X is formed with non-negative sums
    # (inflated by their round-off: lambda_max(X) grows with its off-diagonals) and the
    # eigenvalue solver's error is covered by `slack`.
    diagC = C.diagonal(dim1=-2, dim2=-1)
    P = ((C - torch.diag_embed(diagC)).abs() + R) * (1.0 + 4 * UNIT)
    X = torch.diag_embed(diagC) + P
    slack = 16 * n * UNIT * X.flatten(-2).norm(dim=-1) + 1e-300
    ub = torch.linalg.eigvalsh(X)[..., -1] + slack
    # eigvalsh may return finite values for a matrix with NaN entries: fail closed explicitly
    bad = bad | ~torch.isfinite(X).flatten(1).all(1)
    ub = torch.where(bad | torch.isnan(ub), torch.full_like(ub, float("inf")), ub)
    return ub, C, R, bad


def bytes_per_box(loop: ClosedLoop) -> int:
    """An upper estimate of the working memory of `q_upper_bound` per box (bytes), from the
    largest temporaries: the rotated radius terms (n^4 and m n^3), the interval Jacobian
    through the network (n per neuron), Rohn's vertex matrices, the neural metric's
    interval products, the affine forms. Measured peaks were 40-50% of this on the shipped
    systems (bench: resident-set growth of one call on 4096 boxes)."""
    n, m = loop.dynamics.n, loop.dynamics.m
    neurons = sum(loop.controller.hidden)
    words = 3 * n**4 + 3 * m * n**3 + 12 * n * neurons + 64 * n * n
    # the affine forms: the activation's grids, the (h, n, n) tangent forms, d2f/dx2 and the Q_j
    words += 12 * (af.PIECES + 1) * neurons + 4 * n * n * neurons + 16 * n**3
    if n <= ROHN_MAX_N:
        words += 3 * 2 ** (n - 1) * n * n
    if not loop.metric.constant:
        words += 12 * n**3 * (loop.metric.r + 2) + 12 * loop.metric.hidden * n * n
    return 8 * words
