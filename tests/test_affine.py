"""ccmcert.arith.affine: affine forms enclose every value they stand for, and the affine
enclosure of du/dx (bounds.controller_jacobian_affine) encloses sampled Jacobians and is
much tighter than interval propagation on small boxes.

Each rule is checked the same way: build forms from a box, apply the rule, then evaluate
the same function in plain float64 at sampled points of the box (corners included) and
require every value inside the concretised interval, with no tolerance.
"""

from __future__ import annotations

import itertools
import math

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ccmcert.arith import affine as af
from ccmcert.model import activation as act
from ccmcert.model.enclosures import controller_jacobian_affine, controller_jacobian_box, jacobian_natural
from ccmcert.arith.interval import Interval
from problems import activation_curvature_pieces, activation_slope_pieces
from ccmcert.model.nets import Controller

F64 = torch.float64
SETTINGS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])

pytestmark = pytest.mark.usefixtures("one_thread")


def apply_univariate(a: af.Affine, P: Interval, phi, dphi, s_mag: float, pieces: int = af.PIECES) -> af.Affine:
    """phi(a) over an interval P that contains every value of a, from phi at points and
    enclosures (lo, hi) of phi' over the pieces of a grid (the rules of bounds.py, generalised)."""
    t, finite = af.grid(P, pieces)
    return af.linearise(a, t, finite, phi(t), *dphi(t), 0.0, s_mag)


def box_and_points(c: torch.Tensor, r: torch.Tensor, per_box: int, seed: int):
    """A box [c - r, c + r] (B, n) and points in it (B, P, n): corners, centre, random."""
    g = torch.Generator().manual_seed(seed)
    B, n = c.shape
    corners = torch.tensor(list(itertools.product((-1.0, 1.0), repeat=n)), dtype=F64)
    t = torch.cat([corners, torch.zeros(1, n, dtype=F64)]).expand(B, -1, -1)
    t = torch.cat([t, 2 * torch.rand(B, per_box, n, generator=g, dtype=F64) - 1], dim=1)
    box = Interval(c - r, c + r)
    x = torch.minimum(torch.maximum(c[:, None] + t * r[:, None], box.lo[:, None]), box.hi[:, None])
    return box, x


def noise_of(box: Interval, x: torch.Tensor) -> torch.Tensor:
    """The noise symbols eps (B, P, n) of points x (B, P, n) in the box, as `from_box` defines them."""
    c, r = box.mid, box.rad
    return torch.where(r[:, None] > 0, (x - c[:, None]) / torch.where(r > 0, r, 1.0)[:, None], 0.0)


def assert_affine(form: af.Affine, eps: torch.Tensor, values: torch.Tensor):
    """The contract itself: |value - (c + G eps)| <= e at every sample (B, P, ...), eps (B, P, k).
    Stronger than enclosure by the concretised interval: it is what keeps forms correlated."""
    extra = values.dim() - 2
    e_ = eps.reshape(eps.shape[:2] + (1,) * extra + eps.shape[2:])
    lin = form.c[:, None] + (form.G[:, None] * e_).sum(-1)
    gap = (values - lin).abs()
    # the sample's own eps carries round-off (about 1e-16 relative); allow for it
    slack = 4e-16 * (form.G[:, None].abs().sum(-1) + lin.abs())
    bad = gap > form.e[:, None] + slack
    assert not bool(bad.any()), (gap[bad][:5], form.e[:, None].expand_as(gap)[bad][:5])


def assert_inside(form: af.Affine, values: torch.Tensor, eps: torch.Tensor | None = None):
    """values (B, P, ...) inside form's interval (B, ...); with eps, the affine contract too."""
    if eps is not None:
        assert_affine(form, eps, values)
    r = form.interval()
    assert not bool(torch.isnan(r.lo).any() or torch.isnan(r.hi).any())
    lo, hi = r.lo[:, None], r.hi[:, None]
    bad = ~((lo <= values) & (values <= hi))
    assert not bool(bad.any()), (values[bad][:5], lo.expand_as(values)[bad][:5], hi.expand_as(values)[bad][:5])


@st.composite
def boxes(draw, n=None):
    n = n or draw(st.integers(1, 4))
    B = draw(st.integers(1, 4))
    seed = draw(st.integers(0, 10_000))
    scale = draw(st.sampled_from([1e-8, 1e-3, 0.1, 1.0, 5.0]))
    centre = draw(st.sampled_from([0.0, 1.0, 30.0]))
    g = torch.Generator().manual_seed(seed)
    c = torch.randn(B, n, generator=g, dtype=F64) * centre
    r = torch.rand(B, n, generator=g, dtype=F64) * scale
    return c, r, seed


@SETTINGS
@given(boxes(), st.integers(1, 6), st.sampled_from([0.1, 1.0, 10.0]))
def test_linear_and_products(bx, h, gain):
    c, r, seed = bx
    n = c.shape[1]
    g = torch.Generator().manual_seed(seed + 1)
    W1, W2 = (torch.randn(h, n, generator=g, dtype=F64) * gain for _ in range(2))
    b1 = torch.randn(h, generator=g, dtype=F64)
    w = torch.randn(h, generator=g, dtype=F64)
    box, x = box_and_points(c, r, 30, seed)
    a = af.from_box(box)
    p, q = af.linear(W1, a, b1), af.linear(W2, a)
    P, Q = x @ W1.T + b1, x @ W2.T
    eps = noise_of(box, x)
    assert_inside(p, P, eps)
    assert_inside(af.mul(p, q), P * Q, eps)
    assert_inside(af.mul(p, p), P * P, eps)
    assert_inside(af.mul_point(p, w), P * w, eps)
    assert_inside(af.scale_add(-2.5, p, w), -2.5 * P + w, eps)


@SETTINGS
@given(boxes(n=1), st.sampled_from([0.0, 0.05, 0.3, 0.9]), st.integers(1, 8), st.sampled_from([0.1, 3.0, 40.0]))
def test_univariate_activation_and_slope(bx, alpha, pieces, gain):
    c, r, seed = bx
    box, x = box_and_points(c * gain, r * gain, 200, seed)
    a = af.from_box(box)
    a2 = af.mul(a, a)  # a non-trivial form: x^2 (its range is known exactly)
    for form, vals in ((a, x), (a2, x * x)):
        P = form.interval()
        s = apply_univariate(form, P, lambda t: act.leaky_softplus(t, alpha),
                                lambda t: activation_slope_pieces(t, alpha), 1.0, pieces)
        d = apply_univariate(form, P, lambda t: act.leaky_softplus_slope(t, alpha),
                                lambda t: activation_curvature_pieces(t, alpha), 0.25, pieces)
        eps = noise_of(box, x)
        assert_inside(s, act.leaky_softplus(vals, alpha), eps)
        assert_inside(d, act.leaky_softplus_slope(vals, alpha), eps)


@pytest.mark.parametrize("pieces", [1, 2, 4])
@pytest.mark.parametrize("alpha", [0.0, 0.3])
def test_univariate_dense_sweep(pieces, alpha):
    # boxes of several widths around the activation's bend, checked on a dense grid:
    # the piece that holds psi's extremum must not be taken for a monotone one.
    rows = [(c, r) for c in (-3.0, -0.7, 0.0, 0.4, 2.5) for r in (1e-4, 1e-2, 0.3, 2.0, 8.0)]
    c = torch.tensor([[a] for a, _ in rows], dtype=F64)
    r = torch.tensor([[b] for _, b in rows], dtype=F64)
    box = Interval(c - r, c + r)
    x = c[:, None] + r[:, None] * torch.linspace(-1, 1, 4001, dtype=F64)[None, :, None]
    a = af.from_box(box)
    for phi, dphi, mag in ((act.leaky_softplus, activation_slope_pieces, 1.0),
                           (act.leaky_softplus_slope, activation_curvature_pieces, 0.25)):
        out = apply_univariate(a, a.interval(), lambda t: phi(t, alpha), lambda t: dphi(t, alpha), mag, pieces)
        vals = phi(x, alpha)
        assert_inside(out, vals, noise_of(box, x))
        # and tight on the narrower boxes (error second order): with the default 4 pieces at
        # most 1.3 times the true range, plus round-off
        small = r[:, 0] <= 0.3
        rng = (vals.max(1).values - vals.min(1).values)[small]
        enc = out.interval()
        width = (enc.hi - enc.lo)[small]
        limit = 1.3 if pieces >= af.PIECES else 3.2
        assert bool((width <= limit * rng + 1e-12).all()), (width / rng).max()


def test_univariate_error_is_second_order():
    # over [c - r, c + r] the error term of sigma(x) shrinks like r^2
    c = torch.tensor([[0.3]], dtype=F64)
    errs = []
    for r in (0.1, 0.01, 0.001):
        a = af.from_box(Interval(c - r, c + r))
        s = apply_univariate(a, a.interval(), lambda t: act.leaky_softplus(t, 0.3),
                                lambda t: activation_slope_pieces(t, 0.3), 1.0)
        errs.append(float(s.e))
    assert errs[1] < 0.02 * errs[0] and errs[2] < 0.02 * errs[1], errs


def test_non_finite_inputs_fail_closed():
    box = Interval(torch.tensor([[-math.inf, 0.0]], dtype=F64), torch.tensor([[math.inf, 1.0]], dtype=F64))
    a = af.linear(torch.tensor([[1.0, 2.0]], dtype=F64), af.from_box(box))
    r = a.interval()
    assert float(r.lo) == -math.inf and float(r.hi) == math.inf
    s = apply_univariate(a, r, lambda t: act.leaky_softplus(t, 0.3), lambda t: activation_slope_pieces(t, 0.3), 1.0)
    r = s.interval()
    assert float(r.lo) == -math.inf and float(r.hi) == math.inf


# ------------------------------------------------------------ du/dx as an affine form


def make_controller(n, m, hidden, alpha, seed, gain=1.0, anchor=True, scale=1.0):
    g = torch.Generator().manual_seed(seed)
    ctrl = Controller(n, m, hidden, alpha, torch.zeros(n, dtype=F64), torch.zeros(m, dtype=F64),
                      K=torch.randn(m, n, generator=g, dtype=F64), scale=scale, anchor=anchor,
                      seed=seed, out_gain=1.0)
    with torch.no_grad():
        for W in ctrl.weights:
            W.mul_(gain)
    return ctrl


CASES = [(2, 1, (), 0.3, 1.0), (2, 1, (16,), 0.3, 1.0), (3, 1, (32,), 0.05, 3.0), (2, 1, (16, 16), 0.3, 1.0),
         (4, 2, (12, 10, 8), 0.9, 1.0), (6, 2, (16, 16), 0.3, 10.0)]


@pytest.mark.parametrize("n,m,hidden,alpha,gain", CASES)
@pytest.mark.parametrize("half", [0.0, 1e-3, 0.1, 2.0])
def test_controller_jacobian_affine_encloses(n, m, hidden, alpha, gain, half):
    ctrl = make_controller(n, m, hidden, alpha, seed=len(hidden) + n, gain=gain)
    g = torch.Generator().manual_seed(7)
    c = torch.randn(12, n, generator=g, dtype=F64) * 2
    box, x = box_and_points(c, torch.full_like(c, half), 60, seed=3)
    with torch.no_grad():
        J = ctrl.jacobian(x.reshape(-1, n)).reshape(12, -1, m, n)
        assert_inside(controller_jacobian_affine(ctrl, box), J, noise_of(box, x))
        both = controller_jacobian_box(ctrl, box)
        nat, _ = jacobian_natural(ctrl, box)
    assert bool(((both.lo[:, None] <= J) & (J <= both.hi[:, None])).all())
    assert bool((both.lo >= nat.lo).all() and (both.hi <= nat.hi).all()), "the intersection is never looser"


@pytest.mark.parametrize("hidden", [(32,), (32, 32), (16, 16, 16)])
def test_affine_is_far_tighter_than_intervals_on_small_boxes(hidden):
    # interval propagation treats every sigma'(pre_k) as independent: a constant-factor
    # overestimate that does not shrink with the box; the affine form's error is second order.
    ctrl = make_controller(4, 2, hidden, 0.3, seed=1)
    g = torch.Generator().manual_seed(2)
    c = torch.randn(16, 4, generator=g, dtype=F64)
    box, x = box_and_points(c, torch.full_like(c, 1e-3), 400, seed=4)
    with torch.no_grad():
        J = ctrl.jacobian(x.reshape(-1, 4)).reshape(16, -1, 2, 4)
        true = (J.max(1).values - J.min(1).values).clamp(min=1e-300)
        aff = controller_jacobian_affine(ctrl, box).interval()
        nat, _ = jacobian_natural(ctrl, box)
    ratio_aff = float(((aff.hi - aff.lo) / true).median())
    ratio_nat = float(((nat.hi - nat.lo) / true).median())
    assert ratio_aff < 1.5, ratio_aff
    assert ratio_nat > 3 * ratio_aff, (ratio_nat, ratio_aff)


def test_controller_jacobian_affine_far_away_and_overflowing():
    ctrl = make_controller(3, 1, (16, 16), 0.3, seed=4, gain=1e200)
    c = torch.tensor([[1e3, -1e3, 5.0], [0.0, 0.0, 0.0]], dtype=F64)
    box, x = box_and_points(c, torch.full_like(c, 0.5), 30, seed=1)
    with torch.no_grad():
        r = controller_jacobian_box(ctrl, box)
        J = ctrl.jacobian(x.reshape(-1, 3)).reshape(2, -1, 1, 3)
    assert not bool(torch.isnan(r.lo).any() or torch.isnan(r.hi).any())
    finite = torch.isfinite(J)
    inside = (r.lo[:, None] <= J) & (J <= r.hi[:, None])
    assert bool(inside[finite].all())
