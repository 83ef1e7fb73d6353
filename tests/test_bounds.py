"""ccmcert.claims.bounds: Algorithm 1, the per-box controller Jacobian enclosure and the
structured upper bound of lambda_max(Q(x)) over a box (THEORY.md sections 3 and 5).

Soundness is checked against sampled points, made adversarial by a few steps of
projected gradient ascent of lambda_max(Q(x)) inside each box.
"""

from __future__ import annotations

import itertools
from pathlib import Path

import pytest
import torch

from ccmcert.claims.bounds import q_upper_bound
from ccmcert.model.enclosures import algorithm1, controller_jacobian_box, controller_value_box
from ccmcert.model.loop import ClosedLoop
from ccmcert.model.metrics import FlowBox
from ccmcert.arith.interval import Interval
from ccmcert.model.metric_constant import ConstantMetric
from ccmcert.model.metric_identity import IdentityMetric
from ccmcert.model.metric_neural import NeuralMetric
from ccmcert.model.nets import Controller
from ccmcert.model.spec import load_system

F64 = torch.float64
ROOT = Path(__file__).resolve().parents[1]
SPECS = {name: load_system(ROOT / "systems" / f"{name}.yaml")
         for name in ("pendulum", "manchester3d", "inverted_pendulum", "coupled_oscillators", "pvtol", "quadrotor10")}
SPECS["kink"] = load_system(ROOT / "tests/systems/kink.yaml")  # df/dx jumps: no mean value form


pytestmark = pytest.mark.usefixtures("one_thread")


def random_controller(spec, seed, hidden=(12, 10), alpha=0.3, scale=None, anchor=True):
    dyn = spec.plant
    g = torch.Generator().manual_seed(seed)
    K = torch.randn(spec.m, spec.n, generator=g, dtype=F64) * 3
    s = float(torch.rand(1, generator=g, dtype=F64)) * 3 + 0.5 if scale is None else scale
    return Controller(spec.n, spec.m, hidden, alpha, dyn.x_star, dyn.u_star, K=K, scale=s,
                      anchor=anchor, seed=seed, out_gain=1.0)


def random_metric(spec, kind, seed):
    n = spec.n
    g = torch.Generator().manual_seed(seed + 77)
    if kind == "identity":
        return IdentityMetric(n)
    A = torch.randn(n, n, generator=g, dtype=F64)
    M0 = A @ A.T + 0.2 * torch.eye(n, dtype=F64)
    if kind == "constant":
        return ConstantMetric(n, 0.01, M0)
    metric = NeuralMetric(n, spec.plant.kernel, spec.plant.x_star, hidden=8, eps=0.01, M0=M0, seed=seed)
    with torch.no_grad():
        metric.W2.data.normal_(0, 0.5, generator=g)
        metric.b1.data.normal_(0, 0.5, generator=g)
    return metric


def domain_of(spec):
    return torch.tensor(spec.domain, dtype=F64).clamp(-10, 10)


def random_boxes(spec, count, rel, seed):
    """Random boxes inside the domain with sides up to rel times the domain's (0: points)."""
    g = torch.Generator().manual_seed(seed)
    d = domain_of(spec)
    span = d[:, 1] - d[:, 0]
    c = d[:, 0] + torch.rand(count, spec.n, generator=g, dtype=F64) * span
    w = torch.rand(count, spec.n, generator=g, dtype=F64) * rel * span / 2
    return Interval(torch.maximum(c - w, d[:, 0]), torch.minimum(c + w, d[:, 1]))


def points_in(box: Interval, per_box: int, seed: int) -> torch.Tensor:
    """(B, P, n): all corners, the centre and random points of each box."""
    g = torch.Generator().manual_seed(seed)
    B, n = box.lo.shape
    corners = torch.tensor(list(itertools.product((0.0, 1.0), repeat=n)), dtype=F64)
    t = torch.cat([corners, torch.full((1, n), 0.5, dtype=F64)])
    t = torch.cat([t.expand(B, -1, -1), torch.rand(B, per_box, n, generator=g, dtype=F64)], dim=1)
    lo, hi = box.lo[:, None], box.hi[:, None]
    return torch.minimum(torch.maximum(lo + t * (hi - lo), lo), hi)


def worst_lambda(loop: ClosedLoop, box: Interval, per_box=64, seed=0, steps=15) -> torch.Tensor:
    """A lower estimate of max_{x in box} lambda_max(Q(x)): samples, then projected gradient ascent."""
    P = points_in(box, per_box, seed)
    B, S, n = P.shape
    lam = loop.lambda_max(P.reshape(-1, n)).reshape(B, S).detach()
    best = lam.max(1).values
    # ascend from the best 4 points of each box
    idx = lam.topk(min(4, S), dim=1).indices
    x = torch.gather(P, 1, idx[..., None].expand(-1, -1, n)).clone()
    lo, hi = box.lo[:, None], box.hi[:, None]
    step = (hi - lo) / 8
    for _ in range(steps):
        x.requires_grad_(True)
        val = loop.lambda_max(x.reshape(-1, n))
        (grad,) = torch.autograd.grad(val.sum(), x)
        with torch.no_grad():
            best = torch.maximum(best, val.reshape(B, -1).max(1).values)
            x = torch.minimum(torch.maximum(x + step * grad.sign(), lo), hi)
            step = step * 0.7
    with torch.no_grad():
        best = torch.maximum(best, loop.lambda_max(x.reshape(-1, n)).reshape(B, -1).max(1).values)
    return best.detach()


# ----------------------------------------------------------------- Algorithm 1


@pytest.mark.parametrize("name", ["pendulum", "manchester3d", "coupled_oscillators"])
@pytest.mark.parametrize("hidden,alpha", [((12,), 0.3), ((12, 10), 0.05), ((6, 5, 4), 0.9)])
def test_algorithm1_contains_jacobian_everywhere(name, hidden, alpha):
    spec = SPECS[name]
    ctrl = random_controller(spec, seed=len(hidden), hidden=hidden, alpha=alpha)
    b = algorithm1(ctrl)
    assert b.lo.shape == (spec.m, spec.n)
    assert bool(torch.isfinite(b.lo).all() and torch.isfinite(b.hi).all())
    g = torch.Generator().manual_seed(0)
    X = torch.cat([torch.randn(300, spec.n, generator=g, dtype=F64) * 3,
                   torch.randn(200, spec.n, generator=g, dtype=F64) * 1e3,
                   (torch.rand(100, spec.n, generator=g, dtype=F64) * 2 - 1) * 1e6])
    with torch.no_grad():
        J = ctrl.jacobian(X)
    assert bool((b.lo <= J).all() and (J <= b.hi).all()), (b, J.min(0).values, J.max(0).values)


def test_algorithm1_is_exact_for_one_hidden_layer():
    # one layer, K = 0: du/dx = s W_o diag(d) W with d in (alpha, 1): each entry's range
    # is the sum of the per-neuron extremes, which Func1, Func2, Func1 compute exactly.
    spec = SPECS["manchester3d"]
    ctrl = random_controller(spec, seed=3, hidden=(7,), alpha=0.2, scale=1.5)
    ctrl.K.zero_()
    W, _ = ctrl.layers()[0]
    terms = 1.5 * ctrl.W_o.detach()[:, :, None] * W.detach()[None]  # (m, H, n)
    lo = torch.minimum(0.2 * terms, terms).sum(1)
    hi = torch.maximum(0.2 * terms, terms).sum(1)
    b = algorithm1(ctrl)
    torch.testing.assert_close(b.lo, lo, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(b.hi, hi, rtol=1e-12, atol=1e-12)


# ------------------------------------------------ per-box controller Jacobian


def test_one_layer_interval_enclosure_is_the_exact_sum_of_per_neuron_extremes():
    # du/dx = -K + s sum_i C_i sigma'(pre_i) with pre_i = w_i . x + b_i: over a box, pre_i
    # ranges exactly over [l_i, h_i] and sigma' is increasing, so the interval enclosure is
    # sum_i min/max(C_i sigma'(l_i), C_i sigma'(h_i)) - K, up to round-off
    spec = SPECS["manchester3d"]
    ctrl = random_controller(spec, seed=4, hidden=(9,), alpha=0.2, scale=1.7)
    box = random_boxes(spec, 10, 0.3, seed=3)
    W, b = (t.detach() for t in ctrl.layers()[0])
    c, r = box.mid, box.rad
    lo_p, hi_p = c @ W.T + b - r @ W.abs().T, c @ W.T + b + r @ W.abs().T
    sl = lambda v: 0.2 + 0.8 * torch.sigmoid(v)  # noqa: E731
    C = 1.7 * ctrl.W_o.detach()[:, :, None] * W[None]  # (m, h, n)
    t1, t2 = C[None] * sl(lo_p)[:, None, :, None], C[None] * sl(hi_p)[:, None, :, None]
    want_lo = torch.minimum(t1, t2).sum(2) - ctrl.K.detach()
    want_hi = torch.maximum(t1, t2).sum(2) - ctrl.K.detach()
    with torch.no_grad():
        got = controller_jacobian_box(ctrl, box, affine=False)
    torch.testing.assert_close(got.lo, want_lo, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(got.hi, want_hi, rtol=1e-12, atol=1e-12)
    assert bool((got.lo <= want_lo).all() and (got.hi >= want_hi).all())  # and outward


@pytest.mark.parametrize("rel", [1.0, 0.1, 1e-3, 0.0])
@pytest.mark.parametrize("name", ["pendulum", "manchester3d"])
def test_controller_jacobian_box_encloses_and_beats_algorithm1(name, rel):
    spec = SPECS[name]
    ctrl = random_controller(spec, seed=5)
    box = random_boxes(spec, 40, rel, seed=1)
    with torch.no_grad():
        r = controller_jacobian_box(ctrl, box)
        assert r.lo.shape == (40, spec.m, spec.n)
        P = points_in(box, 40, seed=2)
        J = ctrl.jacobian(P.reshape(-1, spec.n)).reshape(40, -1, spec.m, spec.n)
        assert bool((r.lo[:, None] <= J).all() and (J <= r.hi[:, None]).all())
        a1 = algorithm1(ctrl)
    tiny = 1e-12 * (1 + a1.mag)
    assert bool((r.lo >= a1.lo - tiny).all() and (r.hi <= a1.hi + tiny).all()), "looser than Algorithm 1"
    if rel == 0.0:  # point boxes: the enclosure collapses onto the point Jacobian
        assert float((r.hi - r.lo).max()) < 1e-10
        torch.testing.assert_close(r.mid, J[:, 0], rtol=1e-10, atol=1e-10)


def test_controller_jacobian_box_far_away_boxes():
    spec = SPECS["manchester3d"]
    ctrl = random_controller(spec, seed=6)
    g = torch.Generator().manual_seed(0)
    c = torch.randn(20, 3, generator=g, dtype=F64) * 1e3
    box = Interval(c - 5.0, c + 5.0)
    with torch.no_grad():
        r = controller_jacobian_box(ctrl, box)
        P = points_in(box, 20, seed=1)
        J = ctrl.jacobian(P.reshape(-1, 3)).reshape(20, -1, 1, 3)
        a1 = algorithm1(ctrl)
    assert bool((r.lo[:, None] <= J).all() and (J <= r.hi[:, None]).all())
    tiny = 1e-12 * (1 + a1.mag)
    assert bool((r.lo >= a1.lo - tiny).all() and (r.hi <= a1.hi + tiny).all())


def test_controller_jacobian_box_shrinks_with_the_box():
    spec = SPECS["pendulum"]
    ctrl = random_controller(spec, seed=8)
    c = torch.tensor([[0.5, 1.0]], dtype=F64)
    widths = []
    with torch.no_grad():
        for w in (1.0, 1e-1, 1e-2, 1e-3, 1e-4):
            r = controller_jacobian_box(ctrl, Interval(c - w, c + w))
            widths.append(float((r.hi - r.lo).max()))
    for a, b in zip(widths, widths[1:]):
        assert b < a
    assert widths[-1] < 1e-3 * widths[0]


# ------------------------------------------------ the neural metric over boxes


@pytest.mark.parametrize("rel", [0.3, 0.02, 0.0])
@pytest.mark.parametrize("name", ["pendulum", "manchester3d"])
def test_neural_metric_box_encloses_M_and_Mdot(name, rel):
    spec = SPECS[name]
    dyn = spec.plant
    metric = random_metric(spec, "neural", 5)
    box = random_boxes(spec, 16, rel, seed=21)
    with torch.no_grad():
        ctrl = random_controller(spec, 5)
        me = metric.enclose(box, FlowBox(dyn.f_box(box), dyn.g, lambda: controller_value_box(ctrl, box)))
        M_box, mdot_box = me.M, me.mdot
        assert M_box.lo.shape == mdot_box.lo.shape == (16, spec.n, spec.n)
        P = points_in(box, 30, seed=22)
        X = P.reshape(-1, spec.n)
        M = metric(X).reshape(16, -1, spec.n, spec.n)
        Md = metric.mdot(X, dyn.f(X) + ctrl(X) @ dyn.g.T).reshape(16, -1, spec.n, spec.n)
    for name_, r, v in (("M", M_box, M), ("Mdot", mdot_box, Md)):
        assert not bool(torch.isnan(r.lo).any() or torch.isnan(r.hi).any())
        ok = (r.lo[:, None] <= v) & (v <= r.hi[:, None])
        assert bool(ok.all()), f"{name_} not enclosed: {v[~ok][:3].tolist()}"
    if rel == 0.0:
        assert float((M_box.hi - M_box.lo).max()) < 1e-9 * (1 + float(M.abs().max()))


# -------------------------------------------------- the bound of lambda_max(Q)


CASES = [(name, kind) for name in ("pendulum", "manchester3d") for kind in ("constant", "neural")]
CASES += [("inverted_pendulum", "neural"), ("pendulum", "identity"), ("kink", "constant"), ("pvtol", "constant"),
          ("quadrotor10", "constant")]


@pytest.mark.parametrize("name,kind", [pytest.param(*c, marks=pytest.mark.slow if c[0] == "quadrotor10" else ())
                                       for c in CASES])
@pytest.mark.parametrize("seed", [0, 1])
def test_q_upper_bound_is_sound(name, kind, seed):
    spec = SPECS[name]
    ctrl = random_controller(spec, seed)
    metric = random_metric(spec, kind, seed)
    rho = [0.1, 0.5][seed]
    loop = ClosedLoop(spec.plant, ctrl, metric, rho)
    for i, rel in enumerate((0.5, 0.1, 0.01, 1e-4, 0.0)):
        box = random_boxes(spec, 12, rel, seed=100 * seed + i)
        with torch.no_grad():
            ub = q_upper_bound(loop, box)
        assert ub.shape == (12,)
        assert not bool(torch.isnan(ub).any())
        worst = worst_lambda(loop, box, seed=i)
        slack = 1e-9 * (1 + worst.abs())
        bad = ub < worst - slack
        assert not bool(bad.any()), (f"{name}/{kind} width {rel}: bound {ub[bad].tolist()} < sampled "
                                     f"lambda_max {worst[bad].tolist()} on box {box.lo[bad].tolist()}..{box.hi[bad].tolist()}")
        if rel == 0.0:  # a point box: the bound is the point value up to round-off margins
            assert bool(((ub - worst).abs() <= 1e-8 * (1 + worst.abs())).all()), (ub, worst)


@pytest.mark.parametrize("name,kind", [("pendulum", "neural"), ("manchester3d", "constant"), ("manchester3d", "neural")])
def test_q_upper_bound_sound_with_rohn_and_in_training_mode(name, kind):
    spec = SPECS[name]
    ctrl = random_controller(spec, 3)
    metric = random_metric(spec, kind, 3)
    box = random_boxes(spec, 16, 0.05, seed=9)
    worst = worst_lambda(ClosedLoop(spec.plant, ctrl, metric, 0.2), box, seed=9)
    slack = 1e-9 * (1 + worst.abs())
    with torch.no_grad():
        cheap = q_upper_bound(ClosedLoop(spec.plant, ctrl, metric, 0.2), box, rohn_above=float("inf"))  # no Rohn
        rohn = q_upper_bound(ClosedLoop(spec.plant, ctrl, metric, 0.2), box, rohn_above=-float("inf"))  # Rohn everywhere
    train = q_upper_bound(ClosedLoop(spec.plant, ctrl, metric, 0.2), box, train=True)
    for ub in (cheap, rohn, train.detach()):
        assert bool((ub >= worst - slack).all())
    assert bool((rohn <= cheap + 1e-9 * (1 + cheap.abs())).all())  # Rohn's test only tightens
    # the training bound is differentiable in the controller's weights
    train.sum().backward()
    assert ctrl.W_o.grad is not None and bool(torch.isfinite(ctrl.W_o.grad).all())


@pytest.mark.slow
@pytest.mark.parametrize("name,kind", CASES)
def test_q_upper_bound_gap_shrinks_with_the_box(name, kind):
    spec = SPECS[name]
    ctrl = random_controller(spec, 4)
    metric = random_metric(spec, kind, 4)
    loop = ClosedLoop(spec.plant, ctrl, metric, 0.3)
    d = domain_of(spec)
    g = torch.Generator().manual_seed(4)
    c = d[:, 0] + (0.25 + 0.5 * torch.rand(3, spec.n, generator=g, dtype=F64)) * (d[:, 1] - d[:, 0])
    gaps = []
    for w in (1e-1, 1e-2, 1e-3, 1e-4):
        box = Interval(c - w, c + w)
        with torch.no_grad():
            ub = q_upper_bound(loop, box)
        worst = worst_lambda(loop, box, per_box=16, steps=5)
        assert bool((ub >= worst - 1e-9 * (1 + worst.abs())).all())
        gaps.append(ub - worst)
    for a, b in zip(gaps, gaps[1:]):
        assert bool((b <= a + 1e-9).all()), gaps
    assert bool((gaps[-1] <= 2e-2 * gaps[0] + 1e-9).all()), gaps  # about linear in the width
    with torch.no_grad():
        point = q_upper_bound(loop, Interval(c, c))
        exact = loop.lambda_max(c)
    assert bool(((point - exact).abs() <= 1e-8 * (1 + exact.abs())).all())


@pytest.mark.parametrize("name", ["pendulum", "manchester3d", "pvtol", "quadrotor10"])
@pytest.mark.parametrize("rel", [0.3, 0.01, 0.0])
def test_jacobian_affine_contract(name, rel):
    # df/dx(x) = c + G eps + d with |d| <= e at every sampled x, eps = (x - mid) / rad
    spec = SPECS[name]
    dyn = spec.plant
    box = random_boxes(spec, 10, rel, seed=5)
    with torch.no_grad():
        form = dyn.jacobian_affine(box)
        P = points_in(box, 30, seed=6)
        J = dyn.jacobian(P.reshape(-1, spec.n)).reshape(10, -1, spec.n, spec.n)
    c, r = box.mid, box.rad
    eps = torch.where(r[:, None] > 0, (P - c[:, None]) / torch.where(r > 0, r, 1.0)[:, None], 0.0)
    lin = form.c[:, None] + (form.G[:, None] * eps[:, :, None, None, :]).sum(-1)
    gap = (J - lin).abs()
    assert bool((gap <= form.e[:, None] + 1e-15 * (1 + lin.abs())).all()), float((gap - form.e[:, None]).max())


def test_no_mean_value_form_where_df_dx_jumps():
    spec = SPECS["kink"]
    assert spec.plant.jacobian_affine(random_boxes(spec, 4, 0.1, seed=1)) is None


@pytest.mark.parametrize("name,kind", [("pendulum", "constant"), ("manchester3d", "constant"),
                                       ("quadrotor10", "constant"), ("pendulum", "neural")])
def test_affine_forms_tighten_the_bound_on_small_boxes(name, kind):
    spec = SPECS[name]
    loop = ClosedLoop(spec.plant, random_controller(spec, 6), random_metric(spec, kind, 6), 0.2)
    box = random_boxes(spec, 24, 0.02, seed=7)
    with torch.no_grad():
        with_aff = q_upper_bound(loop, box)
        without = q_upper_bound(loop, box, affine=False)
    worst = worst_lambda(loop, box, per_box=16, steps=5)
    assert bool((with_aff >= worst - 1e-9 * (1 + worst.abs())).all())
    gap_aff, gap_int = (with_aff - worst).median(), (without - worst).median()
    assert float(gap_aff) < 0.7 * float(gap_int), (float(gap_aff), float(gap_int))


@pytest.mark.parametrize("name,kind", [("pendulum", "constant"), ("manchester3d", "constant"), ("pvtol", "constant"),
                                       ("quadrotor10", "constant"), ("inverted_pendulum", "neural")])
def test_affine_forms_never_lose_a_box(name, kind):
    # On every box width the affine call keeps the interval centre as a candidate: without
    # Rohn its bound is never larger, and with Rohn every box the interval bound certifies
    # stays certified (wide boxes are where the value at the centre sits off the middle).
    spec = SPECS[name]
    ctrl, metric = random_controller(spec, 11), random_metric(spec, kind, 11)
    for rel in (1.0, 0.5, 0.1, 0.01):
        box = random_boxes(spec, 24, rel, seed=int(100 * rel))
        with torch.no_grad():
            loop = ClosedLoop(spec.plant, ctrl, metric, 0.1)
            for above in (float("inf"), -float("inf")):  # Rohn never, Rohn on every box
                a = q_upper_bound(loop, box, rohn_above=above)
                i = q_upper_bound(loop, box, affine=False, rohn_above=above)
                if above > 0:
                    assert bool((a <= i).all()), (rel, (a - i).max())
                else:
                    assert bool((a <= -1e-6)[i <= -1e-6].all())
                    assert bool((a <= i + 1e-9 * (1 + i.abs())).all()), (rel, (a - i).max())


def test_controller_value_box_encloses_u():
    for name in ("pendulum", "pvtol"):
        spec = SPECS[name]
        for anchor in (True, False):
            ctrl = random_controller(spec, 3, anchor=anchor)
            box = random_boxes(spec, 20, 0.2, seed=4)
            with torch.no_grad():
                r = controller_value_box(ctrl, box)
                P = points_in(box, 30, seed=5)
                u = ctrl(P.reshape(-1, spec.n)).reshape(20, -1, spec.m)
            assert bool(((r.lo[:, None] <= u) & (u <= r.hi[:, None])).all())


def test_kernel_is_exact_where_g_has_zero_rows_and_mdot_accounts_otherwise():
    # pendulum, pvtol, quadrotor10: g has n - m zero rows, so V is made of unit vectors and
    # V^T g = 0 with no round-off; a g without zero rows gets the SVD basis, whose tiny
    # residual makes Mdot's enclosure use an enclosure of u (and the whole line without one)
    for name in ("pendulum", "pvtol", "quadrotor10", "manchester3d"):
        spec = SPECS[name]
        metric = random_metric(spec, "neural", 1)
        assert float(metric.kernel_residual(spec.plant.g).max()) == 0.0, name
    from ccmcert.model.spec import loads_system
    spec = loads_system("name: tilted\nstates: [x1, x2]\ninputs: [u]\nf:\n  - x2 + sin(x1)\n  - -x1 - x2\n"
                        "g:\n  - [1]\n  - [3]\nequilibrium:\n  x: [0, 0]\n"
                        "domain:\n  x1: [-1, 1]\n  x2: [-1, 1]\ncertificate: {metric: neural}\n")
    metric = random_metric(spec, "neural", 2)
    res = metric.kernel_residual(spec.plant.g)
    assert float(res.max()) > 0.0
    box = random_boxes(spec, 8, 0.1, seed=1)
    with torch.no_grad():
        blind = metric.enclose(box, FlowBox(spec.plant.f_box(box), spec.plant.g)).mdot
    assert bool(torch.isinf(blind.lo).all() and torch.isinf(blind.hi).all())
    loop = ClosedLoop(spec.plant, random_controller(spec, 2), metric, 0.1)
    with torch.no_grad():
        ub = q_upper_bound(loop, box)
    assert bool(torch.isfinite(ub).all())
    assert bool((ub >= worst_lambda(loop, box) - 1e-9).all())


def test_q_matrix_is_the_definition():
    # Q(x) = Mdot + Sym[M A] + 2 rho M with A = df/dx + g du/dx, for the neural metric
    spec = SPECS["manchester3d"]
    dyn = spec.plant
    ctrl = random_controller(spec, 2)
    metric = random_metric(spec, "neural", 2)
    loop = ClosedLoop(dyn, ctrl, metric, 0.25)
    X = random_boxes(spec, 10, 0.0, seed=3).lo
    with torch.no_grad():
        A = dyn.jacobian(X) + dyn.g @ ctrl.jacobian(X)
        M = metric(X)
        u = ctrl(X)
    dM = torch.func.vmap(torch.func.jacrev(lambda x: metric(x[None])[0]))(X).detach()
    Mdot = torch.einsum("bijk,bk->bij", dM, dyn.closed_loop(X, u))
    want = Mdot + M @ A + (M @ A).transpose(-1, -2) + 0.5 * M
    with torch.no_grad():
        torch.testing.assert_close(loop.q_matrix(X), want, rtol=1e-10, atol=1e-10)
