"""Every number a system file states, read at its exact value and rounded the way that keeps the
claim sound, in one place (docs/systems.md, "Numbers").

The YAML is read with `LOADER`, which keeps each float's decimal as written (`Stated`); an
expression's literals keep theirs too (ccmcert.expressions). `number` evaluates a field exactly
(rational arithmetic, or mpmath at two precisions that must agree) and rounds it to a float64 in
the field's direction; a value that cannot be resolved, is not finite or is not a constant is a
SpecError naming the file, the key and the value. Nothing is ever folded in float64 first.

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
import mpmath
import yaml

from .errors import SpecError, shown
from .expressions import Stated, exact_constant, parse_expr


_MAX = Fraction(sys.float_info.max)


class Toward(Enum):
    DOWN = "down"        # the largest float64 <= the value
    UP = "up"            # the smallest float64 >= the value
    NEAREST = "nearest"  # the float64 nearest the value (a number of the model: f and g use the same)


# ------------------------------------------------------------------------- YAML


class _Loader(yaml.SafeLoader):
    """yaml.SafeLoader whose finite floats are `Stated`: the float and the decimal as written."""


def _stated_float(loader: yaml.SafeLoader, node: yaml.ScalarNode) -> float:
    value = loader.construct_yaml_float(node)
    if not math.isfinite(value):
        return value
    text = str(loader.construct_scalar(node)).replace("_", "").lower()
    sign = -1 if text.startswith("-") else 1
    text = text.lstrip("+-")
    if ":" in text:  # YAML 1.1 base 60: 190:20:30.15
        exact = Fraction(0)
        for part in text.split(":"):
            exact = 60 * exact + Fraction(part)
    else:
        exact = Fraction(text)
    return Stated(value, sign * exact)


_Loader.add_constructor("tag:yaml.org,2002:float", _stated_float)
LOADER = _Loader


def load_yaml(text: str) -> Any:
    """yaml.safe_load with the floats' decimals kept (`Stated`)."""
    return yaml.load(text, Loader=LOADER)  # noqa: S506 (a SafeLoader subclass: no tag builds objects)


# ------------------------------------------------------------------- rounding


def rounded(value: Fraction | mpmath.mpf, toward: Toward) -> float:
    """`value` as a float64 in the direction `toward`. A Fraction is exact; an mpf (a value with a
    transcendental function, accurate far beyond 1e-40) is first moved 1e-100 of itself outward
    in that direction, so that the float lands on the right side of the true value."""
    if isinstance(value, Fraction):
        v = float(value)  # correctly rounded
        exact, cmp = value, Fraction
    else:
        with mpmath.workdps(240):
            nudge = abs(value) * mpmath.mpf(10) ** -100
            exact = value + nudge if toward is Toward.UP else value - nudge if toward is Toward.DOWN else value
            v = float(exact)
        cmp = mpmath.mpf
    if toward is Toward.UP and cmp(v) < exact:
        v = math.nextafter(v, math.inf)
    elif toward is Toward.DOWN and cmp(v) > exact:
        v = math.nextafter(v, -math.inf)
    return v


def _model_values(exact: dict) -> dict:
    """The parameters as the CasADi constants f and g are built from (their nearest floats)."""
    return {p: ca.SX(rounded(v, Toward.NEAREST) if not isinstance(v, float) else v) for p, v in exact.items()}


def value(raw: Any, exact: dict, path: str, key: str) -> Fraction | mpmath.mpf:
    """The exact value of a constant field (a number or an expression of the parameters, whose
    exact values `exact` holds). Named errors first (an unknown symbol, a state, an undefined
    value), then the value, which must be finite in float64's range."""
    if isinstance(raw, float) and not math.isfinite(raw):
        raise SpecError(path, key, f"{shown(raw)} is not a finite number")
    expr = parse_expr(raw, _model_values(exact), path, key)
    if not expr.is_constant():
        raise SpecError(path, key, f"must be a constant, got {expr}")
    v = exact_constant(raw, exact, path, key)
    if not _in_range(v):
        raise SpecError(path, key, f"{shown(raw)} is out of the range of float64")
    return v


def _in_range(v: Fraction | mpmath.mpf) -> bool:
    if isinstance(v, Fraction):
        return abs(v) <= _MAX
    return bool(mpmath.isfinite(v)) and abs(v) <= mpmath.mpf(sys.float_info.max)


def number(raw: Any, exact: dict, path: str, key: str, toward: Toward, infinite: bool = False) -> float:
    """A field's value rounded `toward` (module docstring); `infinite`: .inf and -.inf allowed."""
    if infinite and isinstance(raw, float) and math.isinf(raw):
        return raw
    if isinstance(raw, float) and math.isnan(raw):
        raise SpecError(path, key, f"{shown(raw)} is NaN")
    return rounded(value(raw, exact, path, key), toward)


def enclosure(raw: Any, exact: dict, path: str, key: str) -> tuple[float, float]:
    """The floats just below and just above a field's exact value (equal where it is a float)."""
    v = value(raw, exact, path, key)
    return rounded(v, Toward.DOWN), rounded(v, Toward.UP)


def setting(raw: int | float | str, toward: Toward) -> float:
    """A number of a settings section that build_config has taken as a finite number (a YAML
    number, or a string such as 1e-6 that YAML 1.1 leaves unread), from its decimal, rounded."""
    if isinstance(raw, str):
        return rounded(Fraction(raw.strip().replace("_", "")), toward)
    return rounded(raw.exact if isinstance(raw, Stated) else Fraction(raw), toward)
