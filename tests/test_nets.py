"""ccmcert.model.nets: the controller's analytic Jacobian, the anchored equilibrium, and the
neural contraction metric's structure (THEORY.md sections 2, 3 and 8)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from torch.func import jacrev, vmap

from ccmcert.model import metric_kinds
from ccmcert.model.metric_constant import ConstantMetric
from ccmcert.model.metric_identity import IdentityMetric
from ccmcert.model.metric_neural import NeuralMetric
from ccmcert.model.nets import Controller
from ccmcert.errors import SpecError
from ccmcert.model.spec import load_system, loads_system

F64 = torch.float64
ROOT = Path(__file__).resolve().parents[1]


def spec_of(name):
    return load_system(ROOT / "systems" / f"{name}.yaml")


SPECS = {name: spec_of(name) for name in ("pendulum", "manchester3d", "inverted_pendulum", "coupled_oscillators")}


pytestmark = pytest.mark.usefixtures("one_thread")


def random_controller(n, m, seed, anchor=True, hidden=(8, 6), alpha=0.3, scale=None, x_star=None, u_star=None):
    g = torch.Generator().manual_seed(1000 + seed)
    x_star = torch.randn(n, generator=g, dtype=F64) if x_star is None else torch.as_tensor(x_star, dtype=F64)
    u_star = torch.randn(m, generator=g, dtype=F64) if u_star is None else torch.as_tensor(u_star, dtype=F64)
    K = torch.randn(m, n, generator=g, dtype=F64)
    s = float(torch.rand(1, generator=g, dtype=F64)) * 5 + 0.5 if scale is None else scale
    ctrl = Controller(n, m, hidden, alpha, x_star, u_star, K=K, scale=s, anchor=anchor, seed=seed, out_gain=1.0)
    with torch.no_grad():  # nonzero output biases too
        ctrl.b_o.normal_(0, 1, generator=g)
    return ctrl


def autograd_jacobian(fn, X):
    """d fn(x) / dx at each row of X by reverse-mode autodiff: (B, out, n)."""
    return vmap(jacrev(lambda x: fn(x[None])[0]))(X)


# ------------------------------------------------------------------ controller


@pytest.mark.parametrize("anchor", [True, False])
@pytest.mark.parametrize("hidden,alpha", [((8,), 0.3), ((8, 6), 0.05), ((5, 4, 3), 0.9), ((), 0.5)])
@pytest.mark.parametrize("n,m", [(2, 1), (3, 1), (3, 2)])
def test_controller_jacobian_matches_autograd(n, m, hidden, alpha, anchor):
    ctrl = random_controller(n, m, seed=n * 10 + m, anchor=anchor, hidden=hidden, alpha=alpha)
    g = torch.Generator().manual_seed(5)
    X = torch.cat([torch.randn(40, n, generator=g, dtype=F64) * 3,
                   torch.randn(8, n, generator=g, dtype=F64) * 1e3,
                   ctrl.x_star[None]])
    J = ctrl.jacobian(X)
    assert J.shape == (len(X), m, n) and J.dtype == F64
    J_auto = autograd_jacobian(ctrl, X)
    torch.testing.assert_close(J, J_auto, rtol=1e-12, atol=1e-12)
    # and the plain autograd.functional route agrees on one point
    J0 = torch.autograd.functional.jacobian(lambda x: ctrl(x[None])[0], X[0])
    torch.testing.assert_close(J[0], J0, rtol=1e-12, atol=1e-12)


def test_controller_jacobian_matches_finite_differences():
    ctrl = random_controller(3, 2, seed=3)
    x = torch.tensor([[0.3, -0.7, 1.1]], dtype=F64)
    J = ctrl.jacobian(x)[0]
    h = 1e-6
    for k in range(3):
        e = torch.zeros(1, 3, dtype=F64)
        e[0, k] = h
        fd = (ctrl(x + e) - ctrl(x - e))[0] / (2 * h)
        torch.testing.assert_close(J[:, k], fd, rtol=1e-7, atol=1e-7)


@pytest.mark.parametrize("seed", range(4))
@torch.no_grad()
def test_anchor_holds_the_equilibrium_exactly(seed):
    n, m = 3, 2
    ctrl = random_controller(n, m, seed=seed, anchor=True)
    u = ctrl(ctrl.x_star[None])[0]
    assert float((u - ctrl.u_star).abs().max()) <= 1e-12
    # also for real systems: f(x*) + g u(x*) = 0
    for spec in SPECS.values():
        dyn = spec.plant
        c = random_controller(spec.n, spec.m, seed=seed, anchor=True, x_star=dyn.x_star, u_star=dyn.u_star)
        xs = dyn.x_star[None]
        assert float((c(xs)[0] - dyn.u_star).abs().max()) <= 1e-12
        assert float(dyn.closed_loop(xs, c(xs)).abs().max()) <= 1e-10


def test_anchor_off_is_the_papers_form():
    ctrl = random_controller(2, 1, seed=1, anchor=False)
    X = torch.randn(10, 2, dtype=F64)
    want = -(X - ctrl.x_star) @ ctrl.K.T + ctrl.scale * ctrl.network(X)
    torch.testing.assert_close(ctrl(X), want, rtol=1e-14, atol=1e-14)


def test_controller_slopes_are_restricted():
    # du/dx = -K + s W_o D W: with K = 0 and one layer, each entry lies between the
    # alpha- and 1-slope extremes: this is what Algorithm 1 relies on.
    ctrl = random_controller(2, 1, seed=2, hidden=(6,), alpha=0.25, scale=1.0)
    ctrl.K.zero_()
    W, _ = ctrl.layers()[0]
    X = torch.randn(200, 2, dtype=F64) * 10
    J = ctrl.jacobian(X)  # (B, 1, 2) = W_o diag(d) W,  d in (alpha, 1)
    terms = ctrl.W_o[0][:, None] * W  # (H, n)
    lo = torch.where(terms >= 0, 0.25 * terms, terms).sum(0)
    hi = torch.where(terms >= 0, terms, 0.25 * terms).sum(0)
    assert bool((J[:, 0] >= lo - 1e-12).all() and (J[:, 0] <= hi + 1e-12).all())


# -------------------------------------------------------------------- metrics


def neural_metric(spec, seed, hidden=8, eps=0.01, w2=0.5):
    dyn = spec.plant
    metric = NeuralMetric(spec.n, dyn.kernel, dyn.x_star, hidden=hidden, eps=eps, seed=seed)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        metric.W2.data.normal_(0, w2, generator=g)
        metric.b1.data.normal_(0, 0.5, generator=g)
        metric.G0.data.add_(0.3 * torch.randn(spec.n, spec.n, generator=g, dtype=F64))
    return metric


def sample_domain(spec, count, seed):
    g = torch.Generator().manual_seed(seed)
    d = torch.tensor(spec.domain, dtype=F64).clamp(-10, 10)
    return d[:, 0] + torch.rand(count, spec.n, generator=g, dtype=F64) * (d[:, 1] - d[:, 0])


NEURAL_SYSTEMS = ["manchester3d", "pendulum", "inverted_pendulum"]


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("name", NEURAL_SYSTEMS)
def test_neural_metric_positive_definite(name, seed):
    spec = SPECS[name]
    eps = 0.01
    metric = neural_metric(spec, seed, eps=eps, w2=2.0)
    X = torch.cat([sample_domain(spec, 100, seed), torch.randn(20, spec.n, dtype=F64) * 100])
    M = metric(X).detach()
    assert M.shape == (len(X), spec.n, spec.n) and M.dtype == F64
    torch.testing.assert_close(M, M.transpose(-1, -2), rtol=0, atol=0)
    assert float(torch.linalg.eigvalsh(M)[:, 0].min()) > eps / 2


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("name", NEURAL_SYSTEMS)
def test_neural_metric_does_not_vary_along_g(name, seed):
    spec = SPECS[name]
    dyn = spec.plant
    metric = neural_metric(spec, seed)
    X = sample_domain(spec, 30, seed)
    n = spec.n
    dM = vmap(jacrev(lambda x: metric(x[None])[0]))(X).detach()  # (B, n, n, n): dM_ij / dx_k
    assert dM.shape == (len(X), n, n, n)
    assert float(dM.abs().max()) > 1e-3  # the metric really does depend on x
    along_g = torch.einsum("bijk,kc->bijc", dM, dyn.g)  # dM/dx . g_c for every column c
    scale = float(dM.abs().max()) * float(dyn.g.abs().max())
    assert float(along_g.abs().max()) <= 1e-13 * scale
    # dmetric is dM/dy with y = V^T (x - x*): dM/dx = dM/dy V^T
    dMdy = metric.dmetric(X)  # (B, r, n, n)
    torch.testing.assert_close(torch.einsum("blij,kl->bijk", dMdy, dyn.kernel), dM, rtol=1e-11, atol=1e-12)


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("name", NEURAL_SYSTEMS)
def test_neural_metric_mdot_is_the_directional_derivative(name, seed):
    spec = SPECS[name]
    dyn = spec.plant
    metric = neural_metric(spec, seed)
    X = sample_domain(spec, 30, seed + 100)
    g = torch.Generator().manual_seed(seed)
    dM = vmap(jacrev(lambda x: metric(x[None])[0]))(X).detach()
    fx = dyn.f(X)
    got = metric.mdot(X, fx)
    for u_scale in (0.0, 1.0, 100.0):  # Mdot does not depend on u
        u = torch.randn(len(X), spec.m, generator=g, dtype=F64) * u_scale
        xdot = dyn.closed_loop(X, u)
        want = torch.einsum("bijk,bk->bij", dM, xdot)
        tol = 1e-11 * (1 + float(want.abs().max()) + u_scale * float(dM.abs().max()))
        torch.testing.assert_close(got, want, rtol=0, atol=tol)


def test_neural_metric_jvp_along_trajectory():
    # Mdot(x) = d/dt M(x(t)) along xdot = f(x) + g u: a central difference in time
    spec = SPECS["manchester3d"]
    dyn = spec.plant
    metric = neural_metric(spec, 4)
    x = torch.tensor([[0.4, -0.3, 0.8]], dtype=F64)
    u = torch.tensor([[1.7]], dtype=F64)
    v = dyn.closed_loop(x, u)
    h = 1e-6
    fd = (metric(x + h * v) - metric(x - h * v)) / (2 * h)
    torch.testing.assert_close(metric.mdot(x, dyn.f(x)), fd, rtol=1e-6, atol=1e-7)


def test_neural_metric_with_zero_W2_is_constant():
    spec = SPECS["manchester3d"]
    dyn = spec.plant
    metric = NeuralMetric(spec.n, dyn.kernel, dyn.x_star, hidden=8, eps=0.01, seed=0)
    X = sample_domain(spec, 10, 0)
    M = metric(X)
    torch.testing.assert_close(M, M[:1].expand_as(M), rtol=0, atol=0)
    assert float(metric.mdot(X, dyn.f(X)).detach().abs().max()) == 0.0


def test_constant_and_identity_metrics():
    n = 3
    g = torch.Generator().manual_seed(0)
    A = torch.randn(n, n, generator=g, dtype=F64)
    M0 = A @ A.T + 0.5 * torch.eye(n, dtype=F64)
    cm = ConstantMetric(n, eps=0.01, M0=M0)
    torch.testing.assert_close(cm.matrix(), M0, rtol=1e-12, atol=1e-12)  # M0 - eps I is SPD: reproduced
    X = torch.randn(5, n, dtype=F64)
    torch.testing.assert_close(cm(X), M0.expand(5, n, n), rtol=1e-12, atol=1e-12)
    assert cm.fixed() is not None and float(torch.linalg.eigvalsh(cm.matrix().detach())[0]) > 0.01 / 2
    assert float(cm.mdot(X, X).detach().abs().max()) == 0.0
    im = IdentityMetric(n)
    torch.testing.assert_close(im(X), torch.eye(n, dtype=F64).expand(5, n, n))
    with torch.no_grad():
        cm.P.normal_(generator=g)
    assert float(torch.linalg.eigvalsh(cm.matrix().detach())[0]) >= 0.01 * (1 - 1e-12)  # P^T P + eps I, any P


def test_every_metric_kind_is_built_from_the_file_and_rebuilt_from_its_config():
    base = SPECS["pendulum"].source
    for kind, cls in (("identity", IdentityMetric), ("constant", ConstantMetric), ("neural", NeuralMetric)):
        assert "metric: constant}" in base
        spec = loads_system(base.replace("metric: constant}", f"metric: {kind}, metric_width: 7}}"))
        assert spec.metric_kind is cls
        m = metric_kinds.metric_for(spec)
        assert isinstance(m, cls) and m.kind == kind
        again = metric_kinds.metric_from_config(m.config(), spec, spec.plant.x_star)
        again.load_state_dict(m.state_dict())
        again.check_loaded(spec, spec.plant.x_star)
        assert again.config() == m.config()
        if kind == "neural":
            assert m.hidden == 7  # certificate.metric_width
    for bad in ("5000", "0", "2.5"):
        with pytest.raises(SpecError, match="certificate.metric_width"):
            loads_system(base.replace("metric: constant}", f"metric: neural, metric_width: {bad}}}"))
    with pytest.raises(ValueError, match="allowed: identity, constant, neural"):
        metric_kinds.kind("bogus")
    with pytest.raises(ValueError, match="metric.config.hidden"):
        metric_kinds.metric_from_config({"kind": "neural", "hidden": 0}, SPECS["pendulum"], SPECS["pendulum"].plant.x_star)
