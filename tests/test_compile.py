"""ccmcert.system.compile: the one table of operations, checked against CasADi (CONVENTIONS.md, habit 6).

For every entry of `OPS`, a small SX expression that produces that operation is compiled;
the torch evaluator must agree with CasADi's own numeric evaluation (casadi.Function) and
the interval evaluator must enclose CasADi's values at points sampled in random boxes.
The same is checked for the compiled dynamics of every system file in systems/.
"""

from __future__ import annotations

import math
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
import torch

from ccmcert.system.compile import OPS, CompiledExpr
from ccmcert.errors import CcmcertError, UnsupportedOpError
from ccmcert.arith.interval import Interval
from ccmcert.model.spec import load_system

F64 = torch.float64
SYSTEMS = sorted((Path(__file__).resolve().parents[1] / "systems").glob("*.yaml"))
OP_NAMES = {getattr(ca, n): n for n in dir(ca) if n.startswith("OP_")}
RTOL, ATOL = 1e-12, 1e-14


# For each op code: an expression of (x, y) that contains it, and the box to sample in.
BUILDERS = {
    ca.OP_ADD: (lambda x, y: x + y, [(-5, 5), (-5, 5)]),
    ca.OP_SUB: (lambda x, y: x - y, [(-5, 5), (-5, 5)]),
    ca.OP_MUL: (lambda x, y: x * y, [(-5, 5), (-5, 5)]),
    ca.OP_DIV: (lambda x, y: x / y, [(-5, 5), (0.5, 4)]),
    ca.OP_NEG: (lambda x, y: -x, [(-5, 5), (-1, 1)]),
    ca.OP_SQ: (lambda x, y: x**2, [(-5, 5), (-1, 1)]),
    ca.OP_TWICE: (lambda x, y: x + x, [(-5, 5), (-1, 1)]),
    ca.OP_INV: (lambda x, y: 1 / x, [(0.2, 5), (-1, 1)]),
    ca.OP_CONSTPOW: (lambda x, y: x**2.5 + x**-1.5 + x**0.3, [(0.1, 4), (-1, 1)]),
    ca.OP_POW: (lambda x, y: x**y, [(0.1, 4), (-2, 2)]),
    ca.OP_SQRT: (lambda x, y: ca.sqrt(x), [(0.0, 9), (-1, 1)]),
    ca.OP_EXP: (lambda x, y: ca.exp(x), [(-5, 5), (-1, 1)]),
    ca.OP_LOG: (lambda x, y: ca.log(x), [(0.05, 20), (-1, 1)]),
    ca.OP_SIN: (lambda x, y: ca.sin(x), [(-10, 10), (-1, 1)]),
    ca.OP_COS: (lambda x, y: ca.cos(x), [(-10, 10), (-1, 1)]),
    ca.OP_TAN: (lambda x, y: ca.tan(x), [(-1.3, 1.3), (-1, 1)]),
    ca.OP_TANH: (lambda x, y: ca.tanh(x), [(-5, 5), (-1, 1)]),
    ca.OP_SINH: (lambda x, y: ca.sinh(x), [(-5, 5), (-1, 1)]),
    ca.OP_COSH: (lambda x, y: ca.cosh(x), [(-5, 5), (-1, 1)]),
    ca.OP_ATAN: (lambda x, y: ca.atan(x), [(-20, 20), (-1, 1)]),
    ca.OP_ASIN: (lambda x, y: ca.asin(x), [(-1, 1), (-1, 1)]),
    ca.OP_ACOS: (lambda x, y: ca.acos(x), [(-1, 1), (-1, 1)]),
    # atan2(y, x) on a box around the origin: its boxes meet the cut x <= 0, y = 0 and the quadrants' edges
    ca.OP_ATAN2: (lambda x, y: ca.atan2(y, x), [(-3, 3), (-2, 2)]),
    ca.OP_FABS: (lambda x, y: ca.fabs(x - y), [(-5, 5), (-1, 1)]),
    # sign appears as the derivative of fabs
    ca.OP_SIGN: (lambda x, y: ca.jacobian(ca.fabs(x) * y, x), [(-5, 5), (-1, 1)]),
}


def casadi_eval(fn: ca.Function, X: np.ndarray) -> np.ndarray:
    """CasADi's own numeric evaluation, point by point: (B, n) -> (B, rows, cols)."""
    return np.stack([np.array(fn(ca.DM(x))) for x in X])


def sample_in(domain: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    lo, hi = domain[:, 0], domain[:, 1]
    return lo + rng.random((count, len(lo))) * (hi - lo)


def random_boxes(domain: np.ndarray, count: int, rng: np.random.Generator, rel_width=0.1):
    """Small random boxes inside `domain` (the last quarter of them degenerate)."""
    lo, hi = domain[:, 0], domain[:, 1]
    c = sample_in(domain, count, rng)
    w = rng.random((count, len(lo))) * rel_width * (hi - lo)
    w[3 * count // 4:] = 0.0
    blo = np.clip(c - w, lo, hi)
    bhi = np.clip(c + w, lo, hi)
    return blo, bhi


def points_in_boxes(blo: np.ndarray, bhi: np.ndarray, per_box: int, rng: np.random.Generator) -> np.ndarray:
    """(boxes, per_box, n): two corners, the centre and random points of each box."""
    B, n = blo.shape
    t = rng.random((B, per_box, n))
    t[:, 0], t[:, 1], t[:, 2] = 0.0, 1.0, 0.5
    if per_box > 4:  # a random corner
        t[:, 3] = rng.integers(0, 2, (B, n))
    return np.clip(blo[:, None] + t * (bhi - blo)[:, None], blo[:, None], bhi[:, None])


def assert_encloses(r: Interval, vals: np.ndarray, box_of_point: np.ndarray, what: str):
    """vals (B, P, ...) must lie in r (B, ...)."""
    lo, hi = r.lo.numpy()[:, None], r.hi.numpy()[:, None]
    assert not np.isnan(lo).any() and not np.isnan(hi).any(), f"{what}: NaN bound"
    ok = (lo <= vals) & (vals <= hi)
    if not ok.all():
        idx = np.argwhere(~ok)[0]
        b, p = idx[0], idx[1]
        raise AssertionError(f"{what}: value {vals[tuple(idx)]!r} outside [{lo[(b, 0, *idx[2:])]!r}, "
                             f"{hi[(b, 0, *idx[2:])]!r}] at point {box_of_point[b, p].tolist()}")


# ------------------------------------------------------------- the table of ops


def test_every_op_in_the_table_has_a_builder():
    missing = [OP_NAMES.get(op, op) for op in OPS if op not in BUILDERS]
    assert not missing, f"add a BUILDERS entry for {missing}"


@pytest.mark.parametrize("op", sorted(OPS), ids=lambda op: OPS[op].name)
def test_op_against_casadi(op):
    build, dom = BUILDERS[op]
    x = ca.SX.sym("x", 2)
    expr = build(x[0], x[1])
    fn = ca.Function("f", [x], [ca.densify(expr)])
    program = [fn.instruction_id(k) for k in range(fn.n_instructions())]
    assert op in program, f"builder for {OPS[op].name} does not produce it: {[OP_NAMES[p] for p in program]}"
    ce = CompiledExpr(expr, x, OPS[op].name)
    domain = np.array(dom, dtype=float)
    rng = np.random.default_rng(op)

    # torch evaluator == CasADi's evaluation
    X = sample_in(domain, 64, rng)
    X = np.concatenate([X, domain.T])  # the corners of the sampling region too
    got = ce(torch.tensor(X, dtype=F64)).numpy()
    want = casadi_eval(fn, X)
    assert got.shape == want.shape == (len(X), *expr.shape)
    np.testing.assert_allclose(got, want, rtol=RTOL, atol=ATOL)

    # interval evaluator encloses CasADi's values in small boxes (and zero-width ones)
    for rel in (0.3, 0.02, 1e-6):
        blo, bhi = random_boxes(domain, 24, rng, rel)
        r = ce.interval(Interval(torch.tensor(blo, dtype=F64), torch.tensor(bhi, dtype=F64)))
        assert r.lo.shape == (24, *expr.shape)
        P = points_in_boxes(blo, bhi, 7, rng)
        vals = casadi_eval(fn, P.reshape(-1, 2)).reshape(24, 7, *expr.shape)
        assert_encloses(r, vals, P, f"{OPS[op].name} (box width {rel})")


def test_zero_width_box_gives_a_tight_enclosure():
    x = ca.SX.sym("x", 2)
    expr = ca.vertcat(ca.sin(x[0]) * ca.exp(x[1]), x[0] / (1 + x[1] ** 2), ca.atan(x[0] * x[1]))
    ce = CompiledExpr(expr, x)
    X = torch.tensor([[0.3, -1.2], [2.0, 0.5]], dtype=F64)
    r = ce.interval(Interval(X, X))
    v = ce(X)
    assert bool((r.lo <= v).all() and (v <= r.hi).all())
    assert float((r.hi - r.lo).max()) < 1e-12


def test_matrix_layout_constants_and_passthrough():
    # a 2 x 3 matrix mixing inputs passed straight through, constants, structural zeros and ops:
    # CasADi is column-major, the compiled result must keep (row, col) positions.
    x = ca.SX.sym("x", 3)
    expr = ca.SX(2, 3)
    expr[0, 0] = x[0]
    expr[1, 0] = 2.5
    expr[0, 1] = x[0] * x[1]
    expr[0, 2] = x[2]
    expr[1, 2] = ca.sin(x[1]) - x[2]
    ce = CompiledExpr(expr, x)
    assert (ce.rows, ce.cols) == (2, 3)
    rng = np.random.default_rng(0)
    X = rng.normal(size=(10, 3))
    fn = ca.Function("f", [x], [ca.densify(expr)])
    got = ce(torch.tensor(X, dtype=F64)).numpy()
    np.testing.assert_allclose(got, casadi_eval(fn, X), rtol=RTOL, atol=ATOL)
    np.testing.assert_array_equal(got[:, 1, 1], 0.0)
    np.testing.assert_array_equal(got[:, 0, 0], X[:, 0])
    box = Interval(torch.tensor(X - 0.1, dtype=F64), torch.tensor(X + 0.1, dtype=F64))
    r = ce.interval(box)
    assert r.lo.shape == (10, 2, 3)
    P = points_in_boxes(X - 0.1, X + 0.1, 6, rng)
    assert_encloses(r, casadi_eval(fn, P.reshape(-1, 3)).reshape(10, 6, 2, 3), P, "2x3 matrix")


def test_constant_expression():
    x = ca.SX.sym("x", 2)
    ce = CompiledExpr(ca.vertcat(ca.SX(3.0), ca.SX(-1.0)), x)
    X = torch.zeros(4, 2, dtype=F64)
    np.testing.assert_array_equal(ce(X).numpy()[:, :, 0], np.tile([3.0, -1.0], (4, 1)))
    r = ce.interval(Interval(X - 1, X + 1))
    assert bool((r.lo[:, 0, 0] <= 3.0).all() and (r.hi[:, 0, 0] >= 3.0).all())


def test_composite_expression_and_its_derivatives():
    x = ca.SX.sym("x", 3)
    f = ca.vertcat(ca.sin(x[0]) * x[1] ** 2 - ca.tanh(x[2]) / (2 + ca.cos(x[1])),
                   ca.exp(-x[0] ** 2) * ca.atan(x[1] - x[2]) + ca.sqrt(1 + x[2] ** 2),
                   ca.log(3 + ca.sin(x[0] * x[2])) - ca.cosh(x[1] / 3) + ca.sinh(x[0] / 4))
    for expr in (f, ca.jacobian(f, x), ca.jacobian(ca.vec(ca.jacobian(f, x)), x)):
        ce = CompiledExpr(expr, x)
        fn = ca.Function("f", [x], [ca.densify(expr)])
        rng = np.random.default_rng(1)
        dom = np.array([[-3.0, 3.0]] * 3)
        X = sample_in(dom, 40, rng)
        np.testing.assert_allclose(ce(torch.tensor(X, dtype=F64)).numpy(), casadi_eval(fn, X), rtol=1e-11, atol=1e-13)
        blo, bhi = random_boxes(dom, 16, rng, 0.05)
        r = ce.interval(Interval(torch.tensor(blo, dtype=F64), torch.tensor(bhi, dtype=F64)))
        P = points_in_boxes(blo, bhi, 6, rng)
        vals = casadi_eval(fn, P.reshape(-1, 3)).reshape(16, 6, *expr.shape)
        assert_encloses(r, vals, P, "composite")


def test_division_by_box_containing_zero_fails_closed():
    x = ca.SX.sym("x", 2)
    ce = CompiledExpr((1 + x[0] ** 2) / x[1], x)
    r = ce.interval(Interval(torch.tensor([[0.0, -1.0]], dtype=F64), torch.tensor([[1.0, 1.0]], dtype=F64)))
    assert float(r.lo[0, 0, 0]) == -math.inf and float(r.hi[0, 0, 0]) == math.inf


@pytest.mark.parametrize("make,opname", [
    (lambda y: ca.erf(y), "ERF"),
    (lambda y: ca.asinh(y), "ASINH"),
    (lambda y: ca.acosh(y) + y, "ACOSH"),
    (lambda y: ca.fmin(y, 1.0), "FMIN"),
    (lambda y: ca.fmod(y, 2 * y), "FMOD"),
    (lambda y: ca.floor(y), "FLOOR"),
    (lambda y: ca.if_else(y > 0, y, -y), "LT"),
])
def test_unsupported_op_raises_at_compile_time(make, opname):
    x = ca.SX.sym("x", 1)
    with pytest.raises(UnsupportedOpError, match=f"(?i){opname}") as info:
        CompiledExpr(make(x[0]) + ca.sin(x[0]), x, "myexpr")
    assert isinstance(info.value, CcmcertError)
    assert "myexpr" in str(info.value)


# ------------------------------------------------------------ the system files


def _spec_domain(spec) -> np.ndarray:
    """The declared domain, with unbounded sides replaced by a bounded sampling region."""
    d = np.array(spec.domain, dtype=float)
    return np.clip(d, -10.0, 10.0)


@pytest.fixture(scope="module", params=SYSTEMS, ids=lambda p: p.stem)
def system(request):
    spec = load_system(request.param)
    x = spec.x
    f_fn = ca.Function("f", [x], [ca.densify(spec.f)])
    j_fn = ca.Function("J", [x], [ca.densify(ca.jacobian(spec.f, x))])
    h_fns = [ca.Function(f"H{i}", [x], [ca.densify(ca.hessian(spec.f[i], x)[0])]) for i in range(spec.n)]
    return spec, f_fn, j_fn, h_fns


def test_system_files_exist():
    assert len(SYSTEMS) >= 4


def _hessian_casadi(h_fns, X):
    # H[b, i, j, k] = d^2 f_i / dx_j dx_k = d (df/dx)_ij / dx_k
    return np.stack([casadi_eval(h, X) for h in h_fns], axis=1)


def test_system_dynamics_against_casadi(system):
    spec, f_fn, j_fn, h_fns = system
    dyn = spec.plant
    n = spec.n
    rng = np.random.default_rng(7)
    X = sample_in(_spec_domain(spec), 50, rng)
    X = np.concatenate([X, np.array(spec.x_star)[None]])
    Xt = torch.tensor(X, dtype=F64)
    np.testing.assert_allclose(dyn.f(Xt).numpy(), casadi_eval(f_fn, X)[:, :, 0], rtol=RTOL, atol=ATOL)
    np.testing.assert_allclose(dyn.jacobian(Xt).numpy(), casadi_eval(j_fn, X), rtol=RTOL, atol=ATOL)
    H = dyn.hessian(Xt).numpy()
    assert H.shape == (len(X), n, n, n)
    np.testing.assert_allclose(H, _hessian_casadi(h_fns, X), rtol=RTOL, atol=ATOL)
    # the closed loop f + g(x) u (g at the nominal parameters) and the equilibrium
    u = rng.normal(size=(len(X), spec.m))
    g_nominal = spec.g_xp if spec.p.numel() == 0 else ca.substitute(spec.g_xp, spec.p, ca.DM(dyn.p_nominal.numpy()))
    G = casadi_eval(ca.Function("g", [spec.x], [ca.densify(ca.SX(g_nominal))]), X)  # (B, n, m)
    np.testing.assert_allclose(dyn.closed_loop(Xt, torch.tensor(u, dtype=F64)).numpy(),
                               casadi_eval(f_fn, X)[:, :, 0] + np.einsum("bij,bj->bi", G, u), rtol=RTOL, atol=1e-12)
    xs = torch.tensor(np.array(spec.x_star)[None], dtype=F64)
    us = torch.tensor(np.array(spec.u_star)[None], dtype=F64)
    assert float(dyn.closed_loop(xs, us).abs().max()) < 1e-12


@pytest.mark.parametrize("rel", [0.1, 0.01, 0.0])
def test_system_interval_enclosures(system, rel):
    spec, f_fn, j_fn, h_fns = system
    dyn = spec.plant
    n = spec.n
    rng = np.random.default_rng(11 + int(rel * 1000))
    blo, bhi = random_boxes(_spec_domain(spec), 20, rng, rel)
    box = Interval(torch.tensor(blo, dtype=F64), torch.tensor(bhi, dtype=F64))
    P = points_in_boxes(blo, bhi, 6, rng)
    flat = P.reshape(-1, n)

    rf = dyn.f_box(box)
    assert rf.lo.shape == (20, n)
    assert_encloses(rf, casadi_eval(f_fn, flat)[:, :, 0].reshape(20, 6, n), P, f"{spec.name} f")
    rj = dyn.jacobian_box(box)
    assert rj.lo.shape == (20, n, n)
    assert_encloses(rj, casadi_eval(j_fn, flat).reshape(20, 6, n, n), P, f"{spec.name} df/dx")
    rh = dyn.hessian_box(box)
    assert rh.lo.shape == (20, n, n, n)
    assert_encloses(rh, _hessian_casadi(h_fns, flat).reshape(20, 6, n, n, n), P, f"{spec.name} d2f/dx2")
    if rel == 0.0 and not spec.uncertain:  # a point box: the enclosure is tight around the value
        for r in (rf, rj, rh):
            assert float((r.hi - r.lo).max()) < 1e-9


def test_pow_with_negative_base_encloses_casadi():
    x = ca.SX.sym("x", 2)
    expr = x[0] ** x[1]
    ce = CompiledExpr(expr, x)
    fn = ca.Function("f", [x], [expr])
    X = np.array([[-2.0, 3.0], [-1.5, 2.0]])
    vals = casadi_eval(fn, X)  # (-2)**3 = -8, (-1.5)**2 = 2.25: real, finite
    np.testing.assert_allclose(ce(torch.tensor(X, dtype=F64)).numpy(), vals, rtol=RTOL)
    r = ce.interval(Interval(torch.tensor(X, dtype=F64), torch.tensor(X, dtype=F64)))
    assert_encloses(r, vals[:, None], X[:, None], "x**y")


ALL_FUNCTIONS_SYSTEM = """
name: every_function
states: [a, b]
inputs: [u]
parameters: {k: 0.5}
f:
  - sin(a) * cos(b) + tan(k * a) + exp(-a**2) + log(2 + b) + sqrt(3 + a) - (sin(1) + tan(0.5) + exp(-1) + log(2) + sqrt(4))
  - tanh(a) + sinh(k * b) - cosh(k * a) + atan(a * b) + a**b - a**2.5 / (1 + b**2) + 1 - 1 + asin(k * b) - acos(b / 2) + atan2(b, a) * atan2(a, -b - 2)
g:
  - [0]
  - [1]
equilibrium:
  x: [1, 0]
domain:
  a: [0.5, 1.5]
  b: [-1, 1]
"""


def test_every_parser_function_compiles_with_derivatives():
    from ccmcert.model.spec import loads_system

    spec = loads_system(ALL_FUNCTIONS_SYSTEM)
    dyn = spec.plant
    x = spec.x
    f_fn = ca.Function("f", [x], [ca.densify(spec.f)])
    j_fn = ca.Function("J", [x], [ca.densify(ca.jacobian(spec.f, x))])
    h_fns = [ca.Function(f"H{i}", [x], [ca.densify(ca.hessian(spec.f[i], x)[0])]) for i in range(2)]
    rng = np.random.default_rng(3)
    dom = np.array(spec.domain)
    X = sample_in(dom, 30, rng)
    Xt = torch.tensor(X, dtype=F64)
    np.testing.assert_allclose(dyn.f(Xt).numpy(), casadi_eval(f_fn, X)[:, :, 0], rtol=RTOL, atol=ATOL)
    np.testing.assert_allclose(dyn.jacobian(Xt).numpy(), casadi_eval(j_fn, X), rtol=RTOL, atol=ATOL)
    np.testing.assert_allclose(dyn.hessian(Xt).numpy(), _hessian_casadi(h_fns, X), rtol=1e-11, atol=1e-13)
    blo, bhi = random_boxes(dom, 16, rng, 0.05)
    box = Interval(torch.tensor(blo, dtype=F64), torch.tensor(bhi, dtype=F64))
    P = points_in_boxes(blo, bhi, 6, rng)
    flat = P.reshape(-1, 2)
    assert_encloses(dyn.f_box(box), casadi_eval(f_fn, flat)[:, :, 0].reshape(16, 6, 2), P, "f")
    assert_encloses(dyn.jacobian_box(box), casadi_eval(j_fn, flat).reshape(16, 6, 2, 2), P, "df/dx")
    assert_encloses(dyn.hessian_box(box), _hessian_casadi(h_fns, flat).reshape(16, 6, 2, 2, 2), P, "d2f/dx2")


# --- the levelled schedule against the instructions one by one ---------------------------------

def _system_exprs(spec):
    x = spec.x
    f = ca.densify(spec.f)
    return [CompiledExpr(f, x, "f"), CompiledExpr(ca.jacobian(spec.f, x), x, "J"),
            CompiledExpr(ca.hessian(spec.f[0], x)[0], x, "H0")]


def test_schedule_equals_the_scalar_interpreter(system):
    """Each stacked call applies the rule entry by entry, so the levels give the values and the
    enclosures of the instructions one by one, bit for bit (NaN where they give NaN)."""
    spec = system[0]
    rng = np.random.default_rng(3)
    blo, bhi = random_boxes(_spec_domain(spec), 40, rng, 0.2)
    box = Interval(torch.tensor(blo, dtype=F64), torch.tensor(bhi, dtype=F64))
    X = torch.tensor(sample_in(_spec_domain(spec), 40, rng), dtype=F64)
    for ce in _system_exprs(spec):
        got, ref = ce.interval_by_levels(box), ce.interval_by_instruction(box)
        assert torch.equal(got.lo.nan_to_num(7.0), ref.lo.nan_to_num(7.0))
        assert torch.equal(got.hi.nan_to_num(7.0), ref.hi.nan_to_num(7.0))
        assert torch.equal(ce.points_by_levels(X).nan_to_num(7.0), ce.points_by_instruction(X).nan_to_num(7.0))


def test_schedule_gradient_matches_the_scalar_interpreter():
    spec = load_system(SYSTEMS[[p.stem for p in SYSTEMS].index("two_link_arm")])
    ce = CompiledExpr(ca.densify(spec.f), spec.x, "f")
    X = torch.tensor(sample_in(_spec_domain(spec), 16, np.random.default_rng(5)), dtype=F64)
    a, b = X.clone().requires_grad_(True), X.clone().requires_grad_(True)
    w = torch.linspace(-1, 1, ce.rows * ce.cols, dtype=F64).reshape(ce.rows, ce.cols)
    (ce.points_by_levels(a) * w).sum().backward()
    (ce.points_by_instruction(b) * w).sum().backward()
    torch.testing.assert_close(a.grad, b.grad, rtol=1e-13, atol=1e-13)


def test_schedule_chunks_and_empty_batches(monkeypatch):
    """A batch split into chunks gives the unsplit result; an empty batch has the right shape."""
    import ccmcert.system.compile as compile_mod
    spec = load_system(SYSTEMS[[p.stem for p in SYSTEMS].index("cartpole")])
    ce = CompiledExpr(ca.jacobian(spec.f, spec.x), spec.x, "J")
    rng = np.random.default_rng(9)
    blo, bhi = random_boxes(_spec_domain(spec), 37, rng, 0.1)
    box = Interval(torch.tensor(blo, dtype=F64), torch.tensor(bhi, dtype=F64))
    X = torch.tensor(sample_in(_spec_domain(spec), 37, rng), dtype=F64)
    whole, whole_x = ce.interval_by_levels(box), ce.points_by_levels(X)
    monkeypatch.setattr(compile_mod, "CHUNK_BYTES", 16 * ce.schedule.n_rows * 5)  # 5 boxes a chunk
    assert ce._chunk() == 5
    parts = ce.interval_by_levels(box)
    assert torch.equal(parts.lo, whole.lo) and torch.equal(parts.hi, whole.hi)
    assert torch.equal(ce.points_by_levels(X), whole_x)
    for way in (ce.interval_by_levels, ce.interval_by_instruction):
        assert way(Interval(box.lo[:0], box.hi[:0])).lo.shape == (0, ce.rows, ce.cols)
    for way in (ce.points_by_levels, ce.points_by_instruction):
        assert way(X[:0]).shape == (0, ce.rows, ce.cols)


def test_schedule_groups_share_calls():
    """Same-rule operations of one level run as one call: a sum of sines has two levels, and
    runs by levels; a program that levels do not group runs one instruction at a time."""
    x = ca.SX.sym("x", 6)
    ce = CompiledExpr(ca.vertcat(*[ca.sin(x[i]) for i in range(6)]) + 1.5, x, "s")
    assert [g.rule.name for g in ce.schedule.groups] == ["sin", "add"]
    assert [g.stop - g.start for g in ce.schedule.groups] == [6, 6] and ce.levelled
    chain = CompiledExpr(ca.sin(ca.cos(x[0]) * x[1]), x, "chain")  # cos, mul, sin: one per level
    assert len(chain.schedule.groups) == 3 and not chain.levelled


# ------------------------------------------------------------ atan2's cut


def test_atan2_is_enclosed_within_pi_on_its_cut_and_fails_closed_at_the_origin():
    x = ca.SX.sym("x", 2)  # atan2(x_1, x_0): x_0 the abscissa
    ce = CompiledExpr(ca.atan2(x[1], x[0]), x)
    lo = torch.tensor([[-2.0, 0.0], [-2.0, -1.0], [-1.0, -1.0], [1.0, -1.0], [-2.0, 1e-300]], dtype=F64)
    hi = torch.tensor([[-1.0, 1.0], [-1.0, -0.0], [1.0, 1.0], [2.0, 1.0], [-1.0, 1.0]], dtype=F64)
    r = ce.interval(Interval(lo, hi))
    pi_up = math.nextafter(math.pi, math.inf)
    assert r.lo[:2, 0, 0].tolist() == [-pi_up, -pi_up] and r.hi[:2, 0, 0].tolist() == [pi_up, pi_up]  # on the cut
    assert r.lo[2, 0, 0] == -math.inf and r.hi[2, 0, 0] == math.inf  # around the origin: undefined there
    assert -math.pi / 4 - 1e-12 < r.lo[3, 0, 0] < -math.pi / 4 and math.pi / 4 < r.hi[3, 0, 0] < math.pi / 4 + 1e-12
    assert r.hi[4, 0, 0] == pi_up and r.lo[4, 0, 0] > 0  # just above the cut: up to pi, not beyond
    assert ce.jumps(Interval(lo, hi)).tolist() == [True, True, True, False, False]


ATAN2_SYSTEM = """
name: bearing
states: [a, b]
inputs: [u]
f:
  - 1 - a + 0.5 * asin(b / 4)
  - atan2(b, a) - acos(b / 4) + acos(0)
g:
  - [0]
  - [1]
equilibrium:
  x: [1, 0]
domain:
  a: [-2, 2]
  b: [-2, 2]
"""


def test_a_system_with_atan2_encloses_f_and_fails_its_derivatives_closed_on_the_cut():
    from ccmcert.model.spec import loads_system

    spec = loads_system(ATAN2_SYSTEM)
    dyn = spec.plant
    assert not dyn.smooth  # f jumps across the cut: no mean value form rests on d2f/dx2
    x = spec.x
    f_fn = ca.Function("f", [x], [ca.densify(spec.f)])
    j_fn = ca.Function("J", [x], [ca.densify(ca.jacobian(spec.f, x))])
    rng = np.random.default_rng(5)
    dom = np.array(spec.domain)
    X = sample_in(dom, 30, rng)
    np.testing.assert_allclose(dyn.f(torch.tensor(X, dtype=F64)).numpy(), casadi_eval(f_fn, X)[:, :, 0], rtol=RTOL, atol=ATOL)
    blo, bhi = random_boxes(dom, 40, rng, 0.3)
    box = Interval(torch.tensor(blo, dtype=F64), torch.tensor(bhi, dtype=F64))
    P = points_in_boxes(blo, bhi, 7, rng)
    flat = P.reshape(-1, 2)
    assert_encloses(dyn.f_box(box), casadi_eval(f_fn, flat)[:, :, 0].reshape(40, 7, 2), P, "f")
    J = dyn.jacobian_box(box)
    assert_encloses(J, casadi_eval(j_fn, flat).reshape(40, 7, 2, 2), P, "df/dx")
    cut = (blo[:, 0] <= 0) & (blo[:, 1] <= 0) & (bhi[:, 1] >= 0)
    assert cut.any() and (~cut).any()
    whole = torch.isinf(J.lo).all(-1).all(-1) & torch.isinf(J.hi).all(-1).all(-1)
    np.testing.assert_array_equal(whole.numpy(), cut)
    H = dyn.hessian_box(box)
    assert bool(torch.isinf(H.lo[torch.tensor(cut)]).all()) and bool(torch.isfinite(H.lo[torch.tensor(~cut)]).any())

