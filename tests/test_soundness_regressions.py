"""Regressions of issue 10's independent attack, and families of cancellation-heavy systems
whose exact answers are computed in rational arithmetic.

1. A false CERTIFIED by Theorem 2: c2 by the grid came from float products M df/dx whose terms
   cancel (skew couplings near 2^53..2^60); every method must agree with the exact answer.
2. Stability claimed for a point that is not an equilibrium: the residual is bounded soundly.
3. train and verify disagreeing: one verdict path.
4. Huge exponents crashing the parser's consumers, and a grid that ignored its budget.
"""

from __future__ import annotations

import json
import math
import time
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from ccmcert.claims.bounds import lambda_max_lower, q_enclosure_at
from ccmcert.model.loop import ClosedLoop
from ccmcert.claims.falsify import falsify
from ccmcert.claims.report import CERTIFIED, FALSIFIED
from ccmcert.claims.required import region_search
from ccmcert.claims.theorem2 import theorem2
from ccmcert.cli.cli import app
from ccmcert.errors import SpecError
from ccmcert.claims.gridbound import grid_bound
from ccmcert.arith.interval import Interval
from ccmcert.model.metric_constant import ConstantMetric
from ccmcert.model.metric_identity import IdentityMetric
from ccmcert.model.nets import Controller
from ccmcert.model.spec import loads_system

ROOT = Path(__file__).resolve().parents[1]
F64 = torch.float64
runner = CliRunner()

SKEW3 = """name: skew3
states: [x1, x2]
inputs: [u1, u2]
f:
  - -3*x1 + 71881250795641936*x2
  - -71881250795641928*x1 - 3*x2
g: [[1, 0], [0, 1]]
equilibrium: {x: [0, 0]}
domain: {x1: [-1, 1], x2: [-1, 1]}
certificate: {method: thm2, rho: 0.1}
"""


# ------------------------------------------------------------ exact arithmetic


def fr(M) -> list[list[Fraction]]:
    """A float matrix as exact rationals (every float64 is one)."""
    return [[Fraction(float(v)) for v in row] for row in np.asarray(M, dtype=float).tolist()]


def mat_mul(A, B):
    return [[sum((A[i][k] * B[k][j] for k in range(len(B))), Fraction(0)) for j in range(len(B[0]))]
            for i in range(len(A))]


def det(A) -> Fraction:
    n = len(A)
    if n == 1:
        return A[0][0]
    return sum(((-1) ** j * A[0][j] * det([row[:j] + row[j + 1:] for row in A[1:]]) for j in range(n)), Fraction(0))


def lambda_max_above(S, c: Fraction) -> bool:
    """Exactly: lambda_max(S) > c for a symmetric rational matrix S (c I - S not PSD: some
    principal minor of c I - S is negative)."""
    n = len(S)
    T = [[(c if i == j else Fraction(0)) - S[i][j] for j in range(n)] for i in range(n)]
    from itertools import combinations
    return any(det([[T[i][j] for j in idx] for i in idx]) < 0 for k in range(1, n + 1) for idx in combinations(range(n), k))


def exact_q(loop: ClosedLoop, x: torch.Tensor):
    """Q(x) = Sym[M (df/dx + g du/dx)] + 2 rho M for a constant metric and a linear controller
    (W_o = 0, du/dx = -K), in rationals from the float data the verifier uses."""
    dyn, ctrl = loop.plant, loop.controller
    M = fr(loop.metric(x[None])[0].detach())
    A = fr(dyn.jacobian(x[None])[0])
    gK = mat_mul(fr(dyn.g), fr(ctrl.K))
    Acl = [[A[i][j] - gK[i][j] for j in range(len(A))] for i in range(len(A))]
    MA = mat_mul(M, Acl)
    rho = Fraction(loop.rho)
    return [[MA[i][j] + MA[j][i] + 2 * rho * M[i][j] for j in range(len(A))] for i in range(len(A))]


# --------------------------------------------------- cancellation-heavy systems


def skew_system(a: float, d: float, s: float, method: str) -> str:
    """xdot = [[-s, a], [-(a - d), -s]] x + u: Sym[df/dx] = [[-2s, d], [d, -2s]], lambda_max = -2s + |d|,
    while the products with a metric near I cancel terms of size a."""
    return (f"name: skew\nstates: [x1, x2]\ninputs: [u1, u2]\nf:\n  - {-s!r}*x1 + {a!r}*x2\n"
            f"  - {-(a - d)!r}*x1 + {-s!r}*x2\ng: [[1, 0], [0, 1]]\nequilibrium: {{x: [0, 0]}}\n"
            f"domain: {{x1: [-1, 1], x2: [-1, 1]}}\ncertificate: {{method: {method}, rho: 0.1}}\n")


def skew_loop(text: str, k: float, metric: str):
    spec = loads_system(text)
    dyn = spec.plant
    ctrl = Controller(2, 2, (4,), 0.3, dyn.x_star, dyn.u_star, k * torch.eye(2, dtype=F64))
    with torch.no_grad():
        ctrl.W_o.zero_()
    if metric == "identity":
        M = IdentityMetric(2)
    elif metric == "scalar":
        M = ConstantMetric(2, 0.0, 1.01 * torch.eye(2, dtype=F64))
    else:  # off-diagonal entries of round-off size, which multiply the skew terms
        M = ConstantMetric(2, 0.0, torch.tensor([[1.01, 3e-16], [3e-16, 0.99]], dtype=F64))
    return spec, ClosedLoop(dyn, ctrl, M, 0.1)


FAMILY = [(2.0 ** e, d, s) for e in (53, 55, 57, 60) for d, s in ((8, 3), (8, 5), (4, 1), (16, 9))]


@pytest.mark.parametrize("a,d,s", [pytest.param(*c, marks=() if c == (2.0 ** 53, 8, 3) else pytest.mark.slow) for c in FAMILY])
@pytest.mark.parametrize("metric", ["identity", "scalar", "off-diagonal"])
def test_every_method_agrees_with_the_exact_answer_on_skew_systems(a, d, s, metric):
    ulp = math.ulp(a)
    d, s = d * ulp, s * ulp  # representable: a - d is exact
    x0 = torch.zeros(2, dtype=F64)
    for k in (0.0, 0.25 * ulp, 3.0 * ulp):
        spec, loop = skew_loop(skew_system(a, d, s, "box"), k, metric)
        Q = exact_q(loop, x0)
        positive, negative = lambda_max_above(Q, Fraction(0)), not lambda_max_above(Q, Fraction(-1e-6))
        dom = spec.plant.domain
        rep = region_search(loop, dom, 1e-6, 2000, 8)
        assert not (rep.verdict == CERTIFIED and not negative), (rep.reason, Q)
        assert not (rep.verdict == FALSIFIED and not positive), (rep.reason, Q)
        t2 = theorem2(loop, dom)
        assert not (t2.verdict == CERTIFIED and lambda_max_above(Q, Fraction(0))), (t2.reason, Q)
        # c2 >= lambda_max(Sym[M df/dx]) exactly
        rep_c = grid_bound(spec.plant, loop.metric, 0.1, dom, resolution=5)
        S = exact_q(ClosedLoop(spec.plant, _zero(loop.controller), loop.metric, 0.0), x0)
        assert not lambda_max_above(S, Fraction(rep_c.c2)), (rep_c.c2, S)
        if rep_c.c2_grid is not None:
            assert not lambda_max_above(S, Fraction(rep_c.c2_grid))
        f = falsify(loop, dom, spec.plant.x_star, 200, ascent_steps=5)
        assert not (f["counterexample"] and not positive)


def _zero(ctrl: Controller) -> Controller:
    z = Controller(ctrl.n, ctrl.m, ctrl.hidden, ctrl.alpha, ctrl.x_star, ctrl.u_star, torch.zeros_like(ctrl.K))
    with torch.no_grad():
        z.W_o.zero_()
    return z


def test_skew3_grid_c2_is_sound():
    """Defect 1: c2 by the grid was -6.06 for this file (the true value with M = 1.01 I is +2.02)."""
    spec = loads_system(SKEW3)
    metric = ConstantMetric(2, 0.0, 1.01 * torch.eye(2, dtype=F64))
    rep = grid_bound(spec.plant, metric, 0.1)
    loop = ClosedLoop(spec.plant, _zero(Controller(2, 2, (4,), 0.3, spec.plant.x_star, spec.plant.u_star)),
                      metric, 0.0)
    S = exact_q(loop, torch.zeros(2, dtype=F64))
    assert lambda_max_above(S, Fraction(2))  # the exact sup is about 2.02 > 0
    assert not lambda_max_above(S, Fraction(rep.c2))
    assert rep.c2_grid is None or not lambda_max_above(S, Fraction(rep.c2_grid))


def test_skew3_theorem2_is_not_certified():
    """Defect 1: the claim with a gain k < c2 / (2 c) is false; Theorem 2 must not certify it."""
    spec, loop = skew_loop(SKEW3, 0.5, "scalar")
    assert lambda_max_above(exact_q(loop, torch.zeros(2, dtype=F64)), Fraction(0))
    assert theorem2(loop, spec.plant.domain).verdict != CERTIFIED


def test_point_enclosure_of_q_contains_the_exact_value():
    spec, loop = skew_loop(SKEW3, 0.25, "off-diagonal")
    x = torch.tensor([[0.5, 0.5], [-0.3, 0.9]], dtype=F64)
    with torch.no_grad():
        Q = q_enclosure_at(loop, x)
    for b in range(2):
        E = exact_q(loop, x[b])
        for i in range(2):
            for j in range(2):
                assert Fraction(float(Q.lo[b, i, j])) <= E[i][j] <= Fraction(float(Q.hi[b, i, j]))
    low = lambda_max_lower(Q)
    for b in range(2):  # a lower bound: lambda_max(E) >= low
        assert math.isfinite(float(low[b]))
        assert lambda_max_above(exact_q(loop, x[b]), Fraction(float(low[b])) - Fraction(1, 10**12))


# ------------------------------------------------------------ the equilibrium


def test_a_point_that_is_not_an_equilibrium_is_refused():
    """Defect 2: |f(x*) + g u*| = 500 passed the relative test 1e-9 (1 + |f(x*)|)."""
    text = ("name: offset\nstates: [x]\ninputs: [u]\nf: [1e12 + x]\ng: [[1]]\nequilibrium: {x: [0], u: [-1e12 + 500]}\n"
            "domain: {x: [-1, 1]}\n")
    with pytest.raises(SpecError, match=r"equilibrium: .*not an equilibrium.*as large as 500"):
        loads_system(text)
    # without the 500 the float residual is 0, but float64 cannot resolve an equilibrium at 1e12
    with pytest.raises(SpecError, match="cannot resolve an equilibrium"):
        loads_system(text.replace("-1e12 + 500", "-1e12"))


def _cli_pair(tmp_path, text: str, name: str, *extra):
    sysf = tmp_path / f"{name}.yaml"
    sysf.write_text(text)
    out = tmp_path / f"{name}.pt"
    t = runner.invoke(app, ["train", str(sysf), "-o", str(out), "--json", *map(str, extra)])
    assert t.exit_code in (0, 1), t.output[-2000:]
    v = runner.invoke(app, ["verify", str(out), "--json"])
    assert v.exit_code in (0, 1), v.output[-2000:]
    tj = json.loads(t.stdout[t.stdout.index("{"):])
    vj = json.loads(v.stdout[v.stdout.index("{"):])
    return t.exit_code, tj, v.exit_code, vj


ONE_STATE = "name: {name}\nstates: [x]\ninputs: [u]\nf: [{f}]\ng: [[1]]\nequilibrium: {{x: [0]}}\n" \
            "domain: {{x: [-1, 1]}}\n{extra}train: {{rounds: 3, steps: 40, batch: 256, falsify: 500}}\n"
TWO_STATE_UNCONTROLLABLE = ("name: drift\nstates: [x1, x2]\ninputs: [u]\nf: [0.5*x1, x1 - x2]\ng: [[0], [1]]\n"
                            "equilibrium: {x: [0, 0]}\ndomain: {x1: [-1, 1], x2: [-1, 1]}\n"
                            "train: {rounds: 2, steps: 20, batch: 256, falsify: 500}\n")


@pytest.mark.parametrize("name,text,expected", [
    ("anchored", ONE_STATE.format(name="anchored", f="x", extra=""), "CERTIFIED"),
    ("noanchor", ONE_STATE.format(name="noanchor", f="x", extra="controller: {anchor: false, prestabilize: lqr}\n")
     .replace("falsify: 500}", "falsify: 500, linear_first: false}"), "UNKNOWN"),  # the trained network moves x*
    ("noanchor_linear", ONE_STATE.format(name="noanchor_linear", f="x", extra="controller: {anchor: false}\n"),
     "CERTIFIED"),  # the linear part alone holds x* exactly (u* = 0)
    ("drift", TWO_STATE_UNCONTROLLABLE, "FALSIFIED"),  # an uncontrollable growing mode: Q_11 > 0 everywhere
    ("budget", (ROOT / "systems/pendulum.yaml").read_text().replace("metric: constant}", "metric: constant, max_boxes: 5}")
     .replace("theta: [pi/4 - 1.5, pi/4 + 1.5]", "theta: [pi/4 - pi, pi/4 + pi]").replace("omega: [-4, 4]", "omega: [-32, 32]")
     + "train: {rounds: 1, steps: 5, batch: 256, falsify: 500, linear_first: false}\n", "UNKNOWN"),  # out of boxes
])
def test_train_and_verify_agree(tmp_path, name, text, expected):
    """Defect 3: train printed CERTIFIED for anchor: false while verify said UNKNOWN."""
    t_code, tj, v_code, vj = _cli_pair(tmp_path, text, name)
    assert tj["verdict"] == vj["verdict"] == expected, (tj["report"]["reason"], vj["report"]["reason"])
    assert t_code == v_code == (0 if expected == "CERTIFIED" else 1)


FAST_SHIPPED = {"pendulum", "pendulum_global", "vanderpol"}  # the others train for 5-45 s each: slow


@pytest.mark.parametrize("path", [pytest.param(p, marks=() if p.stem in FAST_SHIPPED else pytest.mark.slow)
                                  for p in sorted((ROOT / "systems").glob("*.yaml"))], ids=lambda p: p.stem)
def test_train_and_verify_agree_on_every_shipped_system(tmp_path, path):
    # a 4 s budget (was 10): what is compared is train's verdict with verify's, whatever it is; at 4 s the
    # shipped systems still end both CERTIFIED (most) and FALSIFIED (two_link_arm, manchester3d here)
    t_code, tj, v_code, vj = _cli_pair(tmp_path, path.read_text(), path.stem, "--time-limit", 4)
    assert tj["verdict"] == vj["verdict"], (tj["report"]["reason"], vj["report"]["reason"])
    assert t_code == v_code


# ----------------------------------------------------- numbers out of range


@pytest.mark.parametrize("expr,match", [
    ("x1**(2**70)", "exponent .* is out of range"),
    ("x1**1e20", "exponent .* is out of range"),
    ("(x1+2)**(-1e20)", "exponent .* is out of range"),
    ("exp(1000)*x1", "evaluates to inf"),
    ("10**400 + x1", "evaluates to inf"),
])
def test_numbers_out_of_range_are_refused_with_the_entry(tmp_path, expr, match):
    """Defect 4: these gave an OverflowError traceback from interval.powi (exit 1)."""
    text = (f"name: t\nstates: [x1]\ninputs: [u]\nf: [\"{expr}\"]\ng: [[1]]\nequilibrium: {{x: [0]}}\n"
            "domain: {x1: [-1, 1]}\n")
    with pytest.raises(SpecError, match=r"f\[0\]: .*" + match):
        loads_system(text)
    p = tmp_path / "t.yaml"
    p.write_text(text)
    r = runner.invoke(app, ["train", str(p), "-o", str(tmp_path / "t.pt")])
    assert r.exit_code == 2 and "f[0]" in r.output


def _chain(n: int) -> str:
    """n states, fully actuated, df/dx depends on every state (sin couplings)."""
    states = [f"x{i}" for i in range(n)]
    f = [f"-x{i} + 0.1*sin(x{(i + 1) % n})" for i in range(n)]
    g = [[1.0 if i == j else 0.0 for j in range(n)] for i in range(n)]
    dom = ", ".join(f"x{i}: [-1, 1]" for i in range(n))
    return (f"name: chain{n}\nstates: [{', '.join(states)}]\ninputs: [{', '.join(f'u{i}' for i in range(n))}]\n"
            f"f: [{', '.join(f)}]\ng: {g}\nequilibrium: {{x: {[0] * n}}}\ndomain: {{{dom}}}\n"
            "controller: {hidden: [8], scale: 0.01}\ntrain: {rounds: 1, steps: 5, batch: 128, falsify: 200}\n")


@pytest.mark.parametrize("n", [pytest.param(16, marks=pytest.mark.slow), pytest.param(24, marks=pytest.mark.slow)])
def test_grid_respects_its_budget_for_any_dimension(n):
    spec = loads_system(_chain(n))
    t0 = time.time()
    rep = grid_bound(spec.plant, IdentityMetric(n), 0.1, max_points=5000)
    assert math.prod(rep.grid_shape) <= 5000
    assert time.time() - t0 < 30
    x = spec.plant.domain[:, 0] + torch.rand(2000, n, dtype=F64) * 2.0
    S = spec.plant.jacobian(x)
    lam = torch.linalg.eigvalsh(S + S.transpose(1, 2))[:, -1]
    assert float(lam.max()) <= rep.c2


@pytest.mark.slow
def test_train_and_verify_of_a_24_state_system_finish_in_seconds(tmp_path):
    t0 = time.time()
    t_code, tj, v_code, vj = _cli_pair(tmp_path, _chain(24), "chain24")
    assert tj["verdict"] == vj["verdict"] == "CERTIFIED"
    assert time.time() - t0 < 60  # 2^24 grid points took hours before


# ------------------------------------------ the independent review's findings


@pytest.mark.parametrize("expr,params", [
    ("-x1 + 1e100*(1e308*(1e-200*(1e-200*x1)))", ""),   # folds to -x1: the file's f is (1e8 - 1) x1
    ("-x1 + 2*(b*(b*(a*(a*x1))))", "parameters: {a: 1e-160, b: 1e160}\n"),  # the 2 becomes 1.99998
    ("1e-300*((-1e308)*x1*10)", ""),                     # a folded constant overflows
])
def test_constants_that_casadi_folds_out_of_range_are_refused(expr, params):
    """Review finding 1: CasADi rewrote c1*(c2*x) as fl(c1 c2)*x, and the certified f was not the file's."""
    text = (f"name: t\nstates: [x1]\ninputs: [u]\n{params}f: [\"{expr}\"]\ng: [[1]]\nequilibrium: {{x: [0]}}\n"
            "domain: {x1: [-1, 1]}\n")
    with pytest.raises(SpecError, match=r"f\[0\]: .*loses its value when CasADi folds its constants"):
        loads_system(text)


def test_folding_that_keeps_the_value_is_accepted():
    spec = loads_system("name: t\nstates: [x1]\ninputs: [u]\nf: [\"-x1 + 0.1*(0.3*x1) - 0.03*x1\"]\ng: [[1]]\n"
                        "equilibrium: {x: [0]}\ndomain: {x1: [-1, 1]}\n")
    assert spec.n == 1


def test_rayleigh_lower_bound_survives_underflow():
    """Review finding 3: with v_2 ~ 1e-170, v_2^2 underflowed and the bound came out positive
    (5e-41) for a matrix whose lambda_max is -5e-41."""
    Q = torch.tensor([[[-1e300, 1e130], [1e130, -1.5e-40]]], dtype=F64)
    low = float(lambda_max_lower(Interval(Q, Q))[0])
    E = [[Fraction(float(v)) for v in row] for row in Q[0].tolist()]
    assert not lambda_max_above(E, Fraction(0))  # exactly negative definite
    assert low <= 0 and lambda_max_above(E, Fraction(low) - Fraction(1, 10**300))
