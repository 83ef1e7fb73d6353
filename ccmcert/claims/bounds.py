"""The structured definiteness test of Q over boxes, and Q's enclosure at points.

    Q(x) = Mdot(x) + Sym[M(x) A(x)] + 2 rho M(x),   A(x) = df/dx + sum_j u_j(x) dg_j/dx + g(x) du/dx

(the sum and g(x) for an input matrix that varies with x or with uncertain parameters; a
constant g contributes g du/dx only). A is assembled three ways, each for its use: in floats at
points (ClosedLoop.jacobian, which ranks candidate points), in intervals at points
(`q_enclosure_at`, which proves a counterexample) and over boxes split into the parts the
structured test rotates separately (`_enclose`: df/dx with the g terms, du/dx, and g at a centre).

`q_upper_bound` returns, for each box B, a number that is >= lambda_max(Q(x)) for every x in
B (docs/theory.md, section 5): Q is affine in the entries of df/dx and du/dx, which range over
their enclosures (interval and affine, ccmcert.model.enclosures); the matrix is rotated into the
eigenbasis of Q at a centre, tested with the majorant lambda_max(diag C + |offdiag C| + R)
about two centres (the intervals' midpoints and the affine forms' centres), and, where that
misses and n is small, with Rohn's exact vertex test (ccmcert.arith.definiteness).

`q_enclosure_at` and `lambda_max_lower` give the sound lower bound a counterexample rests on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ccmcert.arith import affine as af
from ccmcert.arith import interval as iv
from ccmcert.arith._rounding import TINY, UNIT, gamma, up, up_sum
from ccmcert.arith.definiteness import ROHN_MAX_N, majorant_lambda_max, rohn_lambda_max, sym_abs_terms
from ccmcert.model.enclosures import controller_jacobian_affine, controller_value_box, intersect, jacobian_natural
from ccmcert.arith.interval import Interval
from ccmcert.model.loop import ClosedLoop

Tensor = torch.Tensor
DTYPE = torch.float64
INF = float("inf")


# ------------------------------------------------------------- Q at points


def q_enclosure_at(loop: ClosedLoop, x: Tensor, p: Interval | None = None) -> Interval:
    """An enclosure of Q(x) at the points x (B, n): every term by outward-rounded interval
    arithmetic on the degenerate boxes [x, x]. A counterexample rests on it, not on the float
    value of Q(x), which may cancel terms far larger than itself. The uncertain parameters range
    over `p` (B, P), or without it over their whole box (a positive lower bound then holds for
    every parameter value)."""
    plant = loop.plant
    box = Interval(x, x)
    du, _ = jacobian_natural(loop.controller, box)
    t = _input_terms(loop, box, p)
    if t is not None:
        A = iv.add(iv.add(plant.jacobian_box(box, p), t.dgu), iv.matmul(t.G, du))
    else:
        A = iv.add(plant.jacobian_box(box, p), iv.matmul_point(plant.g, du))
    me = loop.metric.enclose(box, _flow(loop, box, p, t))
    return me.plus_mdot(iv.add(iv.sym(me.times(A)), iv.scale(2.0 * loop.rho, me.M)))


def lambda_max_lower(Q: Interval) -> Tensor:
    """A lower bound of lambda_max(S) for every symmetric S in Q (B, n, n): the Rayleigh quotient
    v^T S v / v^T v at the top eigenvector v of the midpoint (any v gives a lower bound), bounded
    below by interval arithmetic. -inf where Q is not finite."""
    mid = 0.5 * (Q.mid + Q.mid.transpose(-1, -2))
    finite = torch.isfinite(Q.lo).flatten(1).all(1) & torch.isfinite(Q.hi).flatten(1).all(1)
    mid = torch.where(finite[:, None, None], mid, torch.zeros_like(mid))
    v = torch.linalg.eigh(mid)[1][..., -1]  # (B, n)
    # Components below 2^-400 are set to 0 (any v gives a lower bound): v_i v_j then never
    # underflows, and the products w Q that do are covered by TINY.
    v = torch.where(v.abs() < 2.0**-400, torch.zeros_like(v), v)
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


@dataclass(frozen=True)
class _InputTerms:
    """Where g varies, over the boxes: g's enclosure G, u's enclosure and sum_j u_j dg_j/dx."""

    G: Interval
    u: Interval
    dgu: Interval


def _input_terms(loop: ClosedLoop, box: Interval, p: Interval | None = None) -> _InputTerms | None:
    """The enclosures of the terms a varying g adds to A(x) (None for a constant g)."""
    plant = loop.plant
    if not plant.g_varies:
        return None
    u = controller_value_box(loop.controller, box)
    return _InputTerms(plant.g_box(box, p), u, plant.input_jacobian_box(box, u, p))


def _flow(loop: ClosedLoop, box: Interval, p: Interval | None, t: _InputTerms | None):
    """The flow over the boxes for the metric's Mdot, reusing g's and u's enclosures where computed."""
    return loop.flow_box(box, p, g=None if t is None else t.G, u=None if t is None else t.u)


# ------------------------------------------------- the structured region test


@dataclass(frozen=True)
class _Enclosures:
    """df/dx and du/dx over the boxes: intervals (du intersected with its affine form) and the
    affine forms (None where not used or, for df/dx, where f is not smooth); and the matrix g
    that multiplies du/dx: the constant g, or, where g varies, its midpoint over each box
    (B, n, m), the rest of A (sum_j u_j dg_j/dx + (g(x) - g) du/dx) then enclosed in df."""

    df: Interval
    du: Interval
    df_aff: af.Affine | None
    du_aff: af.Affine | None
    g: Tensor
    terms: _InputTerms | None = None  # where g varies (reused by the metric's Mdot)


@dataclass(frozen=True)
class _Centre:
    """A centre of the rotated test: df/dx and du/dx there, their deviations over the box, and
    the affine forms (df form or None, du form, usable) for the affine radius, if any."""

    df: Tensor
    du: Tensor
    df_r: Tensor
    du_r: Tensor
    aff: tuple | None = None


@dataclass(frozen=True)
class _Rotated:
    """The rotated test about one centre: the bound, the rotated centre C and radius R (for
    Rohn's test), and the boxes with non-finite data."""

    ub: Tensor
    C: Tensor
    R: Tensor
    bad: Tensor


@dataclass(frozen=True)
class PlantBoxes:
    """What the bound uses of the plant alone over some boxes: df/dx enclosed as an interval and as
    an affine form (None where f is not smooth or the affine forms are off). No weight changes
    them, so training computes them once for a round's boxes and takes rows at every step. They
    keep the boxes they enclose: q_upper_bound refuses them for any other boxes."""

    box: Interval
    df: Interval
    df_aff: af.Affine | None

    def rows(self, idx: Tensor) -> "PlantBoxes":
        """The enclosures of the boxes idx (a long tensor of row indices)."""
        a = self.df_aff
        return PlantBoxes(Interval(self.box.lo[idx], self.box.hi[idx]), Interval(self.df.lo[idx], self.df.hi[idx]),
                          None if a is None else af.Affine(a.c[idx], a.G[idx], a.e[idx],
                                                           None if a.g1 is None else a.g1[idx]))

    def encloses(self, box: Interval) -> bool:
        """Whether these are the enclosures of exactly these boxes (same order)."""
        return torch.equal(self.box.lo, box.lo) and torch.equal(self.box.hi, box.hi)


def plant_boxes(loop: ClosedLoop, box: Interval, affine: bool = True) -> PlantBoxes:
    """The plant's enclosures over the boxes, exactly as q_upper_bound computes them."""
    df = loop.plant.jacobian_box(box)  # (B, n, n)
    return PlantBoxes(box, df, _df_affine(loop, box) if affine else None)


def _df_affine(loop: ClosedLoop, box: Interval) -> af.Affine | None:
    """df/dx's affine form over the boxes (unbounded boxes: that of [0, 0], marked unusable)."""
    bounded = iv.bounded_rows(box)
    df_aff = loop.plant.jacobian_affine(_bounded_or_zero(box, bounded))
    return None if df_aff is None else _unusable(df_aff, bounded)


def _bounded_or_zero(box: Interval, bounded: Tensor) -> Interval:
    if bool(bounded.all()):
        return box
    b2 = bounded[:, None]
    return Interval(torch.where(b2, box.lo, torch.zeros_like(box.lo)), torch.where(b2, box.hi, torch.zeros_like(box.hi)))


def _enclose(loop: ClosedLoop, box: Interval, plant_enc: PlantBoxes | None, affine: bool) -> _Enclosures:
    plant, ctrl = loop.plant, loop.controller
    if plant_enc is None:
        plant_enc = plant_boxes(loop, box, affine)
    elif not plant_enc.encloses(box):
        raise ValueError("q_upper_bound: the plant's enclosures were computed for other boxes")
    df = plant_enc.df
    du, pres = jacobian_natural(ctrl, box)  # (B, m, n)
    du_aff = df_aff = None
    if affine:
        du_aff, bounded = _du_affine(loop, box, pres)
        df_aff = plant_enc.df_aff
        du = _where_box(bounded, intersect(du, du_aff.interval()), du)
    t = _input_terms(loop, box)
    if t is None:
        return _Enclosures(df, du, df_aff, du_aff, plant.g)
    # A = df/dx + sum_j u_j dg_j/dx + g(x) du/dx = [df/dx + sum_j u_j dg_j/dx + (g(x) - g_c) du/dx] + g_c du/dx
    g_c = torch.where(torch.isfinite(t.G.mid), t.G.mid, torch.zeros_like(t.G.mid))
    rest = iv.add(t.dgu, iv.matmul(iv.sub(t.G, iv.point(g_c)), du))
    return _Enclosures(iv.add(df, rest), du, _plus_interval(df_aff, rest), du_aff, g_c, t)


def _du_affine(loop: ClosedLoop, box: Interval, pres: list[Interval]) -> tuple:
    """The affine form of du/dx over the boxes, and which boxes are bounded. An affine form is a
    Taylor model about a finite centre: on an unbounded box it says nothing, so such a box gets
    the form of the degenerate box [0, 0] in its place, with an infinite error (never used: its
    interval is the whole line and its centre is marked unusable). The infinite ends never enter
    the arithmetic, so no gradient meets inf - inf or 0 * inf."""
    bounded = iv.bounded_rows(box)
    if not bool(bounded.all()):
        b2 = bounded[:, None]
        box = _bounded_or_zero(box, bounded)
        pres = [Interval(torch.where(b2, p.lo, torch.full_like(p.lo, -INF)), torch.where(b2, p.hi, torch.full_like(p.hi, INF)))
                for p in pres]
    return _unusable(controller_jacobian_affine(loop.controller, box, pres), bounded), bounded


def _unusable(a: af.Affine, bounded: Tensor) -> af.Affine:
    """The form with its centre set to NaN on the unbounded boxes (detached: no gradient), which
    the rotated test reads as unusable (`_affine_centre`)."""
    if bool(bounded.all()):
        return a
    mask = bounded.reshape(-1, *([1] * (a.c.dim() - 1)))
    c = torch.where(mask, a.c, torch.full_like(a.c, math.nan).detach())
    return af.Affine(c, a.G, a.e, a.g1)


def _where_box(mask: Tensor, a: Interval, b: Interval) -> Interval:
    """Per box, a where mask else b."""
    m = mask.reshape(-1, *([1] * (a.lo.dim() - 1)))
    return Interval(torch.where(m, a.lo, b.lo), torch.where(m, a.hi, b.hi))


def _centre_point(box: Interval) -> Tensor:
    """The point the metric is centred at: the box's midpoint, or on an unbounded box a finite
    point inside it (any point of the box keeps the centred form sound)."""
    bounded = iv.bounded_rows(box)[:, None]
    if bool(bounded.all()):
        return box.mid
    return torch.where(bounded, box.mid, iv.inside_point(box.lo, box.hi))


def _plus_interval(a: af.Affine | None, r: Interval) -> af.Affine | None:
    """The affine form a + r for an interval r: the centre moves to c + mid(r) (its round-off and
    r's radius go into the error term)."""
    if a is None:
        return None
    c = a.c + r.mid
    e = a.e + r.rad + UNIT * (c.abs() + a.c.abs() + r.mid.abs())
    e = torch.where(torch.isfinite(e) & torch.isfinite(c), e, torch.full_like(e, INF))
    return af.Affine(c, a.G, up(e))


def _deviation(a: Interval, c: Tensor) -> Tensor:
    """A bound of |v - c| over v in a (rounded up)."""
    return up(torch.maximum(a.hi - c, c - a.lo))


def _affine_centre(e: _Enclosures) -> _Centre:
    """The affine forms' centres (the values at the box centre), where finite."""
    ok = torch.isfinite(e.du_aff.c).flatten(1).all(1)
    df_c = e.df.mid
    if e.df_aff is not None:
        ok &= torch.isfinite(e.df_aff.c).flatten(1).all(1)
        df_c = torch.where(ok[:, None, None], e.df_aff.c, df_c)
    du_c = torch.where(ok[:, None, None], e.du_aff.c, e.du.mid)
    return _Centre(df_c, du_c, _deviation(e.df, df_c), _deviation(e.du, du_c), (e.df_aff, e.du_aff, ok))


def q_upper_bound(loop: ClosedLoop, box: Interval, plant: PlantBoxes | None = None, train: bool = False,
                  affine: bool = True, rohn_above: float = 0.0) -> Tensor:
    """Upper bound of lambda_max(Q(x)) over each box (B, n) -> (B,). Sound (docs/theory.md).

    `train=True` keeps the bound differentiable for the learner: the rotation V is
    detached (the bound holds for any invertible V) and Rohn's test is skipped.
    `affine=True` adds the affine forms of df/dx and du/dx: the radius of V^T Q V about its
    centre is then the element-wise smaller of the interval radius and the affine one.
    Rohn's test runs on the boxes whose bound is above `rohn_above` (the search passes its
    leaf threshold -delta; +inf never runs it). `plant`: the plant's enclosures over these
    boxes where the caller has them (`plant_boxes`, with the same `affine`)."""
    e = _enclose(loop, box, plant, affine)
    g = e.g
    # The metric at the centre; for a state-dependent metric the enclosed remainder
    # Sym[(M - Mc) A] + Mdot + 2 rho (M - Mc) goes into the radius (centred form).
    Mc, rem = loop.metric.centred(box, _centre_point(box), lambda: iv.add(e.df, iv.matmul_point(g, e.du)), loop.rho,
                                  lambda: _flow(loop, box, None, e.terms))
    # Two centres, each box keeping the smaller bound: the intervals' midpoints (best on wide
    # boxes, where the value at the box centre may sit far from the middle of an interval),
    # and the affine forms' centres (best on small boxes, where the affine radius is second order).
    best = _rotated_bound(loop, Mc, _Centre(e.df.mid, e.du.mid, e.df.rad, e.du.rad), rem, g)
    bad_all, tries = best.bad, [best]
    if e.du_aff is not None:
        second = _rotated_bound(loop, Mc, _affine_centre(e), rem, g)
        best, other = _smaller(best, second)
        bad_all, tries = bad_all & second.bad, [best, other]
    ub = best.ub
    if box.lo.shape[-1] <= ROHN_MAX_N and not train:
        ub = _rohn(ub, tries, rohn_above)
    ub = torch.where(bad_all, torch.full_like(ub, INF), ub)
    return torch.where(torch.isnan(ub), torch.full_like(ub, INF), ub)


def _smaller(a: _Rotated, b: _Rotated) -> tuple[_Rotated, _Rotated]:
    """Per box, the try with the smaller bound (b where usable and smaller), and the other."""
    take = (b.ub < a.ub) & ~b.bad
    t3 = take[:, None, None]
    best = _Rotated(torch.where(take, b.ub, a.ub), torch.where(t3, b.C, a.C), torch.where(t3, b.R, a.R),
                    torch.where(take, b.bad, a.bad))
    other = _Rotated(torch.where(take, a.ub, b.ub), torch.where(t3, a.C, b.C), torch.where(t3, a.R, b.R),
                     torch.where(take, a.bad, b.bad))
    return best, other


def _rohn(ub: Tensor, tries: list[_Rotated], above: float) -> Tensor:
    """Rohn's exact vertex test about each centre, on the boxes still above the threshold."""
    for t in tries:
        todo = (ub > above) & ~t.bad
        if bool(todo.any()):
            ub = ub.clone()
            ub[todo] = torch.minimum(ub[todo], rohn_lambda_max(t.C[todo], t.R[todo]))
    return ub


def _centre_matrix(loop: ClosedLoop, Mc: Tensor, c: _Centre, rem: Interval | None, g: Tensor):
    """Q at the centre (symmetrised), the boxes with non-finite data, and the centre (values and
    radii) and remainder with those boxes zeroed (they fail closed at the end)."""
    rho = loop.rho

    def finite(t: Tensor) -> Tensor:
        return torch.isfinite(t).flatten(1).all(1)

    # Non-finite data are zeroed before any product (the box fails closed at the end), so that
    # neither the bound nor its gradient meets inf - inf or 0 * inf.
    bad = ~(finite(c.df) & finite(c.du) & finite(c.df_r) & finite(c.du_r))
    if rem is not None:
        bad = bad | ~(finite(rem.lo) & finite(rem.hi))
    b3 = bad[:, None, None]

    def zeroed(t: Tensor) -> Tensor:
        return torch.where(b3, torch.zeros_like(t), t)

    df_c, du_c, df_r, du_r = zeroed(c.df), zeroed(c.du), zeroed(c.df_r), zeroed(c.du_r)
    if rem is not None:
        rem = Interval(zeroed(rem.lo), zeroed(rem.hi))
    A_c = df_c + g @ du_c
    MA = Mc @ A_c
    Q_c = MA + MA.transpose(-1, -2) + 2.0 * rho * Mc
    if rem is not None:
        Q_c = Q_c + rem.mid
    Q_c = 0.5 * (Q_c + Q_c.transpose(-1, -2))
    bad = bad | ~finite(Q_c)
    Q_c = torch.where(bad[:, None, None], torch.zeros_like(Q_c), Q_c)
    return Q_c, bad, _Centre(df_c, du_c, df_r, du_r, c.aff), rem


def _rotated_bound(loop: ClosedLoop, Mc: Tensor, c: _Centre, rem: Interval | None, g: Tensor) -> _Rotated:
    """The rotated centre-radius test about the centre c of df/dx and du/dx, whose deviations
    over the box are at most c.df_r, c.du_r (and, with c.aff, also as the affine forms say);
    g multiplies du/dx (n, m), or (B, n, m) per box."""
    rho = loop.rho
    n = c.df.shape[-1]
    Q_c, bad, c, rem = _centre_matrix(loop, Mc, c, rem, g)
    df_r, du_r = c.df_r, c.du_r
    _, V = torch.linalg.eigh(Q_c.detach())  # any invertible V: congruence keeps definiteness
    Vt = V.transpose(-1, -2)
    C = Vt @ Q_c @ V
    VtM = Vt @ Mc  # columns a_i = V^T M e_i
    VtMg = VtM @ g
    R = sym_abs_terms(VtM, Vt, df_r)  # df entries (i, j): Sym[M e_i e_j^T]
    R = R + sym_abs_terms(VtMg, Vt, du_r)  # du entries (a, j): Sym[M g e_a e_j^T]
    absV = V.abs()
    if c.aff is not None:
        df_aff, du_aff, ok = c.aff
        R = torch.minimum(R, _affine_radius(Mc, g, V, VtM, VtMg, df_aff, du_aff, df_r, ok))
    # Round-off of Q_c and C: |fl - exact| <= gamma (|V|^T G |V|), G >= |terms| of Q_c.
    # G bounds the magnitudes summed while forming Q_c (A_c = df_c + g du_c included).
    # Symmetric, as the error of a symmetrised product is; the radii are included for the
    # round-off of V^T M and V^T M g that multiplies them in R.
    H = Mc.abs() @ (c.df.abs() + df_r + g.abs() @ (c.du.abs() + du_r))
    G = H + H.transpose(-1, -2) + 2.0 * rho * Mc.abs()
    if rem is not None:
        R = R + absV.transpose(-1, -2) @ rem.rad @ absV
        G = G + rem.mid.abs()
    G = torch.where(bad[:, None, None], torch.zeros_like(G), G)
    R = R + (6 * n + 12) * UNIT * (absV.transpose(-1, -2) @ (G + Q_c.abs()) @ absV)
    R = R * (1.0 + 4 * (n * n + 8) * UNIT) + 1e-300  # round-off of the non-negative sums in R
    R = 0.5 * (R + R.transpose(-1, -2))
    ub, finite = majorant_lambda_max(C, R)
    bad = bad | ~finite
    ub = torch.where(bad | torch.isnan(ub), torch.full_like(ub, INF), ub)
    return _Rotated(ub, C, R, bad)


def _affine_radius(Mc: Tensor, g: Tensor, V: Tensor, VtM: Tensor, VtMg: Tensor, df_aff: af.Affine | None,
                   du_aff: af.Affine, df_r: Tensor, ok: Tensor) -> Tensor:
    """The radius of V^T (Q(x) - Q_c) V over the box from the affine forms (inf where
    they are not usable): with df/dx = c + sum_k G_k eps_k + d and du/dx likewise,

        Q(x) - Q_c = sum_k eps_k Q_k + Sym[M d_df] + Sym[M g d_du],  Q_k = Sym[M (G_df,k + g G_du,k)],

    so |V^T (Q(x) - Q_c) V| <= sum_k |V^T Q_k V| + the interval terms of the errors, plus
    the round-off of forming and rotating the Q_k. Without an affine form of df/dx (a
    non-smooth f) its interval radius stands in as the error and G_df = 0."""
    Gdu = (g.unsqueeze(1) if g.dim() == 3 else g) @ du_aff.G.movedim(-1, 1)  # (B, k, n, n): g G_du,k
    A_k = Gdu if df_aff is None else df_aff.G.movedim(-1, 1) + Gdu
    MA = Mc.unsqueeze(1) @ A_k
    Q_k = MA + MA.transpose(-1, -2)
    Vt = V.transpose(-1, -2)
    R = (Vt.unsqueeze(1) @ Q_k @ V.unsqueeze(1)).abs().sum(1)
    e_df = df_r if df_aff is None else df_aff.e
    R = R + sym_abs_terms(VtM, Vt, e_df) + sym_abs_terms(VtMg, Vt, du_aff.e)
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
    return torch.where(usable, R, torch.full_like(R, INF))


def bytes_per_box(loop: ClosedLoop) -> int:
    """An upper estimate of the working memory of `q_upper_bound` per box (bytes), from the
    largest temporaries: the rotated radius terms (n^4 and m n^3), the interval Jacobian
    through the network (n per neuron), Rohn's vertex matrices, the metric's interval
    products, the affine forms. Measured peaks were 40-50% of this on the shipped systems
    (bench: resident-set growth of one call on 4096 boxes)."""
    n, m = loop.plant.n, loop.plant.m
    neurons = sum(loop.controller.hidden)
    words = 3 * n**4 + 3 * m * n**3 + 12 * n * neurons + 64 * n * n
    # the affine forms: the activation's grids, the (h, n, n) tangent forms, d2f/dx2 and the Q_j
    words += 12 * (af.PIECES + 1) * neurons + 4 * n * n * neurons + 16 * n**3
    if n <= ROHN_MAX_N:
        words += 3 * 2 ** (n - 1) * n * n
    words += loop.metric.working_words()
    return 8 * words
