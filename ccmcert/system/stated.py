"""Every number a system file states, read at its exact value and rounded the way that keeps the
claim sound, in one place (docs/systems.md, "Numbers").

The YAML is read with `load_yaml`, which keeps each float's decimal as written (`Stated`), and
written back (a --rho override) with `dump_yaml`, which writes those decimals again; an
expression's literals and integers keep their values too (ccmcert.system.expressions). `number`
evaluates a field exactly (ccmcert.system.exact: a Fraction, or a rigorous enclosure within three
floats) and rounds it to a float64 in the field's direction; a value that cannot be resolved,
is not finite or is not a constant is a SpecError naming the file, the key and the value.
Nothing is ever folded in float64 first. YAML 1.1 reads 017 as octal (15) and 1e-6 (no dot) as
a string, which the fields that take expressions read as the number it spells.

The directions, by what each field means to a claim:

| field | rounding |
|---|---|
| domain bounds | outward (`DOWN` the lower, `UP` the upper): the certificate covers the file's X |
| input bounds | inward: u(x) is certified within the file's limits |
| disturbance bound | `UP`: the tube covers every disturbance the file allows |
| disturbance matrix | enclosed (`enclosure`): its interval, not a point, enters the gain |
| uncertain parameter ranges | outward: the claim covers the file's box |
| x*, u*, exact parameters | `NEAREST`, with x*'s and u*'s enclosures carried into the residual |
| certificate.rho | `UP`: contraction at a faster rate implies the file's |
"""

from __future__ import annotations

import math
import sys
from enum import Enum
from fractions import Fraction
from typing import Any

import casadi as ca
import yaml

from ccmcert.errors import SpecError, shown
from ccmcert.system.exact import Interval, endpoints, exact_value
from ccmcert.system.expressions import Stated, parse_expr

_MAX = Fraction(sys.float_info.max)


class Toward(Enum):
    DOWN = "down"        # the largest float64 <= the value
    UP = "up"            # the smallest float64 >= the value
    NEAREST = "nearest"  # the float64 nearest the value (a number of the model: f and g use the same)


# ------------------------------------------------------------------------- YAML


class _Loader(yaml.SafeLoader):
    """yaml.SafeLoader whose finite floats are `Stated`: the float and the decimal as written."""


def _stated_float(loader: yaml.SafeLoader, node: yaml.ScalarNode) -> float:
    """PyYAML's float, and the exact value of the same text, read the way PyYAML reads it (one
    sign, underscores dropped, base 60 with ':'); a text the two read differently is refused."""
    raw = str(loader.construct_scalar(node))
    try:
        value = loader.construct_yaml_float(node)
        if not math.isfinite(value):
            return value
        text = raw.replace("_", "").lower()
        sign = -1 if text[:1] == "-" else 1
        text = text[1:] if text[:1] in "+-" else text
        exact = Fraction(0)
        for part in text.split(":"):  # YAML 1.1 base 60: 190:20:30.15
            exact = 60 * exact + Fraction(part)
        exact = sign * exact
    except (ValueError, ZeroDivisionError):
        exact, value = None, None
    if exact is None or float(exact) != value:
        raise yaml.constructor.ConstructorError(None, None, f"{raw!r} is not a number this reader can take exactly",
                                                node.start_mark)
    return Stated(value, exact, raw)


_Loader.add_constructor("tag:yaml.org,2002:float", _stated_float)


class _Dumper(yaml.SafeDumper):
    """yaml.SafeDumper that writes a `Stated` float as the text it was read from."""


def _stated_text(dumper: yaml.SafeDumper, v: Stated) -> yaml.ScalarNode:
    if v.text is None:  # made from an expression's literal: its exact decimal is not kept as text
        return dumper.represent_float(float(v))
    return dumper.represent_scalar("tag:yaml.org,2002:float", v.text)


_Dumper.add_representer(Stated, _stated_text)


def load_yaml(text: str) -> Any:
    """yaml.safe_load with the floats' decimals kept (`Stated`)."""
    return yaml.load(text, Loader=_Loader)  # noqa: S506 (a SafeLoader subclass: no tag builds objects)


def dump_yaml(data: Any) -> str:
    """yaml.safe_dump that writes each `Stated` number as the file wrote it (nothing folded)."""
    return yaml.dump(data, Dumper=_Dumper, sort_keys=False)


# ------------------------------------------------------------------- rounding


def rounded(value: Fraction | Interval, toward: Toward) -> float:
    """`value` as a float64 in the direction `toward`: a Fraction exactly; an enclosure
    (ccmcert.system.exact) from its lower end down, its upper end up, or its midpoint to the nearest."""
    if isinstance(value, Fraction):
        return _round(value, toward)
    lo, hi = endpoints(value)
    if toward is Toward.DOWN:
        return _round(lo, toward)
    if toward is Toward.UP:
        return _round(hi, toward)
    return _round((lo + hi) / 2, toward)


def _round(q: Fraction, toward: Toward) -> float:
    v = float(q)  # correctly rounded
    if toward is Toward.UP and Fraction(v) < q:
        v = math.nextafter(v, math.inf)
    elif toward is Toward.DOWN and Fraction(v) > q:
        v = math.nextafter(v, -math.inf)
    return v


def _model_values(exact: dict) -> dict:
    """The parameters as the CasADi constants f and g are built from (their nearest floats)."""
    return {p: ca.SX(rounded(v, Toward.NEAREST)) for p, v in exact.items()}


def value(raw: Any, exact: dict, path: str, key: str) -> Fraction | Interval:
    """The exact value of a constant field (a number or an expression of the parameters, whose
    exact values `exact` holds). Named errors first (an unknown symbol, a state, an undefined
    value), then the value, which must be finite in float64's range."""
    if isinstance(raw, float) and not math.isfinite(raw):
        raise SpecError(path, key, f"{shown(raw)} is not a finite number")
    expr = parse_expr(raw, _model_values(exact), path, key)
    if not expr.is_constant():
        raise SpecError(path, key, f"must be a constant, got {expr}")
    v = exact_value(raw, exact, path, key)
    if not all(abs(e) <= _MAX for e in ((v,) if isinstance(v, Fraction) else endpoints(v))):
        raise SpecError(path, key, f"{shown(raw)} is out of the range of float64")
    return v


def negative(v: Fraction | Interval) -> bool:
    """Whether a value may be below 0 (an enclosure: its lower end)."""
    return (v if isinstance(v, Fraction) else endpoints(v)[0]) < 0


def number(raw: Any, exact: dict, path: str, key: str, toward: Toward, infinite: bool = False) -> float:
    """A field's value rounded `toward` (module docstring); `infinite`: .inf and -.inf allowed."""
    if infinite and isinstance(raw, float) and math.isinf(raw):
        return raw
    if isinstance(raw, float) and math.isnan(raw):
        raise SpecError(path, key, f"{shown(raw)} is NaN")
    return rounded(value(raw, exact, path, key), toward)


def enclosure(raw: Any, exact: dict, path: str, key: str) -> tuple[float, float, float]:
    """The floats just below, nearest and just above a field's exact value (one float, thrice,
    where the value is a float)."""
    v = value(raw, exact, path, key)
    return rounded(v, Toward.DOWN), rounded(v, Toward.NEAREST), rounded(v, Toward.UP)


def setting(raw: int | float | str, toward: Toward) -> float:
    """A number of a settings section that build_config has taken as a finite number (a YAML
    number, or a string such as 3e-1 that YAML 1.1 leaves unread), from its decimal, rounded."""
    if isinstance(raw, str):
        return rounded(Fraction(raw.strip().replace("_", "")), toward)
    return rounded(raw.exact if isinstance(raw, Stated) else Fraction(raw), toward)
