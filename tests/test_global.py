"""Certificates on unbounded domains (docs/theory.md, section 10): the interval rules on infinite
endpoints, the partition of R^n, verdicts against a known global threshold, the honest UNKNOWN
of a term that grows without bound, and the pendulums certified on all of R^2."""

from __future__ import annotations

import math

import mpmath
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from ccmcert.model import activation as act
from ccmcert.arith import interval as iv
from ccmcert.artifact.artifact import load_certificate, read_record
from ccmcert.claims.bounds import lambda_max_lower, q_enclosure_at, q_upper_bound
from ccmcert.cli.cli import app
from ccmcert.model.enclosures import algorithm1, jacobian_natural, pre_activation
from ccmcert.arith.interval import Interval
from ccmcert.claims.proof import centres, leaves, shares, split, split_points
from ccmcert.claims.report import CERTIFIED, FALSIFIED, UNKNOWN
from ccmcert.claims.required import region_search
from ccmcert.model.spec import loads_system
from problems import linear_closed_loop, threshold_rho, verify_edited

D = torch.float64
INF = math.inf
ROOT = __import__("pathlib").Path(__file__).resolve().parents[1]
mpmath.mp.prec = 200

# ------------------------------------------------- interval rules on unbounded inputs

ENDS = (-1e6, -3.7, 0.0, 0.5, 2.0, 1e6)
FAR = (0.0, 1.0, 7.5, 1e3, 1e6, 1e12, 1e100, 1e300)


def unbounded_intervals() -> list[tuple[float, float]]:
    return [(-INF, INF)] + [(a, INF) for a in ENDS] + [(-INF, b) for b in ENDS]


def far_points(lo: float, hi: float) -> list[float]:
    """Finite points of an unbounded interval, out to 1e300 from its finite end."""
    if math.isinf(lo) and math.isinf(hi):
        return [s * d for d in FAR for s in (1.0, -1.0)]
    if math.isinf(hi):
        return [lo + d for d in FAR]
    return [hi - d for d in FAR]


def _exact(fn, x: float):
    try:
        return fn(mpmath.mpf(x))
    except (ValueError, ZeroDivisionError):
        return None  # undefined: the rule must give the whole line


UNARY = {
    "neg": (iv.neg, lambda x: -x), "sq": (iv.sq, lambda x: x * x), "exp": (iv.exp, mpmath.exp),
    "log": (iv.log, lambda x: mpmath.log(x) if x > 0 else None), "sqrt": (iv.sqrt, lambda x: mpmath.sqrt(x) if x >= 0 else None),
    "tanh": (iv.tanh, mpmath.tanh), "atan": (iv.atan, mpmath.atan), "sinh": (iv.sinh, mpmath.sinh),
    "cosh": (iv.cosh, mpmath.cosh), "fabs": (iv.fabs, abs), "sin": (iv.sin, mpmath.sin), "cos": (iv.cos, mpmath.cos),
    "tan": (iv.tan, mpmath.tan), "inv": (iv.inv, lambda x: 1 / x if x != 0 else None),
    "asin": (iv.asin, lambda x: mpmath.asin(x) if abs(x) <= 1 else None),
    "acos": (iv.acos, lambda x: mpmath.acos(x) if abs(x) <= 1 else None),
    "powi3": (lambda a: iv.powi(a, 3), lambda x: x**3), "powi4": (lambda a: iv.powi(a, 4), lambda x: x**4),
    "powi-2": (lambda a: iv.powi(a, -2), lambda x: x**-2 if x != 0 else None),
    "powc0.5": (lambda a: iv.powc(a, 0.5), lambda x: mpmath.sqrt(x) if x >= 0 else None),
    "scale-2": (lambda a: iv.scale(-2.0, a), lambda x: -2 * x), "scale0": (lambda a: iv.scale(0.0, a), lambda x: 0 * x),
    "sigma": (lambda a: act.activation(a, 0.3), lambda x: 0.3 * x + 0.7 * mpmath.log1p(mpmath.exp(x))),
    "sigma'": (lambda a: act.activation_slope(a, 0.3), lambda x: 0.3 + 0.7 / (1 + mpmath.exp(-x))),
}


def _check(r: Interval, i: int, v, what: str):
    lo, hi = float(r.lo[i]), float(r.hi[i])
    assert not (math.isnan(lo) or math.isnan(hi)) and lo <= hi, f"{what}: [{lo}, {hi}]"
    if v is None:
        assert lo == -INF and hi == INF, f"{what}: undefined somewhere, but [{lo}, {hi}]"
    else:
        assert lo <= v <= hi, f"{what}: {mpmath.nstr(v, 8)} not in [{lo}, {hi}]"


@pytest.mark.parametrize("name", sorted(UNARY))
def test_every_unary_rule_encloses_far_points_of_unbounded_inputs(name):
    rule, fn = UNARY[name]
    pairs = unbounded_intervals()
    r = rule(Interval(torch.tensor([p[0] for p in pairs], dtype=D), torch.tensor([p[1] for p in pairs], dtype=D)))
    for i, (lo, hi) in enumerate(pairs):
        pts = far_points(lo, hi)
        values = [_exact(fn, x) for x in pts]
        undefined = any(v is None for v in values)
        for x, v in zip(pts, values):
            _check(r, i, None if undefined else v, f"{name}({x}) on [{lo}, {hi}]")


@pytest.mark.parametrize("name,rule,fn", [("add", iv.add, lambda x, y: x + y), ("sub", iv.sub, lambda x, y: x - y),
                                          ("mul", iv.mul, lambda x, y: x * y),
                                          ("div", iv.div, lambda x, y: x / y if y != 0 else None),
                                          ("atan2", iv.atan2, lambda y, x: None if x == y == 0 else mpmath.atan2(y, x))])
def test_every_binary_rule_encloses_far_points_of_unbounded_inputs(name, rule, fn):
    pairs = unbounded_intervals() + [(-2.0, 3.0), (0.0, 0.0), (1.0, 4.0)]
    A = [(a, b) for a in pairs for b in pairs]
    ia = Interval(torch.tensor([p[0][0] for p in A], dtype=D), torch.tensor([p[0][1] for p in A], dtype=D))
    ib = Interval(torch.tensor([p[1][0] for p in A], dtype=D), torch.tensor([p[1][1] for p in A], dtype=D))
    r = rule(ia, ib)
    for i, (pa, pb) in enumerate(A):
        xs = far_points(*pa) if math.isinf(pa[0]) or math.isinf(pa[1]) else [pa[0], pa[1], 0.5 * (pa[0] + pa[1])]
        ys = far_points(*pb) if math.isinf(pb[0]) or math.isinf(pb[1]) else [pb[0], pb[1], 0.5 * (pb[0] + pb[1])]
        vals = [fn(mpmath.mpf(x), mpmath.mpf(y)) for x in xs for y in ys]
        undefined = any(v is None for v in vals)
        for v in vals:
            _check(r, i, None if undefined else v, f"{name} on {pa} x {pb}")


def test_the_slope_enclosure_on_an_unbounded_pre_activation_is_alpha_to_one():
    s = act.activation_slope(Interval(torch.tensor([-INF, -INF, 3.0], dtype=D), torch.tensor([INF, -2.0, INF], dtype=D)), 0.3)
    assert float(s.lo[0]) == pytest.approx(0.3) and float(s.hi[0]) == 1.0
    assert 0.3 <= float(s.lo[1]) <= float(s.hi[1]) < 1.0 and 0.3 < float(s.lo[2]) and float(s.hi[2]) == 1.0


def _random_controller(n=3, m=2, hidden=(5, 4), seed=0):
    from ccmcert.model.nets import Controller

    gen = torch.Generator().manual_seed(seed)
    K = torch.randn(m, n, generator=gen, dtype=D)
    ctrl = Controller(n, m, hidden, 0.3, torch.zeros(n, dtype=D), torch.zeros(m, dtype=D), K)
    with torch.no_grad():
        for p in ctrl.parameters():
            p.add_(0.5 * torch.randn(p.shape, generator=gen, dtype=D))
    return ctrl, gen


@pytest.mark.parametrize("hidden", [(6,), (5, 4)])
def test_du_dx_over_unbounded_boxes_encloses_far_points_and_stays_within_algorithm1(hidden):
    ctrl, gen = _random_controller(hidden=hidden)
    boxes = torch.tensor([[[-INF, INF]] * 3, [[0.0, INF], [-1.0, 1.0], [-INF, 2.0]], [[1e6, INF], [3.0, 4.0], [-5.0, -4.0]]],
                         dtype=D)
    box = Interval(boxes[:, :, 0], boxes[:, :, 1])
    du, pres = jacobian_natural(ctrl, box)
    g = algorithm1(ctrl)
    assert bool(torch.isfinite(du.lo).all() & torch.isfinite(du.hi).all())
    assert bool((du.lo >= g.lo - 1e-12).all() & (du.hi <= g.hi + 1e-12).all())
    x = torch.stack([torch.from_numpy(np.array(np.meshgrid(*[far_points(*b)[:6] if math.isinf(b[0]) or math.isinf(b[1])
                                                             else [b[0], b[1]] for b in bx.tolist()])).reshape(3, -1).T)
                     for bx in boxes[:1]])[0]
    x = torch.cat([x, boxes[1:, :, 0].clamp(min=-1e8, max=1e8), boxes[1:, :, 1].clamp(min=-1e8, max=1e8)])
    which = [0] * (x.shape[0] - 4) + [1, 2, 1, 2]
    J = torch.autograd.functional.jacobian(lambda z: ctrl(z).sum(0), x).permute(1, 0, 2)  # (B, m, n)
    for k, b in enumerate(which):
        assert bool((du.lo[b] <= J[k] + 1e-9).all() & (J[k] <= du.hi[b] + 1e-9).all()), (k, b)
        pre = torch.cat([x[k:k + 1] @ ctrl.layers()[0][0].T + ctrl.layers()[0][1]])
        assert bool((pres[0].lo[b] <= pre[0]).all() & (pre[0] <= pres[0].hi[b]).all())


def test_pre_activation_of_a_half_line_is_a_half_line_where_the_weights_agree():
    W = torch.tensor([[1.0, 0.0], [-2.0, 0.0], [1.0, -1.0], [0.0, 3.0]], dtype=D)
    b = torch.tensor([0.5, 0.0, 0.0, 1.0], dtype=D)
    p = pre_activation(W, b, Interval(torch.tensor([[2.0, -1.0]], dtype=D), torch.tensor([[INF, 1.0]], dtype=D)))
    assert float(p.lo[0, 0]) <= 2.5 and p.hi[0, 0] == INF  # x1 + 0.5 over [2, inf)
    assert p.lo[0, 1] == -INF and float(p.hi[0, 1]) >= -4.0  # -2 x1
    assert p.lo[0, 2] <= 1.0 and p.hi[0, 2] == INF
    assert float(p.lo[0, 3]) <= -2.0 and float(p.hi[0, 3]) >= 4.0 and math.isfinite(float(p.hi[0, 3]))  # x2 is bounded


# ------------------------------------------------------------ the partition of R^n


def test_split_points_are_finite_and_inside_every_side():
    lo = torch.tensor([-INF, -INF, 3.0, -INF, -1e300, 0.0], dtype=D)
    hi = torch.tensor([INF, -5.0, INF, 1e-3, INF, 1.0], dtype=D)
    s = split_points(lo, hi)
    assert bool(torch.isfinite(s).all() & (lo < s).all() & (s < hi).all())
    assert s.tolist()[:3] == [0.0, -10.0, 6.0] and s[5] == 0.5


def test_the_leaves_of_a_partition_of_r2_cover_far_points_and_their_shares_add_up():
    dom = torch.tensor([[-INF, INF], [-INF, INF]], dtype=D)
    boxes = dom[None]
    gen = torch.Generator().manual_seed(0)
    for _ in range(6):  # cut every box along a random side
        boxes = split(boxes, torch.randint(0, 2, (boxes.shape[0],), generator=gen))
    assert boxes.shape[0] == 64 and int(torch.isinf(boxes).flatten(1).any(1).sum()) > 0
    assert float(shares(boxes, dom).prod(1).sum()) == pytest.approx(1.0, abs=1e-12)
    pts = torch.tensor([[s1 * d1, s2 * d2] for d1 in FAR[:7] for d2 in FAR[:7] for s1 in (1, -1) for s2 in (1, -1)], dtype=D)
    inside = ((boxes[None, :, :, 0] <= pts[:, None]) & (pts[:, None] <= boxes[None, :, :, 1])).all(-1)
    assert bool(inside.any(1).all())
    c = centres(boxes)
    assert bool(torch.isfinite(c).all() & ((boxes[:, :, 0] <= c) & (c <= boxes[:, :, 1])).all())


# ------------------------------------------------ a known global threshold (X = R^2)

# xdot = (x2, -a sin x1 - b x2) + (0, 1) u with u = -K x: A(x) = A0 + cos(x1) A1, and for a
# constant M, lambda_max of M^(-1/2) Sym[M A] M^(-1/2) is convex in c = cos x1 in [-1, 1], so the
# largest rho with Q < 0 on all of R^2 is the smaller of the two linear thresholds at c = +-1.
A_SIN, B_DAMP, K_GAIN = 2.0, 1.0, np.array([[4.0, 2.0]])
M_FIXED = np.array([[2.0, 0.35], [0.35, 0.5]])


def _sin_system(rho: float, extra: str = ""):
    return loads_system(f"""
name: sine_global
states: [x1, x2]
inputs: [u]
f: [x2, -{A_SIN}*sin(x1) - {B_DAMP}*x2]
g: [[0], [1]]
equilibrium: {{x: [0, 0]}}
domain: {{x1: [-.inf, .inf], x2: [-.inf, .inf]}}
certificate: {{method: box, rho: {rho}, metric: constant}}
{extra}""")


def _global_threshold() -> float:
    B = np.array([[0.0], [1.0]])
    return min(threshold_rho(np.array([[0.0, 1.0], [-A_SIN * c, -B_DAMP]]), B, K_GAIN, M_FIXED) for c in (1.0, -1.0))


def test_a_known_global_threshold_is_certified_below_and_never_above():
    rstar = _global_threshold()
    assert rstar > 0.05
    spec = _sin_system(0.9 * rstar)
    loop = linear_closed_loop(spec, K_GAIN, M_FIXED, 0.9 * rstar)
    rep = region_search(loop, loop.plant.domain, 1e-9, 20_000, 20)
    assert rep.verdict == CERTIFIED, rep.reason
    for factor in (1.02, 1.3):
        spec = _sin_system(factor * rstar)
        loop = linear_closed_loop(spec, K_GAIN, M_FIXED, factor * rstar)
        rep = region_search(loop, loop.plant.domain, 1e-9, 20_000, 20)
        assert rep.verdict != CERTIFIED, rep.reason
        if rep.verdict == FALSIFIED:  # a proven counterexample: Q(x) has a positive eigenvalue there
            x = torch.tensor([rep.counterexample], dtype=D)
            with torch.no_grad():
                assert float(lambda_max_lower(q_enclosure_at(loop, x))[0]) > 0


def test_bounds_and_gradients_stay_finite_on_unbounded_boxes():
    """The learner's bound over unbounded boxes is finite here (cos is bounded, du/dx too), and
    so is its gradient: no inf - inf or 0 * inf reaches the weights."""
    from ccmcert.train.train import build_loop

    spec = _sin_system(0.1)
    loop, _ = build_loop(spec)
    with torch.no_grad():
        loop.controller.W_o.normal_(0.0, 0.1, generator=torch.Generator().manual_seed(1))
    boxes = torch.tensor([[[-INF, INF], [-INF, INF]], [[0.0, INF], [-INF, 1.0]], [[0.0, 1.0], [2.0, INF]]], dtype=D)
    ub = q_upper_bound(loop, Interval(boxes[:, :, 0], boxes[:, :, 1]), train=True)
    assert bool(torch.isfinite(ub).all())
    ub.sum().backward()
    grads = [p.grad for p in list(loop.controller.parameters()) + list(loop.metric.parameters()) if p.grad is not None]
    assert grads and all(bool(torch.isfinite(g).all()) for g in grads)


# ---------------------------------------------- what cannot be global, said plainly


def test_a_polynomial_term_on_an_unbounded_side_ends_unknown_with_the_reason():
    spec = loads_system("""
name: cubic
states: [x1]
inputs: [u]
f: [-x1 - x1**3]
g: [[1]]
equilibrium: {x: [0]}
domain: {x1: [-.inf, .inf]}
certificate: {method: box, rho: 0.5, metric: constant}
""")
    loop = linear_closed_loop(spec, np.array([[1.0]]), np.array([[1.0]]), 0.5)
    rep = region_search(loop, loop.plant.domain, 1e-9, 10_000, 30)
    assert rep.verdict == UNKNOWN and rep.unbounded_failure
    assert "df_1/dx1" in rep.reason and "not finite" in rep.reason and rep.evidence["boxes"] <= 3


def test_manchester3d_on_r3_says_why_no_constant_metric_can():
    import yaml

    data = yaml.safe_load((ROOT / "systems" / "manchester3d.yaml").read_text())
    data["domain"] = {s: [-INF, INF] for s in data["states"]}
    spec = loads_system(yaml.safe_dump(data))
    from ccmcert.train.train import build_loop

    loop, _ = build_loop(spec)
    rep = region_search(loop, loop.plant.domain, 1e-6, 10_000, 30)
    assert rep.verdict == UNKNOWN and rep.unbounded_failure and rep.obstruction is not None
    assert "no constant metric and no controller of this class" in rep.reason and "nilpotent" in rep.reason
    assert "nilpotent" in rep.obstruction.message and rep.to_dict()["obstruction"]["message"] == rep.obstruction.message
    # the claim: along x1 the closed loop does stop contracting (a proven counterexample far out)
    x = torch.tensor([[1e4, 0.0, 0.0], [-1e4, 0.0, 0.0]], dtype=D)
    with torch.no_grad():
        assert float(lambda_max_lower(q_enclosure_at(loop, x)).max()) > 0


# --------------------------------------------------- the pendulums on all of R^2


@pytest.fixture(scope="module")
def global_pendulum(tmp_path_factory):
    out = tmp_path_factory.mktemp("global") / "pg.pt"
    r = CliRunner().invoke(app, ["train", str(ROOT / "systems" / "pendulum_global.yaml"), "-o", str(out)])
    assert r.exit_code == 0, r.output[-3000:]
    return out


def test_the_pendulum_is_certified_on_all_of_r2_and_says_global(global_pendulum):
    cert = load_certificate(global_pendulum)
    assert bool(torch.isinf(cert.domain).all()) and cert.rho == 0.5
    r = CliRunner().invoke(app, ["verify", str(global_pendulum), "--falsify", "20000"])
    assert r.exit_code == 0, r.output[-3000:]
    assert "global" in r.output and "R^n" in r.output
    assert "X: theta in [-inf, inf], omega in [-inf, inf]" in r.output  # the report states what was certified
    roa = cert.record.roa
    assert math.isinf(roa["ball_radius"]) and math.isinf(roa["ellipsoid"]["level"])


@pytest.mark.slow
def test_trajectories_from_far_away_converge_at_the_certified_rate(global_pendulum):
    from ccmcert.sim.simulate import simulate

    # 6 s rather than the default 14 (a certified 100-fold decrease): every run from up to |x - x*| = 100
    # is within 1e-3 of its start's distance by t = 5, so `converged` (1 %) is the runs', not the horizon's
    res = simulate(load_certificate(global_pendulum), n=4, seed=1, t_final=6.0)
    assert max(t.initial_distance for t in res.trajectories) >= 99.0
    assert all(t.started_in_region and t.bound_held and t.converged for t in res.trajectories)
    assert not res.violations


@pytest.mark.parametrize("fmt", ["casadi", "c", "onnx"])
def test_the_global_controller_exports_and_rechecks_in_every_format(global_pendulum, tmp_path, fmt):
    """Issue 26: the check points of an unbounded X are finite (no infinite corner, no uniform
    draw between infinite bounds), reach far out along the unbounded sides, and the export and
    `verify --against` both succeed."""
    import shutil

    from ccmcert.export.export import check_points

    if fmt == "onnx":
        pytest.importorskip("onnxruntime", reason="the onnx format needs the export extra: pip install 'ccmcert[export]'")
    if fmt == "c" and not (shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")):
        pytest.skip("no C compiler on PATH")
    X, _ = check_points(load_certificate(global_pendulum))
    assert np.isfinite(X).all() and np.abs(X).max() > 1e6
    out = tmp_path / f"ctrl.{fmt}"
    r = CliRunner().invoke(app, ["export", str(global_pendulum), "--format", fmt, "-o", str(out)])
    assert r.exit_code == 0, r.output[-3000:]
    r = CliRunner().invoke(app, ["verify", str(global_pendulum), "--against", str(out)])
    assert r.exit_code == 0 and "agrees" in r.output, r.output[-3000:]


def test_a_partition_of_less_than_r2_is_not_certified(global_pendulum, tmp_path):
    # a record whose domain (and so the root of its partition) is a bounded box of R^2
    res = verify_edited(global_pendulum, tmp_path / "edited.pt", domain=torch.tensor([[-10.0, 10.0], [-10.0, 10.0]], dtype=D))
    assert not res.report.certified and any(d.startswith("domain") for d in res.disagreements)
    # a proof whose tree ends before it covers its root
    from ccmcert.artifact.record import pack_bits

    proof = read_record(global_pendulum).proof
    tree = {**proof["trees"][0], **pack_bits(np.array([1], dtype=np.uint8)),  # the root cut, its children missing
            "dims": torch.zeros(1, dtype=torch.uint8)}
    res = verify_edited(global_pendulum, tmp_path / "edited2.pt", proof={**proof, "trees": [tree]})
    assert not res.report.certified and "ends early" in res.report.reason


def test_input_limits_on_r2_give_the_exact_linear_level_and_u_stays_in_u():
    """With u = u* - K (x - x*) the largest M-level on which u in U is ubar^2 / (k M^-1 k'), and
    on X = R^2 the search reaches it below its finite cap."""
    from ccmcert.region.region import region_of_attraction

    spec = _sin_system(0.1, "input_bounds: {u: [-2, 3]}\n")
    loop = linear_closed_loop(spec, K_GAIN, M_FIXED, 0.1)
    roa = region_of_attraction(loop, loop.plant.domain, loop.plant.x_star, loop.residual())
    exact = 2.0**2 / float((K_GAIN @ np.linalg.inv(M_FIXED) @ K_GAIN.T)[0, 0])
    level = roa["ellipsoid"]["level"]
    assert math.isinf(roa["ellipsoid"]["level_domain"]) and exact * (1 - 1e-6) <= level <= exact
    L = np.linalg.cholesky(np.linalg.inv(M_FIXED))
    z = np.random.default_rng(0).normal(size=(4000, 2))
    z = z / np.linalg.norm(z, axis=1, keepdims=True) * math.sqrt(level)
    x = torch.tensor(z @ L.T, dtype=D)  # on the boundary (x' M x = level)
    with torch.no_grad():
        u = loop.controller(x)
    assert float(u.min()) >= -2.0 - 1e-9 and float(u.max()) <= 3.0 + 1e-9
    assert float(u.min()) <= -2.0 + 1e-3  # and the level is tight: the boundary reaches the limit


def test_a_domain_unbounded_in_some_coordinates_keeps_the_ellipsoid_inside_its_bounded_sides():
    """Regression: a domain with one bounded and one unbounded coordinate once gave an infinite
    level (a global claim) although only the slab was certified. Here the closed loop contracts on
    |x1| <= 0.5 and diverges for x1 beyond ~1.5, so a global claim would be false."""
    from ccmcert.region.region import in_region, region_of_attraction

    spec = loads_system("""
name: slab
states: [x1, x2]
inputs: [u1, u2]
f: [-x1 + 0.5*x1**3, -x2]
g: [[1, 0], [0, 1]]
equilibrium: {x: [0, 0]}
domain: {x1: [-0.5, 0.5], x2: [-.inf, .inf]}
certificate: {method: box, rho: 0.1, metric: constant}
""")
    M = np.array([[1.0, 0.2], [0.2, 0.5]])
    loop = linear_closed_loop(spec, np.zeros((2, 2)), M, 0.1)
    rep = region_search(loop, loop.plant.domain, 1e-9, 10_000, 20)
    assert rep.verdict == CERTIFIED, rep.reason
    roa = region_of_attraction(loop, loop.plant.domain, loop.plant.x_star, loop.residual())
    level = roa["ellipsoid"]["level"]
    assert math.isfinite(level) and level <= 0.25 / np.linalg.inv(M)[0, 0] * (1 + 1e-12)
    assert not bool(in_region(roa, torch.tensor([[2.0, 0.0]], dtype=D))[0])
    L = np.linalg.cholesky(np.linalg.inv(M))
    z = np.random.default_rng(0).normal(size=(2000, 2))
    x = (z / np.linalg.norm(z, axis=1, keepdims=True) * math.sqrt(level)) @ L.T
    assert float(np.abs(x[:, 0]).max()) <= 0.5


def test_cut_points_stay_finite_and_inside_near_the_largest_double():
    big = torch.finfo(D).max
    lo = torch.tensor([1e308, -INF, big / 2, -big], dtype=D)
    hi = torch.tensor([INF, -1e308, big, big], dtype=D)
    s = split_points(lo, hi)
    assert bool(torch.isfinite(s).all() & (lo <= s).all() & (s <= hi).all()) and bool((s > lo)[:3].all())


def test_a_failing_half_line_far_out_ends_the_search_with_the_reason():
    from ccmcert.claims.globality import unbounded_failure
    from ccmcert.train.train import build_loop

    loop, _ = build_loop(_sin_system(0.1))
    boxes = torch.tensor([[[-INF, -2e9], [3e9, INF]], [[0.0, 1.0], [0.0, 1.0]]], dtype=D)
    why = unbounded_failure(loop, boxes, torch.tensor([3.0, 5.0], dtype=D))
    assert why is not None and "beyond 1e+09" in why.reason and "3" in why.reason
    assert unbounded_failure(loop, boxes[:1] * torch.tensor([1e-3], dtype=D), torch.tensor([3.0], dtype=D)) is None


def test_the_falsifier_samples_unbounded_sides_far_out():
    from ccmcert.claims.falsify import sample_domain

    dom = torch.tensor([[-INF, INF], [0.0, INF], [-1.0, 1.0]], dtype=D)
    x = sample_domain(dom, torch.zeros(3, dtype=D), 20000, torch.Generator().manual_seed(0))
    assert float(x[:, 0].abs().max()) > 1e10 and float(x[:, 1].max()) > 1e10 and float(x[:, 1].min()) >= 0.0
    assert float(x[:, 2].abs().max()) <= 1.0 and float((x[:, 0] < 0).double().mean()) == pytest.approx(0.5, abs=0.02)


def test_input_limits_on_a_slab_keep_the_ellipsoid_in_the_slab_and_u_in_u():
    from ccmcert.region.region import region_of_attraction

    spec = loads_system("""
name: limited_slab
states: [x1, x2]
inputs: [u]
f: [x2, -sin(x1) - x2]
g: [[0], [1]]
equilibrium: {x: [0, 0]}
domain: {x1: [-1, 1], x2: [-.inf, .inf]}
input_bounds: {u: [-2, 2]}
certificate: {method: box, rho: 0.1, metric: constant}
""")
    K, M = np.array([[1.0, 1.0]]), np.array([[2.0, 0.5], [0.5, 1.0]])
    loop = linear_closed_loop(spec, K, M, 0.1)
    roa = region_of_attraction(loop, loop.plant.domain, loop.plant.x_star, 0.0)
    level = roa["ellipsoid"]["level"]
    in_slab = 1.0 / np.linalg.inv(M)[0, 0]
    assert level <= in_slab * (1 + 1e-12) and level <= 4.0 / float((K @ np.linalg.inv(M) @ K.T)[0, 0]) * (1 + 1e-12)
    assert level >= 0.99 * min(in_slab, 4.0 / float((K @ np.linalg.inv(M) @ K.T)[0, 0]))


def test_the_lmi_designs_for_r2_from_the_vertices_of_a_bounded_jacobian():
    """On R^2 the pendulum's df/dx still has a finite enclosure (cos theta in [-1, 1]): its vertices
    hold df/dx over all of X, so auto's LMI designs a linear controller that contracts globally,
    here at rho = 0.1, where the LQR part (designed for the rate) does not certify R^2."""
    from ccmcert.design import synthesis as sy
    from ccmcert.design.prestabilize import candidates
    import yaml

    data = yaml.safe_load((ROOT / "systems" / "pendulum_global.yaml").read_text())
    data["controller"]["prestabilize"] = "auto"
    data["certificate"]["rho"] = 0.1
    spec = loads_system(yaml.safe_dump(data))
    samples = sy.jacobian_samples(spec, 5)
    assert samples.covers and samples.n_vertices == 2
    first = candidates(spec)[0]
    assert first.kind == "lmi", first.message
    loop = linear_closed_loop(spec, first.K.numpy(), first.M0.numpy(), 0.1)
    rep = region_search(loop, loop.plant.domain, spec.certificate.delta, 20_000, 30)
    assert rep.verdict == CERTIFIED, rep.reason


def test_on_an_unbounded_domain_the_loss_holds_the_global_enclosure_and_it_pulls_the_weights():
    """The learner's interval term includes X itself on an unbounded domain (and not on a bounded
    one), and its gradient moves the network where that bound is positive."""
    from ccmcert.train.train import box_loss, build_loop, interval_boxes

    gen = torch.Generator().manual_seed(0)
    loop, _ = build_loop(_sin_system(0.5))
    none = torch.zeros(0, 2, 2, dtype=D)
    hb = interval_boxes(loop.plant, none, gen)
    assert hb is not None and torch.equal(hb[-1], loop.plant.domain)
    bounded = linear_closed_loop(loads_system(__import__("problems").linear_yaml(np.eye(2), np.eye(2))),
                                 np.eye(2), np.eye(2), 0.1)
    assert interval_boxes(bounded.plant, none, gen) is None
    with torch.no_grad():
        loop.controller.W_o.normal_(0.0, 2.0, generator=gen)
    with torch.no_grad():
        ub = float(q_upper_bound(loop, Interval(hb[:, :, 0], hb[:, :, 1]))[0])
    assert ub > 0  # a large network part breaks the global condition
    loss, stats = box_loss(loop, torch.zeros(1, 2, dtype=D), 0.01, hb)
    loss.backward()
    assert stats["open_bound_max"] > 0 and float(loop.controller.W_o.grad.abs().max()) > 0


def test_a_half_line_far_from_zero_along_a_side_the_bound_ignores_still_certifies():
    """Regression (a review's reproducer): the far-tail stop once fired at the root for
    x1 in [2e9, inf), although Q does not depend on x1 and cuts of x2 certify."""
    spec = loads_system("""
name: far
states: [x1, x2]
inputs: [u]
f: [-(x1 - 3.0e9), -x2 - 0.6*x2*sin(x2)]
g: [[0], [1]]
equilibrium: {x: [3.0e9, 0]}
domain: {x1: [2.0e9, .inf], x2: [-1, 1]}
certificate: {method: box, rho: 0.05, metric: constant}
""")
    loop = linear_closed_loop(spec, np.zeros((1, 2)), np.eye(2), 0.05)
    rep = region_search(loop, loop.plant.domain, 1e-6, 20_000, 40)
    assert rep.verdict == CERTIFIED, rep.reason
