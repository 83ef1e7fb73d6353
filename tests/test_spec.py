"""ccmcert.model.spec: system files are parsed, never evaluated, and validated once.

Every error a user can cause is a SpecError naming the key; nothing else escapes
`loads_system` (fuzzed with hypothesis).
"""

from __future__ import annotations

import copy
import math
import re
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ccmcert.model import spec as spec_mod
from ccmcert.errors import CcmcertError, SpecError
from ccmcert.system.expressions import parse_expr
from ccmcert.model.spec import SystemSpec, load_system, loads_system

ROOT = Path(__file__).resolve().parents[1]
PENDULUM = ROOT / "systems" / "pendulum.yaml"
PENDULUM_TEXT = PENDULUM.read_text()
PENDULUM_DATA = yaml.safe_load(PENDULUM_TEXT)


def variant(mutate) -> str:
    """The pendulum file with `mutate(data)` applied, as YAML text."""
    data = copy.deepcopy(PENDULUM_DATA)
    mutate(data)
    return yaml.safe_dump(data, sort_keys=False)


def f_at(spec: SystemSpec, x) -> np.ndarray:
    return np.array(ca.evalf(ca.substitute(spec.f, spec.x, ca.DM(x)))).reshape(spec.n)


# ---------------------------------------------------------------- the pendulum


def test_pendulum_parses():
    s = load_system(PENDULUM)
    assert isinstance(s, SystemSpec)
    assert (s.n, s.m) == (2, 1)
    assert s.states == ("theta", "omega") and s.inputs == ("tau",)
    assert s.name == "pendulum"
    p = s.parameters
    assert p == {"grav": 9.81, "m": 0.15, "l": 0.5, "c": 0.1}
    np.testing.assert_allclose(s.x_star, [math.pi / 4, 0.0], rtol=0, atol=1e-15)
    # g = [0, 1 / (m l^2)]
    np.testing.assert_allclose(s.g, [[0.0], [1.0 / (p["m"] * p["l"] ** 2)]], rtol=1e-15)
    # u* holds the equilibrium: f(x*) + g u* = 0, and it is the gravity torque m g l sin(theta*)
    assert s.u_star.shape == (1,)
    assert np.abs(f_at(s, s.x_star) + s.g @ s.u_star).max() < 1e-12
    assert s.u_star[0] == pytest.approx(p["m"] * p["grav"] * p["l"] * math.sin(math.pi / 4), rel=1e-12)
    # V spans Ker(g^T): V^T g = 0, V^T V = I, r = n - m columns
    V = s.kernel
    assert V.shape == (2, 1)
    assert np.abs(V.T @ s.g).max() < 1e-12 * np.abs(s.g).max()
    np.testing.assert_allclose(V.T @ V, np.eye(1), atol=1e-14)
    np.testing.assert_allclose(s.domain, [[math.pi / 4 - 1.5, math.pi / 4 + 1.5], [-4.0, 4.0]], rtol=1e-15)
    assert s.bounded
    assert s.certificate.method == "box" and s.certificate.rho == 0.5 and s.certificate.metric == "constant"
    assert s.controller.hidden == (32, 32) and s.controller.alpha == 0.3
    # f itself, at a random point: omega, (-m grav l sin(theta) - c omega) / (m l^2)
    th, om = 0.37, -1.3
    want = [om, (-p["m"] * p["grav"] * p["l"] * math.sin(th) - p["c"] * om) / (p["m"] * p["l"] ** 2)]
    np.testing.assert_allclose(f_at(s, [th, om]), want, rtol=1e-14)


@pytest.mark.parametrize("path", sorted((ROOT / "systems").glob("*.yaml")), ids=lambda p: p.stem)
def test_every_system_file_is_valid(path):
    s = load_system(path)
    assert np.abs(f_at(s, s.x_star) + s.g @ s.u_star).max() < 1e-9
    V = s.kernel
    assert V.shape == (s.n, s.n - s.m)
    assert np.abs(V.T @ s.g).max(initial=0.0) < 1e-12 * max(1.0, np.abs(s.g).max())
    np.testing.assert_allclose(V.T @ V, np.eye(s.n - s.m), atol=1e-14)
    assert np.all(s.domain[:, 0] < s.domain[:, 1])
    assert np.all((s.domain[:, 0] <= s.x_star) & (s.x_star <= s.domain[:, 1]))
    assert s.path == str(path)


def test_scalar_g_rows_and_explicit_u():
    s = loads_system(variant(lambda d: d.update(g=[0, "1/(m*l**2)"], equilibrium={"x": ["pi/4", 0],
                                                                                 "u": ["m*grav*l*sin(pi/4)"]})))
    np.testing.assert_allclose(s.g, load_system(PENDULUM).g)
    assert np.abs(f_at(s, s.x_star) + s.g @ s.u_star).max() < 1e-12


def test_load_missing_file():
    with pytest.raises(SpecError) as e:
        load_system(ROOT / "systems" / "does_not_exist.yaml")
    assert e.value.key == "(file)"


# ------------------------------------------------------------ the expression parser


X = ca.SX.sym("x")
NAMES = {"x": X, "k": ca.SX(2.0)}


def value(expr: ca.SX, x: float) -> float:
    return float(ca.Function("f", [X], [expr])(x))


@pytest.mark.parametrize("src", [
    "__import__('os')", "__import__('os').system('true')", "x.real", "(lambda: 1)()", "lambda x: x",
    "x[0]", "[x][0]", "x < 1", "x == x", "1 < x < 2", "x ^ 2", "exp2(x)", "erf(x)", "asinh(x)", "y", "x + y",
    "sin(x=1)", "sin(x, x)", "sin()", "atan2(x)", "atan2(x, x, x)", "atan2(y=x, x=x)", "asin(x, x)",
    "asin(2)", "acos(-1 - k)", "atan2(0, 0)", "atan2(0 * x, k - 2)", "atan2(-0.0, 0)", "'abc'", "b'x'", "x if x else 1", "(x := 1)", "[x]", "(x, x)", "{x}",
    "x and x", "not x", "~x", "x // 2", "x % 2", "x @ x", "x << 1", "f'{x}'", "sin", "x.__class__",
    "getattr(x, 'real')", "True", "None", "...", "1j", "", "   ", "x +", "sin(x", "*x", "open('f')",
])
def test_parse_expr_rejects(src):
    with pytest.raises(SpecError) as e:
        parse_expr(src, NAMES, "file.yaml", "f[0]")
    assert e.value.key == "f[0]" and e.value.path == "file.yaml"
    assert str(e.value).startswith("file.yaml: f[0]: ")


def test_parse_expr_rejection_messages():
    with pytest.raises(SpecError, match=r"use \*\* for powers"):
        parse_expr("x ^ 2", NAMES, "p", "k")
    with pytest.raises(SpecError, match="unknown symbol 'y'"):
        parse_expr("x + y", NAMES, "p", "k")
    with pytest.raises(SpecError, match="exp2"):
        parse_expr("exp2(x)", NAMES, "p", "k")
    with pytest.raises(SpecError, match="attribute"):
        parse_expr("x.real", NAMES, "p", "k")


@pytest.mark.parametrize("bad", [True, False, None, [1], {"a": 1}, math.inf, -math.inf, math.nan, b"x"])
def test_parse_expr_rejects_non_expressions(bad):
    with pytest.raises(SpecError):
        parse_expr(bad, NAMES, "p", "k")


REFERENCE = {"sin": math.sin, "cos": math.cos, "tan": math.tan, "exp": math.exp, "log": math.log,
             "sqrt": math.sqrt, "tanh": math.tanh, "sinh": math.sinh, "cosh": math.cosh, "atan": math.atan,
             "asin": math.asin, "acos": math.acos}
REFERENCE_2 = {"atan2": math.atan2}  # the functions of two arguments
INSIDE = {"asin": (0.3, 0.7), "acos": (0.3, 0.7)}  # points of their domain [-1, 1]


def test_whitelist_is_the_documented_one():
    assert set(spec_mod.FUNCTIONS) == set(REFERENCE) | set(REFERENCE_2)


@pytest.mark.parametrize("fname", sorted(REFERENCE))
def test_parse_expr_accepts_whitelisted_function(fname):
    for x in INSIDE.get(fname, (0.3, 1.7)):
        e = parse_expr(f"{fname}(x)", NAMES, "p", "k")
        assert value(e, x) == pytest.approx(REFERENCE[fname](x), rel=1e-14)
        e2 = parse_expr(f"2 * {fname}(k * x / 2) + 1", NAMES, "p", "k")
        assert value(e2, x) == pytest.approx(2 * REFERENCE[fname](x) + 1, rel=1e-14)


def test_parse_expr_accepts_atan2_of_two_arguments():
    for x in (0.3, -1.7):
        for src, want in (("atan2(x, k)", math.atan2(x, 2)), ("atan2(-k, x)", math.atan2(-2, x)),
                          ("2 * atan2(k * x / 2, -x) + 1", 2 * math.atan2(x, -x) + 1)):
            assert value(parse_expr(src, NAMES, "p", "k"), x) == pytest.approx(want, rel=1e-14)


@pytest.mark.parametrize("src,arity", [("atan2(x)", "two arguments"), ("atan2(x, x, k)", "two arguments"),
                                       ("asin(x, k)", "one argument"), ("acos()", "one argument")])
def test_a_call_with_the_wrong_number_of_arguments_names_the_arity(src, arity):
    fname = src.split("(")[0]
    with pytest.raises(SpecError, match=re.escape(f"{fname}() takes exactly {arity}")):
        parse_expr(src, NAMES, "p", "k")


@pytest.mark.parametrize("src,fn", [
    ("pi", lambda x: math.pi), ("e", lambda x: math.e), ("-x", lambda x: -x), ("+x", lambda x: x),
    ("--x", lambda x: x), ("x**2.5", lambda x: x**2.5), ("x**-2", lambda x: x**-2), ("-x**2", lambda x: -(x**2)),
    ("2**x", lambda x: 2**x), ("(x + 1) * (x - 1) / 3", lambda x: (x * x - 1) / 3), ("1e-3 * x", lambda x: 1e-3 * x),
    ("k * pi / e", lambda x: 2 * math.pi / math.e), ("sin(cos(exp(-x**2)))", lambda x: math.sin(math.cos(math.exp(-x * x)))),
    ("  x  ", lambda x: x), ("x**k", lambda x: x**2), (3, lambda x: 3.0), (2.5, lambda x: 2.5),
])
def test_parse_expr_accepts(src, fn):
    e = parse_expr(src, NAMES, "p", "k")
    for x in (0.7, 1.9):
        assert value(e, x) == pytest.approx(fn(x), rel=1e-14)


# ----------------------------------------------------------------- error keys


def raises_key(text, key, match=None):
    with pytest.raises(SpecError) as e:
        loads_system(text, "sys.yaml")
    assert e.value.key == key, str(e.value)
    assert key in str(e.value)
    assert str(e.value).startswith("sys.yaml: ")
    if match:
        assert match in str(e.value), str(e.value)
    return e.value


def test_g_depending_on_state_is_accepted_and_g_at_x_star_must_have_full_rank():
    spec = loads_system(variant(lambda d: d.update(g=[[0], ["1 + theta"]])))
    assert not spec.g_constant and abs(spec.g[1, 0] - (1 + math.pi / 4)) < 1e-12
    raises_key(variant(lambda d: d.update(g=[[0], ["theta - pi/4"]])), "g", "full column rank")


def test_not_an_equilibrium():
    # omega* = 1: f_1 = omega cannot be cancelled by g = [0, g_2]
    raises_key(variant(lambda d: d["equilibrium"].update(x=[0.3, 1.0])), "equilibrium", "is not an equilibrium")
    # an explicit u* that does not balance gravity
    raises_key(variant(lambda d: d["equilibrium"].update(u=[0.0])), "equilibrium", "is not an equilibrium")


def test_unknown_keys():
    raises_key(variant(lambda d: d.update(bogus=1)), "bogus", "unknown key")
    raises_key(variant(lambda d: d["certificate"].update(bogus=1)), "certificate.bogus", "unknown key")
    raises_key(variant(lambda d: d["controller"].update(layers=[3])), "controller.layers", "unknown key")
    raises_key(variant(lambda d: d.update(train={"epochs": 3})), "train.epochs", "unknown key")
    raises_key(variant(lambda d: d["equilibrium"].update(v=[1])), "equilibrium.v", "unknown key")
    raises_key(variant(lambda d: d["domain"].update(phi=[0, 1])), "domain.phi", "unknown state")
    raises_key(variant(lambda d: d["controller"].update(lqr={"Q": [1, 1], "S": [1]})), "controller.lqr.S")


@pytest.mark.parametrize("key", ["name", "states", "inputs", "f", "g", "equilibrium", "domain"])
def test_missing_key(key):
    raises_key(variant(lambda d: d.pop(key)), key, "missing")


def test_missing_domain_entry():
    raises_key(variant(lambda d: d["domain"].pop("omega")), "domain.omega", "missing")


@pytest.mark.parametrize("pair", [[1, -1], [2, 2], ["pi", 3]])
def test_inverted_domain(pair):
    raises_key(variant(lambda d: d["domain"].update(theta=pair)), "domain.theta", "inverted")


def test_nan_values():
    raises_key(variant(lambda d: d["parameters"].update(grav=math.nan)), "parameters.grav", "not finite")
    raises_key(PENDULUM_TEXT.replace("grav: 9.81", "grav: .nan"), "parameters.grav", "not finite")
    raises_key(PENDULUM_TEXT.replace("omega: [-4, 4]", "omega: [.nan, 4]"), "domain.omega", "NaN")
    raises_key(variant(lambda d: d["parameters"].update(m=math.inf)), "parameters.m")
    raises_key(variant(lambda d: d["parameters"].update(m="0/0")), "parameters.m")
    raises_key(variant(lambda d: d["certificate"].update(rho=math.nan)), "certificate.rho")
    raises_key(variant(lambda d: d.update(f=["omega", math.nan])), "f[1]", "not finite")


def test_other_validation_errors():
    raises_key(variant(lambda d: d.update(f=["omega"])), "f", "2 states")
    raises_key(variant(lambda d: d.update(g=[[0], [0]])), "g", "rank")
    raises_key(variant(lambda d: d.update(g=[[0, 1], [1, 0]])), "g[0]")
    raises_key(variant(lambda d: d.update(states=["theta", "theta"])), "states[1]", "duplicate")
    raises_key(variant(lambda d: d.update(states=["sin", "omega"])), "states[0]")
    for name in ("asin", "acos", "atan2"):
        raises_key(variant(lambda d: d.update(states=["theta", name])), "states[1]", "not a usable name")
        raises_key(variant(lambda d: d["parameters"].update({name: 1.0})), f"parameters.{name}")
    raises_key(variant(lambda d: d.update(inputs=["omega"])), "inputs")
    raises_key(variant(lambda d: d["parameters"].update(sin=1.0)), "parameters.sin")
    raises_key(variant(lambda d: d.update(f=["omega", "theta + q"])), "f[1]", "unknown symbol")
    raises_key(variant(lambda d: d["equilibrium"].update(x=[10.0, 0.0])), "equilibrium.x", "outside")
    raises_key(variant(lambda d: d["equilibrium"].update(x=["theta", 0.0])), "equilibrium.x[0]")
    raises_key(variant(lambda d: d["certificate"].update(method="magic")), "certificate.method")
    raises_key(variant(lambda d: d["certificate"].update(rho=-1)), "certificate.rho", "positive")
    raises_key(variant(lambda d: d["certificate"].update(max_boxes=2.5)), "certificate.max_boxes", "integer")
    raises_key(variant(lambda d: d["controller"].update(alpha=1.5)), "controller.alpha")
    raises_key(variant(lambda d: d["controller"].update(hidden=[3, 0])), "controller.hidden")
    raises_key(variant(lambda d: d["controller"].update(anchor="yes")), "controller.anchor")
    raises_key("- just\n- a list\n", "(top level)")
    raises_key("name: [unclosed\n", "(yaml)", "YAML syntax error")


def test_spec_error_is_a_ccmcert_error():
    with pytest.raises(CcmcertError):
        loads_system("{}")


@pytest.mark.parametrize("method", ["thm2", "box"])
def test_unbounded_domain_allowed_with_either_method(method):
    s = loads_system(variant(lambda d: (d["domain"].update(omega=[-math.inf, math.inf]),
                                        d["certificate"].update(method=method))))
    assert not s.bounded and s.domain[1, 1] == math.inf and s.domain[1, 0] == -math.inf


# --------------------------------------------------------------------- fuzzing

FUZZ = settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def must_be_spec_or_spec_error(text: str):
    try:
        s = loads_system(text, "fuzz.yaml")
    except SpecError as e:
        assert str(e).startswith("fuzz.yaml: ")
        return None
    assert isinstance(s, SystemSpec)
    return s


@FUZZ
@given(st.text(max_size=200))
def test_fuzz_arbitrary_text(text):
    must_be_spec_or_spec_error(text)


# Integers include ones beyond float range (10**400), which once escaped as OverflowError.
scalars = st.one_of(st.none(), st.booleans(), st.integers(), st.sampled_from([10**400, -10**400, 2**53 + 1]),
                    st.floats(),
                    st.text(max_size=12), st.sampled_from(["theta", "omega", "pi", "sin(theta)", "1/0", "tau",
                                                           "x**2", "thm2", "box", "neural", "identity"]))
structures = st.recursive(scalars, lambda kids: st.one_of(st.lists(kids, max_size=4),
                                                          st.dictionaries(st.one_of(st.text(max_size=8), scalars),
                                                                          kids, max_size=4)), max_leaves=12)
KEYS = sorted(spec_mod._TOP_KEYS)


@FUZZ
@given(st.dictionaries(st.one_of(st.sampled_from(KEYS), st.text(max_size=6)), structures, max_size=12))
def test_fuzz_yaml_structures(data):
    must_be_spec_or_spec_error(yaml.safe_dump(data))


def _paths(d, prefix=()):
    yield prefix
    if isinstance(d, dict):
        for k, v in d.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(d, list):
        for i, v in enumerate(d):
            yield from _paths(v, prefix + (i,))


PENDULUM_PATHS = [p for p in _paths(PENDULUM_DATA) if p]
expr_text = st.text(alphabet="thetaomgpi+-*/()0123456789.e sincoqrtxlh_,", max_size=30)


@FUZZ
@given(st.lists(st.tuples(st.sampled_from(PENDULUM_PATHS),
                          st.one_of(structures, expr_text, st.just("__delete__"))), min_size=1, max_size=3))
def test_fuzz_mutated_pendulum(mutations):
    data = copy.deepcopy(PENDULUM_DATA)
    for path, new in mutations:
        node = data
        try:
            for k in path[:-1]:
                node = node[k]
            if new == "__delete__":
                del node[path[-1]]
            else:
                node[path[-1]] = new
        except (KeyError, IndexError, TypeError):
            continue  # an earlier mutation removed the path
    s = must_be_spec_or_spec_error(yaml.safe_dump(data))
    if s is not None:  # whatever got through is valid
        assert np.all(s.domain[:, 0] < s.domain[:, 1])
        assert np.abs(s.kernel.T @ s.g).max(initial=0.0) < 1e-9 * max(1.0, np.abs(s.g).max())


@FUZZ
@given(expr_text)
def test_fuzz_expressions(src):
    try:
        e = parse_expr(src, {"theta": X, "omega": ca.SX(1.0)}, "p", "k")
    except SpecError:
        return
    assert isinstance(e, ca.SX)


BIG = 10**400  # a YAML integer too large for float64


# (these escaped as OverflowError, "int too large to convert to float", until spec.py guarded
# the float() calls in parse_expr and build_config)
@pytest.mark.parametrize("where", ["parameter", "expression", "domain"])
def test_huge_integer_is_a_spec_error(where):
    text = {
        "parameter": PENDULUM_TEXT.replace("grav: 9.81", f"grav: {BIG}"),
        "expression": variant(lambda d: d.update(f=[f"omega * {BIG}", d["f"][1]])),
        "domain": PENDULUM_TEXT.replace("omega: [-4, 4]", f"omega: [-4, {BIG}]"),
    }[where]
    with pytest.raises(SpecError):
        loads_system(text)


@pytest.mark.parametrize("setting", ["train: {rounds: BIG}", "certificate: {method: box, max_boxes: BIG}",
                                     "controller: {hidden: [32, 32], scale: BIG}"])
def test_huge_integer_setting_is_a_spec_error(setting):
    section = setting.split(":")[0]
    text = variant(lambda d: d.pop(section, None)) + setting.replace("BIG", str(BIG)) + "\n"
    with pytest.raises(SpecError) as e:
        loads_system(text)
    assert e.value.key.startswith(section + ".")


# (escaped as RecursionError until spec.py caught it in ast.parse and build())
@pytest.mark.parametrize("src", ["+".join(["omega"] * 3000), "-" * 3000 + "omega"], ids=["chain", "unary"])
def test_deep_expression_is_a_spec_error(src):
    must_be_spec_or_spec_error(variant(lambda d: d.update(f=[src, d["f"][1]])))
