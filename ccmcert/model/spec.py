"""System files: YAML -> a frozen, validated `SystemSpec`.

The file is parsed, never evaluated: YAML through a `yaml.SafeLoader` that keeps each decimal as
written (ccmcert.system.stated, which reads every number a file states exactly), expressions
through Python's `ast` with a whitelist of node types, turned into CasADi SX.
Everything is validated here, once; later code sees one canonical form. Every
error names the file, the key and the bad value (docs/systems.md).
"""

from __future__ import annotations

import ast
import dataclasses
import keyword
import math
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
import torch
import yaml

from ccmcert.system import equilibrium
from ccmcert.system.compile import CompiledExpr
from ccmcert.errors import SpecError, shown
from ccmcert.system.expressions import CONSTANTS, FUNCTIONS, build, check_faithful, parse_tree
from ccmcert.arith.interval import Interval
from ccmcert.model import metric_kinds
from ccmcert.model.nets import MAX_LAYERS, MAX_WIDTH
from ccmcert.system.stated import Toward, enclosure, load_yaml, negative, number, rounded, setting, value

_RESERVED = set(FUNCTIONS) | set(CONSTANTS)
FAITHFUL_POINTS = 8  # points of the domain at which every entry of f and g is checked (ccmcert.system.expressions)


# --------------------------------------------------------------- configurations


@dataclass(frozen=True)
class CertificateConfig:
    method: str = "box"          # box (branch and bound, the default) | thm2 (the paper's Theorem 2)
    rho: float = 0.1             # contraction rate
    metric: str = "constant"     # identity | constant | neural (ccmcert.model.metric_kinds)
    metric_width: int = 16       # hidden units of the neural metric's network
    eps: float = 0.01            # M = P^T P + eps I
    delta: float = 1e-6          # each leaf is certified with lambda_max(Q) <= -delta
    max_boxes: int = 3_000_000   # branch-and-bound budget (boxes examined)
    max_depth: int = 48          # deepest split of one box
    region: str = "exact"        # exact: certify all of X or say why not | grow: the largest certified x* + s (X - x*)


@dataclass(frozen=True)
class ControllerConfig:
    hidden: tuple = (32, 32)
    alpha: float = 0.3           # slope of the smooth leaky ReLU, sigma' in (alpha, 1)
    prestabilize: str = "auto"   # auto | lmi | lqr | none: u = u* - K (x - x*) + s (N(x) - N(x*)) (ccmcert.design.prestabilize)
    anchor: bool = True          # subtract N(x*): the equilibrium holds exactly
    scale: float = 1.0           # output scale s of the network
    lqr: dict = field(default_factory=dict)  # {Q: [...], R: [...]} (diagonals or matrices)


@dataclass(frozen=True)
class TrainConfig:
    rounds: int = 40             # learner-verifier rounds
    steps: int = 250             # gradient steps per round
    lr: float = 3e-3
    batch: int = 2048            # sampled points per step
    margin: float = 0.05         # hinge margin on lambda_max(Q(x)) (relative to lambda_max(M))
    nu: float = 1.0              # weight of the contraction term (paper's nu)
    time_limit: float = 900.0    # seconds
    falsify: int = 20000         # falsifier samples before writing the file
    checkpoint_every: float = 30.0  # seconds
    linear_first: bool = True    # keep the linear part alone (no training) where the verifier certifies it on X
    region_rounds: int = 8       # with input_bounds: rounds after the first certificate spent enlarging the region (0: stop there)


_CONFIGS = {"certificate": CertificateConfig, "controller": ControllerConfig, "train": TrainConfig}
_ZERO_ALLOWED = ("margin", "region_rounds")  # settings for which 0 is meaningful
_ROUNDED = {("certificate", "rho"): Toward.UP}  # settings a claim states, from their decimals (ccmcert.system.stated)
METHODS = ("box", "thm2")  # certificate.method: the branch and bound (default) or the corrected Theorem 2
_CHOICES = {("certificate", "method"): METHODS,
            ("certificate", "metric"): tuple(metric_kinds.KINDS),
            ("controller", "prestabilize"): ("auto", "lmi", "lqr", "none"),
            ("certificate", "region"): ("exact", "grow")}


def build_config(cls, data: Any, path: str, section: str):
    """A frozen config from a mapping; unknown keys and wrong types are errors."""
    if data is None:
        return cls()
    if not isinstance(data, dict):
        raise SpecError(path, section, f"expected a mapping, got {shown(data)}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    values = {}
    for k, v in data.items():
        if k not in fields:
            raise SpecError(path, f"{section}.{k}", f"unknown key; allowed: {', '.join(fields)}")
        default = fields[k].default if fields[k].default is not dataclasses.MISSING else fields[k].default_factory()
        where = f"{section}.{k}"
        if isinstance(default, bool):
            if not isinstance(v, bool):
                raise SpecError(path, where, f"expected true or false, got {shown(v)}")
        elif isinstance(default, (int, float)):
            raw = v
            if isinstance(v, str):  # YAML 1.1 reads 1e-6 (no dot) as a string
                try:
                    v = float(v)
                except ValueError:
                    pass
            if isinstance(v, int) and not isinstance(v, bool) and abs(v) > 2**53:
                raise SpecError(path, where, f"{shown(v)} is too large")
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
                raise SpecError(path, where, f"expected a finite number, got {shown(v)}")
            if isinstance(default, int) and not float(v).is_integer():
                raise SpecError(path, where, f"expected an integer, got {shown(v)}")
            v = setting(raw, _ROUNDED[section, k]) if (section, k) in _ROUNDED else type(default)(v)
            if v < 0 or (v == 0 and k not in _ZERO_ALLOWED):
                raise SpecError(path, where, f"must be {'non-negative' if k in _ZERO_ALLOWED else 'positive'}, got {shown(v)}")
        elif isinstance(default, str):
            choices = _CHOICES.get((section, k))
            if not isinstance(v, str) or (choices and v not in choices):
                raise SpecError(path, where, f"got {shown(v)}; allowed: {', '.join(choices or ())}")
        elif isinstance(default, tuple):
            if isinstance(v, int) and not isinstance(v, bool):
                v = [v]
            if not isinstance(v, list) or not v or not all(isinstance(h, int) and not isinstance(h, bool) and h > 0 for h in v):
                raise SpecError(path, where, f"expected a list of positive layer widths, got {shown(v)}")
            v = tuple(v)
        elif isinstance(default, dict):
            if not isinstance(v, dict):
                raise SpecError(path, where, f"expected a mapping, got {shown(v)}")
        values[k] = v
    cfg = cls(**values)
    if isinstance(cfg, ControllerConfig):
        if not 0.0 < cfg.alpha < 1.0:
            raise SpecError(path, "controller.alpha", f"must lie in (0, 1), got {shown(cfg.alpha)}")
        if len(cfg.hidden) > MAX_LAYERS or max(cfg.hidden) > MAX_WIDTH:
            raise SpecError(path, "controller.hidden", f"{shown(list(cfg.hidden))} is too large: at most "
                            f"{MAX_LAYERS} layers of at most {MAX_WIDTH} neurons")
    return cfg


def _lqr_weights(raw: dict, n: int, m: int, path: str) -> dict:
    """controller.lqr: Q (n diagonal entries or n x n) and R (m diagonal entries or m x m), SPD."""
    out = {}
    for key, size in (("Q", n), ("R", m)):
        if key not in raw:
            continue
        v = raw[key]
        where = f"controller.lqr.{key}"
        ok = isinstance(v, list) and v and all(
            (isinstance(e, (int, float)) and not isinstance(e, bool)) or
            (isinstance(e, list) and all(isinstance(q, (int, float)) and not isinstance(q, bool) for q in e)) for e in v)
        if not ok:
            raise SpecError(path, where, f"expected {size} numbers or a {size}x{size} matrix, got {shown(v)}")
        try:
            a = np.asarray(v, dtype=float)
        except ValueError:  # ragged rows
            a = None
        if a is None or not ((a.ndim == 1 and a.shape == (size,)) or a.shape == (size, size)):
            raise SpecError(path, where, f"expected {size} numbers or a {size}x{size} matrix, got {shown(v)}")
        mat = np.diag(a) if a.ndim == 1 else a
        if not np.all(np.isfinite(mat)) or not np.allclose(mat, mat.T):
            raise SpecError(path, where, f"must be finite and symmetric, got {shown(v)}")
        ev = np.linalg.eigvalsh(mat)
        if (key == "R" and ev[0] <= 0) or (key == "Q" and ev[0] < 0):
            raise SpecError(path, where, f"must be positive {'definite' if key == 'R' else 'semi-definite'}, "
                            f"got eigenvalues {shown(ev.tolist())}")
        out[key] = mat.tolist()
    return out


# ------------------------------------------------------------------ the system


@dataclass(frozen=True, eq=False)
class SystemSpec:
    """A validated control-affine system xdot = f(x) + g u with its certification settings."""

    name: str
    description: str
    states: tuple[str, ...]
    inputs: tuple[str, ...]
    parameters: dict
    x: ca.SX                   # state symbols (n,)
    f: ca.SX                   # (n, 1)
    g: np.ndarray              # (n, m): g(x*) at the nominal parameters (LQR's B, the metric's Ker(g^T))
    x_star: np.ndarray         # (n,)
    u_star: np.ndarray         # (m,)
    domain: np.ndarray         # (n, 2), +-inf allowed
    kernel: np.ndarray         # (n, r) orthonormal basis of Ker(g^T)
    certificate: CertificateConfig
    controller: ControllerConfig
    train: TrainConfig
    source: str
    path: str
    input_bounds: np.ndarray | None = None  # (m, 2) actuator limits [lo, hi], or None (unbounded)
    uncertain: dict = field(default_factory=dict)  # name -> (lo, hi): the parameters known to an interval
    p: ca.SX = field(default_factory=lambda: ca.SX.sym("p", 0))  # their symbols (P,)
    f_p: ca.SX | None = None   # f of (x, p) (None: f itself, no uncertain parameter)
    g_p: ca.SX | None = None   # g of (x, p), (n, m) (None: the constant g)
    disturbance: dict | None = None  # {"matrix": (n, q) array E, "enclosure": (lo, hi) of E, "bound": w}: xdot = f + g u + E w, |w|_2 <= w
    x_star_box: np.ndarray | None = None  # (n, 2): the file's x* enclosed ([x*, x*] where its value is a float)

    @property
    def n(self) -> int:
        return len(self.states)

    @property
    def m(self) -> int:
        return len(self.inputs)

    @cached_property
    def jacobian(self) -> ca.SX:
        return ca.jacobian(self.f, self.x)

    @property
    def f_xp(self) -> ca.SX:
        """f as an expression of the states and the uncertain parameters (n, 1)."""
        return self.f if self.f_p is None else self.f_p

    @property
    def g_xp(self) -> ca.SX:
        """g as an expression of the states and the uncertain parameters (n, m)."""
        return ca.SX(ca.DM(self.g)) if self.g_p is None else self.g_p

    @property
    def g_constant(self) -> bool:
        """g depends neither on the state nor on an uncertain parameter."""
        return self.g_p is None

    @property
    def parameter_box(self) -> dict:
        """Every parameter as name -> (lo, hi): (v, v) for a parameter known exactly."""
        return {k: self.uncertain.get(k, (v, v)) for k, v in self.parameters.items()}

    @cached_property
    def plant(self):
        from ccmcert.system.plant import Plant  # compiled lazily: parsing alone never builds evaluators
        return Plant(self)

    @property
    def metric_kind(self) -> type:
        """The class of the file's metric kind (ccmcert.model.metric_kinds): what it is, never its name."""
        return metric_kinds.kind(self.certificate.metric)

    @property
    def bounded(self) -> bool:
        return bool(np.isfinite(self.domain).all())

    def grown(self, scale: float) -> "SystemSpec":
        """The system on the sub-box x* + scale (X - x*) of its domain (certificate.region: grow)."""
        return dataclasses.replace(self, domain=scaled_domain(self.domain, self.x_star, scale))

    def with_overrides(self, **changes) -> "SystemSpec":
        """A copy with some fields replaced (e.g. a widened domain or another rho)."""
        return dataclasses.replace(self, **changes)


def scaled_domain(domain: np.ndarray, x_star: np.ndarray, scale: float) -> np.ndarray:
    """x* + scale (X - x*) for 0 < scale <= 1, cut to X (so that it never leaves X by rounding)."""
    if not (0.0 < scale <= 1.0):
        raise ValueError(f"a domain scale must lie in (0, 1], got {scale!r}")
    out = x_star[:, None] + scale * (domain - x_star[:, None])
    out[:, 0] = np.maximum(out[:, 0], domain[:, 0])
    out[:, 1] = np.minimum(out[:, 1], domain[:, 1])
    return out


_TOP_KEYS = {"name", "description", "states", "inputs", "parameters", "f", "g", "equilibrium",
             "domain", "input_bounds", "disturbance", "certificate", "controller", "train"}
_REQUIRED = ("name", "states", "inputs", "f", "g", "equilibrium", "domain")


def _names(raw: Any, path: str, key: str) -> tuple[str, ...]:
    if not isinstance(raw, list) or not raw:
        raise SpecError(path, key, f"expected a non-empty list of names, got {shown(raw)}")
    out = []
    for i, s in enumerate(raw):
        if not isinstance(s, str) or not s.isidentifier() or s in _RESERVED or s.startswith("_") or keyword.iskeyword(s):
            raise SpecError(path, f"{key}[{i}]", f"{shown(s)} is not a usable name (identifier, not {', '.join(sorted(_RESERVED))})")
        if s in out:
            raise SpecError(path, f"{key}[{i}]", f"duplicate name {shown(s)}")
        out.append(s)
    return tuple(out)


def loads_system(text: str, path: str = "<string>") -> SystemSpec:
    """Parse and validate a system file's text: the YAML, its keys, the names, the parameters,
    f and g, the domain, the equilibrium (a sound residual bound), and the settings."""
    data = _read_yaml(text, path)
    name, description = _name_and_description(data, path)
    states, inputs = _states_and_inputs(data, path)
    n, m = len(states), len(inputs)
    params, uncertain, exact = _parameters(data.get("parameters") or {}, states, inputs, path)
    x = ca.SX.sym("x", n)
    domain = _domain(data["domain"], states, exact, path)
    dyn = _dynamics(data, x, states, m, params, uncertain, domain, path)
    x_star, x_star_box, u_star, g_star = _equilibrium(data["equilibrium"], dyn.f, dyn.g, x, domain, exact, path)
    limits = _input_bounds(data.get("input_bounds"), inputs, u_star, exact, path, uncertain)
    disturbance = _disturbance(data.get("disturbance"), n, exact, path, uncertain)
    kernel = _left_kernel(g_star)
    certificate, controller, train = _settings(data, n, m, domain, kernel, path)
    if certificate.method == "thm2" and dyn.g_p is not None:
        raise SpecError(path, "certificate.method", "thm2 needs a constant g (its bound of M g du/dx takes g as "
                        "one matrix); g here depends on the state or on an uncertain parameter: use box")
    return SystemSpec(name=name, description=description, states=states, inputs=inputs, parameters=params,
                      x=x, f=dyn.f, g=g_star, x_star=x_star, u_star=u_star, domain=domain, kernel=kernel,
                      certificate=certificate, controller=controller, train=train, source=text, path=str(path),
                      input_bounds=limits, uncertain=uncertain, p=dyn.p, f_p=dyn.f_p, g_p=dyn.g_p,
                      disturbance=disturbance, x_star_box=x_star_box)


def _states_and_inputs(data: dict, path: str) -> tuple[tuple, tuple]:
    states = _names(data["states"], path, "states")
    inputs = _names(data["inputs"], path, "inputs")
    clash = set(states) & set(inputs)
    if clash:
        raise SpecError(path, "inputs", f"names also used as states: {sorted(clash)}")
    return states, inputs


@dataclass(frozen=True)
class _Dynamics:
    f: ca.SX            # (n, 1) at the nominal parameters
    g: ca.SX            # (n, m) at the nominal parameters, may depend on x
    p: ca.SX            # the uncertain parameters' symbols (P,)
    f_p: ca.SX | None   # f of (x, p), None without uncertain parameters
    g_p: ca.SX | None   # g of (x, p), None where g is constant


def _dynamics(data: dict, x: ca.SX, states: tuple, m: int, params: dict, uncertain: dict,
              domain: np.ndarray, path: str) -> _Dynamics:
    """f and g, each checked to be the file's expression (ccmcert.system.expressions): at the nominal
    parameters, and, with uncertain parameters, as expressions of the states and of them."""
    n = x.numel()
    names = {**{p: ca.SX(v) for p, v in params.items()}, **{s: x[i] for i, s in enumerate(states)}}
    points = _sample_points(domain)
    nominal = _Faithful(x, states, params, points, path)
    f = _vector_field(data["f"], names, n, path, nominal)
    g = _input_matrix(data["g"], names, n, m, path, nominal)
    p = ca.SX.sym("p", len(uncertain))
    if not uncertain:
        return _Dynamics(f, g, p, None, None if _is_constant(g, x) else g)
    unames = tuple(uncertain)
    exact = {k: v for k, v in params.items() if k not in uncertain}
    names_p = {**{k: ca.SX(v) for k, v in exact.items()}, **{k: p[i] for i, k in enumerate(unames)},
               **{s: x[i] for i, s in enumerate(states)}}
    rng = np.random.default_rng(1)
    lo, hi = np.array([uncertain[k][0] for k in unames]), np.array([uncertain[k][1] for k in unames])
    aug = [np.concatenate([pt, [params[k] for k in unames] if i == 0 else lo + rng.random(lo.shape) * (hi - lo)])
           for i, pt in enumerate(points)]
    checked = _Faithful(ca.vertcat(x, p), states + unames, exact, aug, path)
    f_p = _vector_field(data["f"], names_p, n, path, checked)
    g_p = _input_matrix(data["g"], names_p, n, m, path, checked)
    return _Dynamics(f, g, p, f_p, None if _is_constant(g_p, ca.vertcat(x, p)) else g_p)


def _is_constant(expr: ca.SX, symbols: ca.SX) -> bool:
    return symbols.numel() == 0 or not ca.depends_on(ca.vec(ca.densify(expr)), symbols)


def _read_yaml(text: str, path: str) -> dict:
    """The YAML mapping, with only known top-level keys and every required one."""
    return read_yaml_mapping(text, path, sorted(_TOP_KEYS), _REQUIRED)


def read_yaml_mapping(text: str, path: str, allowed, required) -> dict:
    """A YAML file's top-level mapping (numbers as `Stated`), with only the `allowed` keys and
    every `required` one: a SpecError naming the file, the key (or the line) otherwise."""
    try:
        data = load_yaml(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else "?"
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise SpecError(path, "(yaml)", f"YAML syntax error at {where}: {problem}") from None
    if not isinstance(data, dict):
        raise SpecError(path, "(top level)", f"expected a mapping of keys, got {type(data).__name__}")
    for k in data:
        if k not in allowed:
            raise SpecError(path, str(k), f"unknown key; allowed: {', '.join(allowed)}")
    for k in required:
        if k not in data:
            raise SpecError(path, k, "missing required key")
    return data


def _name_and_description(data: dict, path: str) -> tuple[str, str]:
    name = data["name"]
    if not isinstance(name, str) or not name.strip():
        raise SpecError(path, "name", f"expected a non-empty string, got {shown(name)}")
    description = data.get("description") or ""
    if not isinstance(description, str):
        raise SpecError(path, "description", f"expected a string, got {shown(description)}")
    return name, description


def _parameters(raw: Any, states: tuple, inputs: tuple, path: str) -> tuple[dict[str, float], dict, dict]:
    """The parameters' nominal values, the intervals of those known to a tolerance, and the exact
    values of the others (a Fraction, or an enclosure from ccmcert.system.exact: the other fields are
    evaluated with them).

    A parameter is a number or an expression of earlier exact parameters, pi and e (its exact
    value; f and g use the nearest float, as they do their own numbers); or uncertain: [lo, hi]
    (nominal: the midpoint) or {range: [lo, hi], nominal: v}. Interval bounds are the exact values
    of their expressions rounded outwards, so that the box enclosed is never smaller than the
    file's (ccmcert.system.stated)."""
    if not isinstance(raw, dict):
        raise SpecError(path, "parameters", f"expected a mapping name: value, got {shown(raw)}")
    params: dict[str, float] = {}
    uncertain: dict[str, tuple[float, float]] = {}
    exact: dict = {}
    for k, v in raw.items():
        key = f"parameters.{k}"
        if (not isinstance(k, str) or not k.isidentifier() or k in _RESERVED or k in states or k in inputs
                or k.startswith("_") or keyword.iskeyword(k)):
            raise SpecError(path, key, f"{shown(k)} is not a usable parameter name")
        if isinstance(v, (list, dict)):
            uncertain[k], params[k] = _uncertain_parameter(v, exact, uncertain, path, key)
            continue
        _refuse_uncertain_names(v, uncertain, path, key)
        exact[k] = value(v, exact, path, key)
        params[k] = rounded(exact[k], Toward.NEAREST)
    return params, uncertain, exact


def _refuse_uncertain_names(v: Any, uncertain: dict, path: str, key: str) -> None:
    """Another parameter, an input bound or the disturbance may not use an uncertain parameter:
    each is one number, where the parameter is a whole interval."""
    used = {node.id for node in ast.walk(parse_tree(v, path, key)) if isinstance(node, ast.Name)}
    hit = sorted(used & set(uncertain))
    if hit:
        raise SpecError(path, key, f"{shown(v)} uses the uncertain parameter {hit[0]}: only exact parameters "
                        "may enter another parameter, an input bound or the disturbance (write the expression "
                        "into f and g, or give the bound for the worst value)")


def _stated(v: Any, exact: dict, uncertain: dict, path: str, key: str, toward: Toward) -> float:
    """A number of the file that may use the exact parameters but no uncertain one (ccmcert.system.stated)."""
    _refuse_uncertain_names(v, uncertain, path, key)
    return number(v, exact, path, key, toward)


def _uncertain_parameter(v: Any, exact: dict, uncertain: dict, path: str, key: str) -> tuple[tuple, float]:
    """([lo, hi] rounded outwards, the nominal value) of an uncertain parameter."""
    nominal_raw = None
    if isinstance(v, dict):
        for kk in v:
            if kk not in ("range", "nominal"):
                raise SpecError(path, f"{key}.{kk}", "unknown key; allowed: range, nominal")
        if "range" not in v:
            raise SpecError(path, key, f"expected {{range: [lo, hi], nominal: v}}, got {shown(v)}")
        nominal_raw, v = v.get("nominal"), v["range"]
    if not isinstance(v, list) or len(v) != 2:
        raise SpecError(path, key, f"expected a number, [lo, hi] or {{range: [lo, hi], nominal: v}}, got {shown(v)}")
    # the exact values, rounded outwards, then one ulp further (a margin kept from 0.3)
    bounds = [_stated(e, exact, uncertain, path, key, Toward.UP if j == 1 else Toward.DOWN) for j, e in enumerate(v)]
    if not bounds[0] < bounds[1]:
        raise SpecError(path, key, f"empty or inverted interval {shown(v)} (a parameter known "
                        "exactly is written as one number)")
    lo, hi = math.nextafter(bounds[0], -math.inf), math.nextafter(bounds[1], math.inf)
    nominal = 0.5 * (bounds[0] + bounds[1]) if nominal_raw is None else \
        _stated(nominal_raw, exact, uncertain, path, f"{key}.nominal", Toward.NEAREST)
    if not lo <= nominal <= hi:
        raise SpecError(path, f"{key}.nominal", f"{nominal} lies outside the range [{lo}, {hi}]")
    return (lo, hi), nominal


def _sample_points(domain: np.ndarray) -> list:
    """The domain's centre and seeded random points in it (x* +- 10 on unbounded sides)."""
    rng = np.random.default_rng(0)
    lo = np.where(np.isfinite(domain[:, 0]), domain[:, 0], np.where(np.isfinite(domain[:, 1]), domain[:, 1] - 20, -10))
    hi = np.where(np.isfinite(domain[:, 1]), domain[:, 1], lo + 20)
    pts = [0.5 * (lo + hi)] + [lo + rng.random(lo.shape) * (hi - lo) for _ in range(FAITHFUL_POINTS - 1)]
    return pts


@dataclass(frozen=True)
class _Faithful:
    """Parses an entry and checks that CasADi's folding kept its value (ccmcert.system.expressions)."""

    x: ca.SX
    states: tuple
    params: dict
    points: list
    path: str

    def parse(self, text: Any, names: dict, key: str) -> ca.SX:
        tree = parse_tree(text, self.path, key)
        expr = build(tree, names, self.path, key, text)
        check_faithful(tree, expr, self.x, self.states, self.params, self.points, self.path, key, text)
        return expr


def _vector_field(raw: Any, names: dict, n: int, path: str, faithful: _Faithful) -> ca.SX:
    if not isinstance(raw, list):
        raise SpecError(path, "f", f"expected a list of {n} expressions, got {shown(raw)}")
    if len(raw) != n:
        raise SpecError(path, "f", f"has {len(raw)} entries but there are {n} states")
    return ca.vertcat(*[faithful.parse(e, names, f"f[{i}]") for i, e in enumerate(raw)])


def _input_matrix(raw: Any, names: dict, n: int, m: int, path: str, faithful: _Faithful) -> ca.SX:
    """g: n rows of m entries, expressions of the states and parameters (n, m)."""
    if not isinstance(raw, list) or len(raw) != n:
        raise SpecError(path, "g", f"expected {n} rows (one per state) of {m} entries, got {shown(raw)}")
    rows = []
    for i, row in enumerate(raw):
        if not isinstance(row, list):
            row = [row] if m == 1 else row
        if not isinstance(row, list) or len(row) != m:
            raise SpecError(path, f"g[{i}]", f"expected {m} entries (one per input), got {shown(row)}")
        rows.append(ca.horzcat(*[faithful.parse(e, names, f"g[{i}][{j}]") for j, e in enumerate(row)]))
    return ca.vertcat(*rows)


def _domain(raw: Any, states: tuple, exact: dict, path: str) -> np.ndarray:
    """One [lo, hi] per state, rounded outwards (the certificate covers the file's X); .inf / -.inf
    allowed."""
    if not isinstance(raw, dict):
        raise SpecError(path, "domain", f"expected a mapping state: [lo, hi], got {shown(raw)}")
    for k in raw:
        if k not in states:
            raise SpecError(path, f"domain.{k}", f"unknown state; states: {', '.join(states)}")
    domain = np.zeros((len(states), 2))
    for i, s in enumerate(states):
        key = f"domain.{s}"
        if s not in raw:
            raise SpecError(path, key, "missing: give [lo, hi] for every state")
        pair = raw[s]
        if not isinstance(pair, list) or len(pair) != 2:
            raise SpecError(path, key, f"expected [lo, hi], got {shown(pair)}")
        for j, e in enumerate(pair):
            domain[i, j] = number(e, exact, path, key, Toward.UP if j == 1 else Toward.DOWN, infinite=True)
        if not domain[i, 0] < domain[i, 1]:
            raise SpecError(path, key, f"empty or inverted interval [{domain[i, 0]}, {domain[i, 1]}]")
    return domain


def _enclosed(raw: Any, size: int, exact: dict, path: str, key: str) -> tuple[np.ndarray, np.ndarray]:
    """A vector of the file: its nearest floats and its enclosure (size, 2) (ccmcert.system.stated)."""
    if not isinstance(raw, list) or len(raw) != size:
        raise SpecError(path, key, f"expected {size} values, got {shown(raw)}")
    read = np.array([enclosure(e, exact, path, f"{key}[{i}]") for i, e in enumerate(raw)]).reshape(size, 3)
    return read[:, 1].copy(), read[:, [0, 2]].copy()


def _equilibrium(raw: Any, f: ca.SX, g: ca.SX, x: ca.SX, domain: np.ndarray, exact: dict,
                 path: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """x* inside the domain (the nearest floats, and the enclosure of the file's values), u*
    (given, or by least squares) and g(x*) of full column rank, with a sound bound of
    |f(x) + g(x) u| over both enclosures that must be negligible at the nominal parameters
    (ccmcert.system.equilibrium, docs/theory.md section 6)."""
    if not isinstance(raw, dict) or "x" not in raw:
        raise SpecError(path, "equilibrium", f"expected a mapping with key x (and optionally u), got {shown(raw)}")
    for k in raw:
        if k not in ("x", "u"):
            raise SpecError(path, f"equilibrium.{k}", "unknown key; allowed: x, u")
    n, m = g.shape
    x_star, x_box = _enclosed(raw["x"], n, exact, path, "equilibrium.x")
    if not np.all((domain[:, 0] <= x_box[:, 0]) & (x_box[:, 1] <= domain[:, 1])):
        raise SpecError(path, "equilibrium.x", f"{x_star.tolist()} lies outside the domain {domain.tolist()}")
    f_star = np.array(ca.evalf(ca.substitute(f, x, ca.DM(x_star)))).reshape(n)
    g_star = np.array(ca.evalf(ca.substitute(g, x, ca.DM(x_star)))).reshape(n, m)
    if not np.all(np.isfinite(f_star)) or not np.all(np.isfinite(g_star)):
        raise SpecError(path, "equilibrium.x", f"f or g is not finite at x* = {x_star.tolist()}")
    if np.linalg.matrix_rank(g_star) < m:
        raise SpecError(path, "g", f"has rank {np.linalg.matrix_rank(g_star)} < {m} inputs at x*; g(x*) must have "
                        "full column rank")
    if "u" in raw:
        u_star, u_box = _enclosed(raw["u"], m, exact, path, "equilibrium.u")
    else:
        u_star = np.linalg.lstsq(g_star, -f_star, rcond=None)[0]
        u_box = np.stack([u_star, u_star], axis=1)
    xs = torch.tensor(x_box, dtype=torch.float64)
    xs = Interval(xs[None, :, 0], xs[None, :, 1])
    f_box = CompiledExpr(f, x, f"{path}: f").interval(xs)
    g_box = CompiledExpr(g, x, f"{path}: g").interval(xs)
    us = torch.tensor(u_box, dtype=torch.float64)
    r = equilibrium.residual_bound(Interval(f_box.lo[0, :, 0], f_box.hi[0, :, 0]), g_box[0], Interval(us[:, 0], us[:, 1]))
    if not equilibrium.negligible(r):
        raise SpecError(path, "equilibrium", f"x* = {x_star.tolist()} is not an equilibrium: with u* = "
                        f"{u_star.tolist()}, " + equilibrium.not_an_equilibrium(r, float(np.abs(f_star).max()),
                                                                              "|f(x*) + g u*|"))
    return x_star, x_box, u_star, g_star


def _input_bounds(raw: Any, inputs: tuple, u_star: np.ndarray, exact: dict,
                  path: str, uncertain: dict) -> np.ndarray | None:
    """The actuator limits: input name -> [lo, hi] (expressions of the parameters), u* strictly
    inside; an input left out is unbounded. Absent means no limits. Each bound is the expression's
    value in exact arithmetic rounded inwards to a float, then moved inwards by a relative 2^-50,
    so that float evaluation (even with cancellation) never widens a limit (docs/systems.md)."""
    if raw is None:
        return None
    if not isinstance(raw, dict) or not raw:
        raise SpecError(path, "input_bounds", f"expected a mapping input: [lo, hi], got {shown(raw)}")
    out = np.tile(np.array([-math.inf, math.inf]), (len(inputs), 1))
    for k, pair in raw.items():
        key = f"input_bounds.{k}"
        if k not in inputs:
            raise SpecError(path, key, f"unknown input; inputs: {', '.join(inputs)}")
        if not isinstance(pair, list) or len(pair) != 2:
            raise SpecError(path, key, f"expected [lo, hi], got {shown(pair)}")
        for j, e in enumerate(pair):
            if isinstance(e, float) and not math.isfinite(e):
                raise SpecError(path, key, f"bound {shown(e)} is not a finite number (leave the input out "
                                "of input_bounds for no limit)")
            out[inputs.index(k), j] = _stated(e, exact, uncertain, path, key, Toward.UP if j == 0 else Toward.DOWN)
        lo, hi = out[inputs.index(k)]
        if not lo < hi:
            raise SpecError(path, key, f"empty or inverted interval [{lo}, {hi}]")
        u = float(u_star[inputs.index(k)])
        if not lo < u < hi:
            raise SpecError(path, key, f"the equilibrium input u* = {u:.6g} is not strictly inside [{lo}, {hi}]: "
                            "no neighbourhood of x* can be held within the limits")
    finite = np.isfinite(out)
    out[finite] += (np.abs(out) * 2.0**-50 * np.array([1.0, -1.0]))[finite]
    return out


def _disturbance(raw: Any, n: int, exact: dict, path: str, uncertain: dict) -> dict | None:
    """disturbance: {matrix: E (n rows of q entries), bound: w}: xdot = f + g u + E w, |w|_2 <= w.
    E is enclosed (its interval enters the gain; "matrix" holds the nearest floats, for rollouts)
    and w is rounded upwards: the tube then covers every disturbance the file allows."""
    if raw is None:
        return None
    if not isinstance(raw, dict):
        raise SpecError(path, "disturbance", f"expected a mapping {{matrix: [[...]], bound: w}}, got {shown(raw)}")
    for k in raw:
        if k not in ("matrix", "bound"):
            raise SpecError(path, f"disturbance.{k}", "unknown key; allowed: matrix, bound")
    for k in ("matrix", "bound"):
        if k not in raw:
            raise SpecError(path, f"disturbance.{k}", "missing required key")
    E = raw["matrix"]
    if not isinstance(E, list) or len(E) != n or not all(isinstance(r, list) and r for r in E) or \
            len({len(r) for r in E}) != 1:
        raise SpecError(path, "disturbance.matrix", f"expected {n} rows (one per state) of equally many entries, "
                        f"got {shown(E)}")
    keys = [[f"disturbance.matrix[{i}][{j}]" for j in range(len(row))] for i, row in enumerate(E)]
    for row, row_keys in zip(E, keys):
        for e, key in zip(row, row_keys):
            _refuse_uncertain_names(e, uncertain, path, key)
    read = np.array([[enclosure(e, exact, path, key) for e, key in zip(row, row_keys)] for row, row_keys in zip(E, keys)])
    w = raw["bound"]
    _refuse_uncertain_names(w, uncertain, path, "disturbance.bound")
    bound = value(w, exact, path, "disturbance.bound")
    if negative(bound):
        raise SpecError(path, "disturbance.bound", f"must be non-negative, got {shown(w)}")
    return {"matrix": read[..., 1].copy(), "enclosure": (read[..., 0].copy(), read[..., 2].copy()),
            "bound": rounded(bound, Toward.UP)}


def _settings(data: dict, n: int, m: int, domain: np.ndarray, kernel: np.ndarray, path: str):
    """The certificate, controller and train sections, checked against the system."""
    certificate = build_config(CertificateConfig, data.get("certificate"), path, "certificate")
    controller = build_config(ControllerConfig, data.get("controller"), path, "controller")
    train = build_config(TrainConfig, data.get("train"), path, "train")
    why = metric_kinds.kind(certificate.metric).check_system(kernel)
    if why is not None:
        raise SpecError(path, "certificate.metric", why)
    if certificate.metric_width > MAX_WIDTH:
        raise SpecError(path, "certificate.metric_width", f"{certificate.metric_width} is over the limit {MAX_WIDTH}")
    if controller.lqr:
        for k in controller.lqr:
            if k not in ("Q", "R"):
                raise SpecError(path, f"controller.lqr.{k}", "unknown key; allowed: Q, R")
        controller = dataclasses.replace(controller, lqr=_lqr_weights(controller.lqr, n, m, path))
    return certificate, controller, train


def _left_kernel(g: np.ndarray) -> np.ndarray:
    """Orthonormal basis V of Ker(g^T) (V^T g = 0), shape (n, n - m).

    When g has exactly n - m zero rows (and so full rank m on the others), Ker(g^T) is
    spanned by the unit vectors of those rows: V is then exact, V^T g = 0 with no
    round-off, and Mdot needs no allowance for u (bounds.kernel_residual). Otherwise the
    SVD's basis, whose V^T g of order 1e-16 |g| the bounds account for."""
    n, m = g.shape
    u, sv, _ = np.linalg.svd(g, full_matrices=True)
    zero_rows = np.flatnonzero(~g.any(axis=1))
    if zero_rows.size == n - m and m > 0 and sv.size == m and sv[-1] > 1e-12 * sv[0]:
        return np.eye(n)[:, zero_rows].copy()
    return u[:, m:].copy()


def read_system_text(path: str | Path) -> str:
    """A system file's text, or the SpecError that names it."""
    p = Path(path)
    try:
        return p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise SpecError(str(p), "(file)", "no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise SpecError(str(p), "(file)", f"cannot read: {exc}") from None


def load_system(path: str | Path) -> SystemSpec:
    """Read and validate a system file."""
    return loads_system(read_system_text(path), str(path))
