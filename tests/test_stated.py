"""Every number a system file states is read at its exact value and rounded the way that keeps the
claim sound, or refused (ccmcert.system.stated, issue 26).

The schema test is generated from the files themselves: every leaf of a complete system file and
of every shipped one is replaced, in turn, by an expression that float64 folds to another value
((2**53 + 1) - 2**53 - 1 + v is v exactly, v - 1 folded). The file must then be refused, or read
to the very same system; a field added to the schema later is covered by the same walk. The
regression tests are the audit's reproducers: a false tube, a false domain and a false x*.
"""

from __future__ import annotations

import dataclasses
import math
import re
from fractions import Fraction
from pathlib import Path

import casadi as ca
import mpmath
import numpy as np
import pytest
import torch
import yaml
from hypothesis import given, settings, strategies as st

from ccmcert.errors import SpecError
from ccmcert.arith.interval import Interval
from ccmcert.model.spec import loads_system
from ccmcert.system.stated import Toward, load_yaml, rounded
from ccmcert.region.tube import disturbance_gain

ROOT = Path(__file__).resolve().parents[1]
CANCEL = "(2**53 + 1) - 2**53"  # exactly 1; 0 in float64

COMPLETE = """
name: complete
description: every section of the schema, with every kind of number
states: [x1, x2]
inputs: [u]
parameters:
  a: 0.3
  b: a/3 + 0.1
  k: [0.9, 1.1]
  kk: {range: [0.5, 1.5], nominal: 0.75}
f:
  - x2
  - -a*(x1 - 0.25) - k*x2 + 0.5 + b*x2**2
g:
  - [0]
  - [kk]
equilibrium:
  x: [0.25, 0]
  u: [-0.6666666666666666]
domain:
  x1: [-0.75, 1.25]
  x2: [-2, 2.5]
input_bounds:
  u: [-3, 2.5]
disturbance:
  matrix: [[0.1], [1]]
  bound: 0.3
certificate: {method: box, rho: 0.3, metric: constant, eps: 0.01, delta: 1.0e-6, max_boxes: 1000, max_depth: 20}
controller: {hidden: [8], alpha: 0.3, prestabilize: lqr, scale: 1.0, lqr: {Q: [1, 2], R: [0.5]}}
train: {rounds: 2, steps: 10, lr: 0.003, batch: 64, margin: 0.05, nu: 1.0, time_limit: 10, falsify: 100,
        checkpoint_every: 5, region_rounds: 0}
"""
FREE_TEXT = ("name", "description")                     # leaves that are not read as numbers
READ = ("parameters", "domain", "equilibrium", "input_bounds", "disturbance")  # numbers that must be read, not refused


# ----------------------------------------------------------------- the walk


def leaves(data, path=()):
    """(path, value) of every leaf of a YAML document."""
    if isinstance(data, dict):
        for k, v in data.items():
            yield from leaves(v, path + (k,))
    elif isinstance(data, list):
        for i, v in enumerate(data):
            yield from leaves(v, path + (i,))
    else:
        yield path, data


def replaced(data, path, value):
    if not path:
        return value
    out = dict(data) if isinstance(data, dict) else list(data)
    out[path[0]] = replaced(data[path[0]], path[1:], value)
    return out


def cancelling(v) -> str:
    """An expression whose exact value is v's and whose float64 folding is v - 1."""
    text = repr(v) if isinstance(v, float) else str(v)
    return f"{CANCEL} - 1 + ({text})"


def fingerprint(spec) -> dict:
    """Everything a SystemSpec says, as plain comparable data (every field, so that a new one counts)."""
    def plain(v):
        if isinstance(v, (ca.SX, ca.DM)):
            return str(v)
        if isinstance(v, np.ndarray):
            return v.tolist()
        if dataclasses.is_dataclass(v):
            return plain(dataclasses.asdict(v))
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        return v
    return {f.name: plain(getattr(spec, f.name)) for f in dataclasses.fields(spec) if f.name not in ("source", "path")}


def check_every_leaf(text: str, where: str) -> int:
    """Each leaf made a cancelling expression: refused, or the same system. Returns the leaves tried."""
    data = yaml.safe_load(text)
    base_text = yaml.safe_dump(data, sort_keys=False)
    base = fingerprint(loads_system(base_text, where))
    tried = 0
    for path, v in leaves(data):
        if path[0] in FREE_TEXT or (isinstance(v, float) and not math.isfinite(v)):
            continue
        tried += 1
        mutated = yaml.safe_dump(replaced(data, path, cancelling(v)), sort_keys=False)
        try:
            spec = loads_system(mutated, where)
        except SpecError:
            assert path[0] not in READ, \
                f"{where}: {path} = {v!r} written as {cancelling(v)} was refused, not read exactly"
            continue
        assert fingerprint(spec) == base, f"{where}: {path} = {v!r} written as {cancelling(v)} changed the system"
    return tried


def test_every_leaf_of_a_complete_file_is_read_exactly_or_refused():
    assert check_every_leaf(COMPLETE, "complete.yaml") >= 45


@pytest.mark.slow
@pytest.mark.parametrize("path", sorted((ROOT / "systems").glob("*.yaml")), ids=lambda p: p.stem)
def test_every_leaf_of_every_shipped_file_is_read_exactly_or_refused(path):
    assert check_every_leaf(path.read_text(), path.name) > 10


@pytest.mark.parametrize("v", [0.3, -2, 1e-6, 7])
def test_a_folded_reading_would_be_caught(v):
    # the walk's premise: the parser's CasADi expression folds the cancelling form to v - 1,
    # and its exact value is v as written
    from ccmcert.system.exact import exact_value
    from ccmcert.system.expressions import parse_expr

    text = cancelling(v)
    assert float(ca.evalf(parse_expr(text, {}, "x.yaml", "k"))) == v - 1
    assert exact_value(text, {}, "x.yaml", "k") == Fraction(repr(v) if isinstance(v, float) else v)


# ----------------------------------------------------------------- the reproducers


PENDULUM = (ROOT / "systems" / "pendulum.yaml").read_text()


def test_the_tube_reproducer_reads_the_disturbance_matrix_exactly():
    spec = loads_system(PENDULUM + f"disturbance: {{matrix: [[0], ['{CANCEL}']], bound: 0.3}}\n", "tube.yaml")
    lo, hi = spec.disturbance["enclosure"]
    assert lo.tolist() == hi.tolist() == [[0.0], [1.0]] and spec.disturbance["matrix"].tolist() == [[0.0], [1.0]]
    M = torch.tensor([[2.0, 0.3], [0.3, 0.5]], dtype=torch.float64)
    gain = disturbance_gain(M, Interval(torch.tensor(lo), torch.tensor(hi)))
    assert math.sqrt(0.5) <= gain <= math.sqrt(0.5) * (1 + 1e-12)


def test_an_inexact_disturbance_matrix_is_enclosed_and_its_gain_covers_the_exact_one():
    spec = loads_system(PENDULUM + "disturbance: {matrix: [[0.1], ['1/3']], bound: 0.3}\n", "tube.yaml")
    lo, hi = spec.disturbance["enclosure"]
    for (i, j), exact in (((0, 0), Fraction(1, 10)), ((1, 0), Fraction(1, 3))):
        assert Fraction(lo[i, j]) < exact < Fraction(hi[i, j])
        assert math.nextafter(lo[i, j], math.inf) == hi[i, j]  # the tightest enclosure
    M = torch.eye(2, dtype=torch.float64)
    with mpmath.workdps(50):
        exact_gain = mpmath.sqrt(mpmath.mpf(1) / 100 + mpmath.mpf(1) / 9)
    assert disturbance_gain(M, Interval(torch.tensor(lo), torch.tensor(hi))) >= exact_gain


# the audit's domain: x1 reaches 1.1 exactly, 0.1 folded; x1 is unactuated and no controller
# contracts for x1 > 0.225
UNACTUATED = f"""
name: unactuated
states: [x1, x2]
inputs: [u]
f: [-x1 + 2*x1**2, x1]
g: [[0], [1]]
equilibrium: {{x: [0, 0]}}
domain: {{x1: [-0.1, '{CANCEL} + 0.1'], x2: [-1, 1]}}
certificate: {{rho: 0.1}}
"""


def test_the_domain_reproducer_covers_the_files_x():
    spec = loads_system(UNACTUATED, "domain.yaml")
    hi = spec.domain[0, 1]
    assert Fraction(hi) >= Fraction(11, 10) > Fraction(math.nextafter(hi, -math.inf))  # outward, by one float
    lo = spec.domain[0, 0]
    assert Fraction(lo) <= Fraction(-1, 10) < Fraction(math.nextafter(lo, math.inf))


def test_the_equilibrium_reproducer_and_the_enclosure_of_an_inexact_x_star():
    text = f"""
name: shifted
states: [x1, x2]
inputs: [u]
f: [x2, -(x1 - 1) - x2]
g: [[0], [1]]
equilibrium: {{x: ['{CANCEL}', 0]}}
domain: {{x1: [0, 2], x2: [-1, 1]}}
"""
    spec = loads_system(text, "eq.yaml")
    assert spec.x_star.tolist() == [1.0, 0.0] and spec.x_star_box.tolist() == [[1.0, 1.0], [0.0, 0.0]]
    # x* = 0.1, which no float is: the nearest float, and the enclosure the residual is taken over
    spec = loads_system(text.replace(f"'{CANCEL}'", "0.1").replace("(x1 - 1)", "(x1 - 0.1)"), "eq.yaml")
    lo, hi = spec.x_star_box[0]
    assert spec.x_star[0] == 0.1 and Fraction(lo) < Fraction(1, 10) < Fraction(hi)
    assert spec.plant.x_star_box[0].tolist() == [lo, hi]


def test_a_cancelling_equilibrium_that_is_not_one_is_refused():
    text = f"""
name: shifted
states: [x1, x2]
inputs: [u]
f: [x1 + 1, -x2]
g: [[0], [1]]
equilibrium: {{x: ['{CANCEL} - 1', 0]}}
domain: {{x1: [-1, 2], x2: [-1, 1]}}
"""
    with pytest.raises(SpecError, match="equilibrium"):  # exactly 0, where x1 + 1 is not zero (folded: -1, where it is)
        loads_system(text, "eq.yaml")


def test_input_bounds_and_the_disturbance_bound_round_the_safe_way():
    spec = loads_system(PENDULUM + "input_bounds: {tau: ['-1/3', 1.3]}\ndisturbance: {matrix: [[0], [1]], bound: 0.3}\n",
                        "b.yaml")
    lo, hi = spec.input_bounds[0]
    assert Fraction(lo) > Fraction(-1, 3) and Fraction(hi) < Fraction(13, 10) < Fraction(1.3)  # inward
    assert Fraction(spec.disturbance["bound"]) >= Fraction(3, 10)              # upward
    assert Fraction(spec.certificate.rho) >= Fraction(1, 2)


def test_rho_is_rounded_up_from_its_decimal():
    spec = loads_system(PENDULUM.replace("rho: 0.5", "rho: 0.3"), "rho.yaml")
    assert Fraction(spec.certificate.rho) >= Fraction(3, 10) and spec.certificate.rho == math.nextafter(0.3, 1)


def _domain_hi(expr: str) -> float:
    return loads_system(PENDULUM.replace("omega: [-4, 4]", f"omega: [-4, '{expr}']"), "x.yaml").domain[1, 1]


def test_a_small_term_is_not_lost_and_a_huge_argument_is_reduced_exactly():
    # a point evaluation at 60 and at 240 digits agrees on 0 and on -0.159 here: both wrong
    with mpmath.workdps(1500):
        want_sin = mpmath.sin(mpmath.mpf(2) ** 1000 + 1)
        want_exp = (mpmath.exp(mpmath.mpf(10) ** -300) - 1) * mpmath.mpf(10) ** 300 + 1
    for expr, want in (("sin(2**1000 + 1)", want_sin), ("(exp(10**-300) - 1)*10**300 + 1", want_exp)):
        hi = _domain_hi(expr)
        with mpmath.workdps(1500):
            assert mpmath.mpf(hi) >= want and mpmath.mpf(math.nextafter(hi, -math.inf)) < want, (expr, hi)


def test_integers_are_read_exactly_and_nested_powers_are_enclosed():
    N = 2**53 + 1
    spec = loads_system(PENDULUM.replace("omega: [-4, 4]", f"omega: [-{N}, {N}]")
                        + f"disturbance: {{matrix: [[0], [{N}]], bound: {N}}}\n", "n.yaml")
    assert Fraction(spec.domain[1, 1]) >= N and Fraction(spec.domain[1, 0]) <= -N
    lo, hi = spec.disturbance["enclosure"]
    assert Fraction(lo[1, 0]) <= N <= Fraction(hi[1, 0]) and Fraction(spec.disturbance["bound"]) >= N
    hi = _domain_hi("((((1.0000001)**64)**64)**64)**64")  # 1.0000001^(2^24): an exact power of 10^8 digits
    with mpmath.workdps(60):
        want = mpmath.mpf("1.0000001") ** (2**24)
        assert mpmath.mpf(hi) >= want and mpmath.mpf(math.nextafter(hi, -math.inf)) < want


def test_rho_spelled_the_yaml_1_1_way_and_a_command_line_override_are_read_from_their_decimals(tmp_path):
    from ccmcert.cli.cli import _load_spec

    for spelled in ("3e-1", "30e-2", "0.3"):
        spec = loads_system(PENDULUM.replace("rho: 0.5", f"rho: {spelled}"), "rho.yaml")
        assert spec.certificate.rho == math.nextafter(0.3, 1), spelled
    system = tmp_path / "s.yaml"
    system.write_text(PENDULUM.replace("omega: [-4, 4]", "omega: [-4, 0.1000000000000000056]"))
    spec = _load_spec(system, None, "3e-1")
    assert spec.certificate.rho == math.nextafter(0.3, 1)
    assert Fraction(spec.domain[1, 1]) >= Fraction("0.1000000000000000056")  # the override folded nothing


@pytest.mark.parametrize("text, where", [
    ("omega: [!!float '+-4', 4]", None),               # PyYAML's -4, and the exact value's
    ("omega: [!!float 'abc', 4]", "(yaml)"),
    ("omega: [-4, 4]\ndisturbance: {matrix: [[0], [1]], bound: '-1e-400'}", "disturbance.bound"),
])
def test_odd_numbers_are_read_as_pyyaml_reads_them_or_refused(text, where):
    full = PENDULUM.replace("omega: [-4, 4]", text)
    if where is None:
        assert loads_system(full, "o.yaml").domain[1, 0] == -4.0
    else:
        with pytest.raises(SpecError, match=re.escape(where)):
            loads_system(full, "o.yaml")


def test_a_value_no_precision_resolves_is_refused_with_the_file_and_key():
    # tan at the real pi/2 has no value (float64 folds it to 1.6e16)
    text = PENDULUM.replace("omega: [-4, 4]", "omega: [-4, 'tan(pi/2)']")
    with pytest.raises(SpecError, match=r"x\.yaml: domain\.omega: 'tan\(pi/2\)' has no real value"):
        loads_system(text, "x.yaml")
    # a cancellation to exactly 0 is pinned, to within the two smallest subnormals about 0
    text = PENDULUM.replace("omega: [-4, 4]", "omega: [-4, 'sqrt(2)**2 - 2']")
    assert 0 < loads_system(text, "x.yaml").domain[1, 1] <= 5e-324


# ----------------------------------------------------------------- the rounding itself


@settings(max_examples=300, deadline=None)
@given(st.fractions(max_denominator=10**30).filter(lambda q: abs(q) < 1e300))
def test_rounded_brackets_every_rational(q):
    down, up, near = rounded(q, Toward.DOWN), rounded(q, Toward.UP), rounded(q, Toward.NEAREST)
    assert Fraction(down) <= q <= Fraction(up)
    assert down == up or math.nextafter(down, math.inf) == up
    assert near in (down, up)


FUNCTIONS = ["sin", "cos", "tan", "atan", "tanh", "sinh", "cosh", "exp", "log", "sqrt", "asin", "acos"]


@settings(max_examples=120, deadline=None)
@given(st.one_of(st.floats(min_value=1e-6, max_value=1e6).map(repr),
                 st.tuples(st.integers(1, 2**20), st.integers(0, 140)).map(lambda t: f"{t[0]}/2**{t[1]}")),
       st.sampled_from(FUNCTIONS), st.booleans())
def test_every_function_is_enclosed_at_exact_and_at_dyadic_arguments(arg, fn, cancel):
    """mpmath.iv's exp and log miss the true value at dyadic arguments (cosh(2**-120) as [1, 1]);
    ccmcert.system.exact evaluates the functions itself. With `cancel`, f(x) - f(x_float) exposes a miss
    of the size of the function's own error."""
    from ccmcert.system.exact import endpoints, exact_value

    with mpmath.workdps(3000):
        x = _mp_eval(arg)
        if fn == "tan" and abs(mpmath.cos(x)) < mpmath.mpf(10) ** -30:
            return
        if fn in ("asin", "acos") and abs(x) > 1:  # no real value: refused
            with pytest.raises(SpecError):
                exact_value(f"{fn}({arg})", {}, "t.yaml", "k")
            return
        want = getattr(mpmath, fn)(x)
        text = f"{fn}({arg})"
        if cancel and abs(want) < 1e300:  # the literal is the decimal repr(float(want)), exactly
            near = repr(float(want))
            text, want = f"({text} - {near}) * 2**60", (want - _mp_eval(near)) * 2**60
        try:
            v = exact_value(text, {}, "t.yaml", "k")
        except SpecError:
            return  # refused: never a wrong value
        lo, hi = (v, v) if isinstance(v, Fraction) else endpoints(v)
        assert mpmath.mpf(lo.numerator) / lo.denominator <= want <= mpmath.mpf(hi.numerator) / hi.denominator, text
        assert mpmath.mpf(rounded(v, Toward.DOWN)) <= want <= mpmath.mpf(rounded(v, Toward.UP))


@settings(max_examples=120, deadline=None)
@given(st.one_of(st.floats(min_value=1e-6, max_value=1e6).map(repr),
                 st.tuples(st.integers(1, 2**20), st.integers(0, 140)).map(lambda t: f"{t[0]}/2**{t[1]}"), st.just("0")),
       st.one_of(st.floats(min_value=1e-6, max_value=1e6).map(repr), st.just("0")),
       st.sampled_from(["", "-"]), st.sampled_from(["", "-"]))
def test_atan2_is_enclosed_on_every_side_of_its_cut(y, x, sy, sx):
    """atan2(y, x) at the corners of its arguments' enclosures off the cut x <= 0, y = 0; pi where
    y is exactly 0 and x < 0; refused at the origin."""
    from ccmcert.system.exact import endpoints, exact_value

    text = f"atan2({sy}{y}, {sx}{x})"
    with mpmath.workdps(3000):
        yv, xv = _mp_eval(f"{sy}{y}"), _mp_eval(f"{sx}{x}")
        if yv == 0 and xv == 0:
            with pytest.raises(SpecError):
                exact_value(text, {}, "t.yaml", "k")
            return
        want = mpmath.atan2(yv, xv)
        v = exact_value(text, {}, "t.yaml", "k")
        lo, hi = (v, v) if isinstance(v, Fraction) else endpoints(v)
        assert mpmath.mpf(lo.numerator) / lo.denominator <= want <= mpmath.mpf(hi.numerator) / hi.denominator, text
        assert mpmath.mpf(rounded(v, Toward.DOWN)) <= want <= mpmath.mpf(rounded(v, Toward.UP))


@pytest.mark.parametrize("text", ["atan2(1 - 1, -2)", "atan2(0, -1)", "acos(-1)", "2 * asin(1)"])
def test_atan2_on_its_cut_and_the_ends_of_asin_and_acos_are_pi(text):
    from ccmcert.system.exact import exact_value

    v = exact_value(text, {}, "t.yaml", "k")
    with mpmath.workdps(100):
        assert rounded(v, Toward.DOWN) <= mpmath.pi <= rounded(v, Toward.UP)
        assert rounded(v, Toward.DOWN) == math.pi and rounded(v, Toward.UP) == math.nextafter(math.pi, math.inf)


@pytest.mark.parametrize("text", ["asin(1 + 2**-60)", "acos(-1 - 1e-300)", "atan2(0, 0)", "atan2(sin(pi), -1)"])
def test_asin_acos_beyond_one_and_atan2_at_the_origin_or_unresolved_cut_are_refused(text):
    from ccmcert.system.exact import exact_value

    with pytest.raises(SpecError, match="no real value"):
        exact_value(text, {}, "t.yaml", "k")


@pytest.mark.parametrize("expr, want", [
    ("(exp(2**-64/2**12) - 1 - 2**-64/2**12 - 2**-64/2**64/2**25) * 2**64*2**64*2**64*2**38", None),
    ("cosh(2**-120)", None), ("sinh(2**-64/2**64)*2**64*2**64", None), ("exp(3/2**33)", None),
    ("log(1 + 3/2**62)", None), ("exp(-1e10)", None), ("-(-2)**65", 2**65), ("tanh(2**-300)*2**300", None),
])
def test_the_reviews_enclosures_hold_the_true_value(expr, want):
    """An independent review's misses of mpmath.iv (exp, log) and its slow path (exp(-1e10))."""
    with mpmath.workdps(3000):
        truth = mpmath.mpf(want) if want is not None else _mp_eval(expr)
        hi = _domain_hi(expr)
        assert mpmath.mpf(hi) >= truth, (expr, hi)
        assert mpmath.mpf(math.nextafter(hi, -math.inf)) < truth or hi == 5e-324, (expr, hi)


def test_a_parameter_enclosed_at_high_precision_enters_a_function_unrounded():
    """A parameter resolved at 300 or 1500 digits keeps end points of more bits than a later
    60-digit evaluation: they enter exp exactly (a third review: rounded to nearest, exp of them
    enclosed a positive value in [-1, 0])."""
    text = PENDULUM.replace("parameters: {grav: 9.81, m: 0.15, l: 0.5, c: 0.1}",
                            "parameters: {grav: 9.81, m: 0.15, l: 0.5, c: 0.1, p: '-1e40 - 1/3 + 1e100*sin(pi)', "
                            "q: '-1e40 - 1/3 - log(2) - 1e-100 + 1e100*sin(pi)'}")
    text = text.replace("omega: [-4, 4]", "omega: [-4, 'exp(p)*exp(-1/3) - 2*exp(q)*exp(-1/3)']")
    assert loads_system(text, "p.yaml").domain[1, 1] > 0  # e^(p - 1/3) (1 - e^(-1e-100)) > 0


def _mp_eval(expr: str):
    """The expression at mpmath's working precision, its integers exact (the test's reference)."""
    import ast as _ast

    def ev(node):
        if isinstance(node, _ast.Expression):
            return ev(node.body)
        if isinstance(node, _ast.Constant):
            q = Fraction(str(node.value)) if isinstance(node.value, float) else Fraction(node.value)
            return mpmath.mpf(q.numerator) / q.denominator
        if isinstance(node, _ast.UnaryOp):
            return -ev(node.operand)
        if isinstance(node, _ast.Call):
            return getattr(mpmath, node.func.id)(*[ev(a) for a in node.args])
        a, b = ev(node.left), ev(node.right)
        ops = {_ast.Add: lambda: a + b, _ast.Sub: lambda: a - b, _ast.Mult: lambda: a * b, _ast.Div: lambda: a / b,
               _ast.Pow: lambda: a ** b}
        return ops[type(node.op)]()
    return ev(_ast.parse(expr, mode="eval"))



def test_the_loader_keeps_decimals_as_written():
    data = load_yaml("a: [0.1, 1_000.5, -2.5e-3, 190:20:30.15, .inf, 7]")
    assert [getattr(v, "exact", None) for v in data["a"][:4]] == [Fraction(1, 10), Fraction(2001, 2),
                                                                  Fraction(-25, 10000), Fraction(68523015, 100)]
    assert data["a"][0] == 0.1 and math.isinf(data["a"][4]) and data["a"][5] == 7


# ----------------------------------------------------------------- end to end


def _train(tmp_path, text: str) -> tuple[int, dict]:
    import json

    from typer.testing import CliRunner

    from ccmcert.cli.cli import app

    system = tmp_path / "system.yaml"
    system.write_text(text)
    r = CliRunner().invoke(app, ["train", str(system), "-o", str(tmp_path / "c.pt"), "--time-limit", "120", "--json"])
    assert r.exit_code in (0, 1), r.output[-3000:]
    return r.exit_code, json.loads(r.stdout)


@pytest.mark.slow
def test_the_tube_reproducer_certifies_the_true_gain(tmp_path):
    code, data = _train(tmp_path, PENDULUM + f"disturbance: {{matrix: [[0], ['{CANCEL}']], bound: 0.3}}\n")
    assert code == 0 and data["verdict"] == "CERTIFIED"
    roa = data["report"]["roa"]
    M = torch.tensor(roa["ellipsoid"]["M"], dtype=torch.float64)
    assert roa["disturbance"]["gain"] >= math.sqrt(float(M[1, 1])) >= 0.13  # |E w|_M with E = (0, 1): 0.1305, not 1e-150


@pytest.mark.slow
def test_the_domain_reproducer_is_not_certified_where_x_reaches_1_1(tmp_path):
    code, data = _train(tmp_path, UNACTUATED)
    assert code == 1 and data["verdict"] != "CERTIFIED", data["report"]["reason"]
    assert data["domain"]["x1"][1] >= 1.1  # the X the report states is the file's
