"""The exact value of a constant expression of a system file, for ccmcert.system.stated to round.

Its numbers are the decimals the file wrote (expressions.Stated) and its integers themselves,
pi and e the real constants. Where the expression uses + - * / and integer powers only, the
value is a Fraction: exact. Otherwise it is an enclosure by interval arithmetic at PRECISIONS
digits in turn, the first that pins the value between at most three consecutive float64
numbers; one that no precision pins (a pole, a logarithm of a non-positive number, a value out
of float64's range) is refused with the file, the key and the value. A cancellation to exactly
0 is pinned to [-5e-324, 5e-324]. A point evaluation at high precision is not enough: it can
lose a small term entirely and agree with itself at two precisions ((exp(1e-300) - 1) * 1e300 is
1, not 0).

The arithmetic (+ - * /, integer powers) is mpmath.iv's, outward-rounded. Its elementary
functions are not trusted: mpmath.iv.exp and iv.log round a point value computed with a few
guard bits, which an independent review found to miss the true value by about 1e-70 at 60
digits (cosh(2**-120) enclosed as [1, 1]). So every function is evaluated here: the monotone
ones (exp, log, sqrt, sinh, tanh, atan, asin; acos, decreasing; cosh on each side of 0) at
their end points with mpmath at 30 more digits, atan2(y, x) at the corners of the box of its
two arguments (off its cut x <= 0, y = 0), and sin, cos and tan by mpmath.iv; every result is
then widened by 10^-(digits - 5) of its magnitude (mpmath's functions are accurate to a few
units of the working precision: the slack is 10^35 of them), and, for the functions with a
zero (log, sqrt, sinh, tanh, atan, asin, acos, atan2, sin, cos, tan), by 10^-(digits - 5)
times (1 + |argument|) in absolute terms (for atan2, the largest end point of the two). asin
and acos of an argument not within [-1, 1] are refused.
"""

from __future__ import annotations

import ast
import math
from fractions import Fraction
from typing import Any

import mpmath
from mpmath import iv

from ccmcert.errors import SpecError, shown
from ccmcert.system.expressions import literal_value, parse_tree

PRECISIONS = (60, 300, 1500)  # decimal digits of the interval evaluations, tried in turn
MAX_POWER_BITS = 1 << 15      # an exact power whose numerator or denominator would be longer is enclosed instead
Interval = mpmath.ctx_iv.ivmpf
_OPS = {ast.Add: lambda a, b: a + b, ast.Sub: lambda a, b: a - b, ast.Mult: lambda a, b: a * b,
        ast.Div: lambda a, b: a / b}  # on Fractions (exact) and on mpmath.iv intervals (outward-rounded)


class _Unresolved(Exception):
    """The enclosure at this precision is not a finite real interval."""


def exact_value(text: Any, params: dict, path: str, key: str) -> Fraction | Interval:
    """The value of a constant expression (module docstring): a Fraction, or an interval that
    holds the real value and lies within three consecutive floats. `params` maps the exact
    parameters to their values (Fractions or intervals). The expression must already have
    parsed (parse_expr names its errors)."""
    tree = parse_tree(text, path, key)
    rational = _rational(tree, params)
    if rational is not None:
        return rational
    old, found = iv.dps, None
    try:
        for digits in PRECISIONS:
            iv.dps = digits
            try:
                found = _interval(tree, params, digits)
                if pinned(found):
                    return found
            except (_Unresolved, ZeroDivisionError, ValueError, ArithmeticError):
                found = None
    except (MemoryError, RecursionError, OverflowError):
        raise SpecError(path, key, f"{shown(_text(text))} is too large to evaluate exactly: simplify it") from None
    finally:
        iv.dps = old
    if found is None:
        what = "has no real value, or cancels too deeply to be resolved"
    elif _beyond_float64(found):
        what = "is out of the range of float64"
    else:
        what = f"cancels too deeply to be resolved (enclosed in {_shown(found)} at {PRECISIONS[-1]} digits)"
    raise SpecError(path, key, f"{shown(_text(text))} {what}: simplify it")


def endpoints(v: Interval) -> tuple[Fraction, Fraction]:
    """An interval's end points, exactly, from their raw tuples (an mpf made of one would be
    rounded to mpmath's working precision); an end point below 2^-1100 in magnitude is moved
    outward to 0 or +-2^-1100, where every float64 rounding of it is the same, so that a value
    such as exp(-1e10) never becomes a Fraction of ten billion bits."""
    lo, hi = v._mpi_
    return _fraction(lo, outward=-1), _fraction(hi, outward=1)


def pinned(v: Interval) -> bool:
    """Finite, and at most three consecutive float64 numbers from its lower end's float below to
    its upper end's float above."""
    try:
        lo, hi = endpoints(v)
    except _Unresolved:
        return False
    if abs(lo) > _MAX or abs(hi) > _MAX:
        return False
    below, above = _float_below(lo), _float_above(hi)
    return above <= math.nextafter(math.nextafter(below, math.inf), math.inf)


_MAX = Fraction(1.7976931348623157e308)
_TINY_BITS, _HUGE_BITS = -1100, 1100  # 2^-1100 is below every float64 but 0; 2^1100 above them all


def _finite(v: Interval) -> bool:
    return all(_is_finite(e) for e in v._mpi_)


def _is_finite(raw: tuple) -> bool:
    """A raw mpf tuple (sign, mantissa, exponent, bits) of a finite number: mpmath codes 0 as
    mantissa 0 with exponent 0 and the infinities and NaN as mantissa 0 with another exponent."""
    return raw[1] != 0 or raw[2] == 0


def _fraction(raw: tuple, outward: int) -> Fraction:
    """A raw mpf tuple's value, exactly; below 2^-1100 in magnitude, moved `outward` (-1: down,
    1: up) to 0 or +-2^-1100; beyond 2^1100, _Unresolved (out of float64's range anyway)."""
    if not _is_finite(raw):
        raise _Unresolved
    sign, man, exp, bits = raw
    if man == 0:
        return Fraction(0)
    if exp + bits > _HUGE_BITS:
        raise _Unresolved
    if exp + bits < _TINY_BITS:
        negative = sign == 1
        if outward > 0:
            return Fraction(0) if negative else Fraction(2) ** _TINY_BITS
        return -Fraction(2) ** _TINY_BITS if negative else Fraction(0)
    return (-1) ** sign * Fraction(man) * Fraction(2) ** exp


def _float_below(q: Fraction) -> float:
    v = float(q)
    return math.nextafter(v, -math.inf) if Fraction(v) > q else v


def _float_above(q: Fraction) -> float:
    v = float(q)
    return math.nextafter(v, math.inf) if Fraction(v) < q else v


def _beyond_float64(v: Interval) -> bool:
    """Whether the enclosure lies wholly beyond the largest float64 in magnitude."""
    lo, hi = v._mpi_
    try:
        lo_q = _fraction(lo, outward=-1) if _is_finite(lo) else None
        hi_q = _fraction(hi, outward=1) if _is_finite(hi) else None
    except _Unresolved:  # an end point beyond 2^1100
        return _sign(lo) == _sign(hi) != 0
    return (lo_q is not None and lo_q > _MAX) or (hi_q is not None and hi_q < -_MAX)


def _shown(v: Interval) -> str:
    try:
        lo, hi = endpoints(v)
    except _Unresolved:
        return "an interval beyond float64's range"
    return f"[{_fmt(lo)}, {_fmt(hi)}]"


def _fmt(q: Fraction) -> str:
    return f"{float(q):.6g}" if abs(q) <= _MAX else ("-" if q < 0 else "") + "beyond 1.8e308"


def _text(text: Any) -> str:
    return text.strip() if isinstance(text, str) else repr(text)


# ----------------------------------------------------------------- exact: + - * / and integer powers


def _rational(node: ast.AST, values: dict) -> Fraction | None:
    """The exact value of a tree of numbers (as written), names whose values are Fractions, + - * /
    and integer powers (None for anything else, a division by zero or a power too long)."""
    if isinstance(node, ast.Expression):
        return _rational(node.body, values)
    if isinstance(node, ast.Constant) and isinstance(node.value, (int, float)) and not isinstance(node.value, bool):
        return literal_value(node.value)
    if isinstance(node, ast.Name):
        v = values.get(node.id)
        return v if isinstance(v, Fraction) else None
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
        v = _rational(node.operand, values)
        return None if v is None else (-v if isinstance(node.op, ast.USub) else v)
    if isinstance(node, ast.BinOp):
        a, b = _rational(node.left, values), _rational(node.right, values)
        if a is None or b is None:
            return None
        if isinstance(node.op, ast.Pow):
            return _power(a, b)
        if isinstance(node.op, ast.Div) and b == 0:
            return None
        op = _OPS.get(type(node.op))
        return None if op is None else op(a, b)
    return None


def _power(a: Fraction, b: Fraction) -> Fraction | None:
    if b.denominator != 1 or abs(b) > 64 or (a == 0 and b < 0):
        return None
    if max(a.numerator.bit_length(), a.denominator.bit_length()) * abs(int(b)) > MAX_POWER_BITS:
        return None  # nested powers grow without bound: enclosed instead
    return a ** int(b)


# ----------------------------------------------------------------- enclosed: the rest


def _interval(node: ast.AST, values: dict, digits: int) -> Interval:
    """An enclosure of the tree's value at the current iv precision (`digits`)."""
    if isinstance(node, ast.Expression):
        return _interval(node.body, values, digits)
    if isinstance(node, ast.Constant):
        return _of(literal_value(node.value))
    if isinstance(node, ast.Name):
        if node.id in values:
            v = values[node.id]
            return _of(v) if isinstance(v, Fraction) else iv.mpf(v)
        return {"pi": iv.pi, "e": iv.e}[node.id]
    if isinstance(node, ast.UnaryOp):
        v = _interval(node.operand, values, digits)
        return -v if isinstance(node.op, ast.USub) else v
    if isinstance(node, ast.BinOp):
        a = _interval(node.left, values, digits)
        if isinstance(node.op, ast.Pow):
            return _interval_power(a, node.right, values, digits)
        b = _interval(node.right, values, digits)
        return _checked(_OPS[type(node.op)](a, b))
    args = [_interval(a, values, digits) for a in node.args]  # atan2 has two, the others one
    return _atan2(*args, digits) if node.func.id == "atan2" else _call(node.func.id, args[0], digits)


def _of(q: Fraction) -> Interval:
    return iv.mpf(q.numerator) / iv.mpf(q.denominator)


def _checked(v: Interval) -> Interval:
    if not _finite(v):
        raise _Unresolved
    return v


def _interval_power(a: Interval, exponent: ast.AST, values: dict, digits: int) -> Interval:
    k = _rational(exponent, values)
    if k is not None and k.denominator == 1:
        if k < 0 and _contains_zero(a):
            raise _Unresolved
        return _checked(a ** int(k))  # outward-rounded repeated multiplication
    if not _positive(a):
        raise _Unresolved  # a real power of a base that may be <= 0
    return _checked(_call("exp", _checked(_interval(exponent, values, digits) * _call("log", a, digits)), digits))


def _sign(raw: tuple) -> int:
    """-1, 0 or 1: the sign of a raw mpf tuple (finite or infinite)."""
    if raw[1] == 0 and raw[2] == 0:
        return 0
    return -1 if raw[0] == 1 else 1


def _contains_zero(v: Interval) -> bool:
    lo, hi = v._mpi_
    return _sign(lo) <= 0 <= _sign(hi)


def _positive(v: Interval) -> bool:
    return _sign(v._mpi_[0]) > 0


_INCREASING = {"exp": mpmath.exp, "log": mpmath.log, "sqrt": mpmath.sqrt, "sinh": mpmath.sinh,
               "tanh": mpmath.tanh, "atan": mpmath.atan, "asin": mpmath.asin}
_DECREASING = {"acos": mpmath.acos}
_ON_UNIT_INTERVAL = {"asin", "acos"}  # defined on [-1, 1] only
_WITH_A_ZERO = {"log", "sqrt", "sinh", "tanh", "atan", "asin", "acos", "atan2", "sin", "cos", "tan"}


def _precision(*args: Interval, digits: int) -> int:
    """Bits that hold the arguments' end points exactly (a parameter's may have more than this
    evaluation's) and 30 digits more than the evaluation's."""
    bits = max([e[3] for a in args for e in a._mpi_ if _is_finite(e)] + [0]) + 16
    return max(bits, int((digits + 30) * 3.33))


def _widened(name: str, f_lo, f_hi, magnitude, digits: int) -> Interval:
    """[f_lo, f_hi] widened by 10^-(digits - 5) of its magnitude and, for a function with a zero,
    by 10^-(digits - 5) (1 + magnitude of the arguments) (module docstring)."""
    rel = mpmath.mpf(10) ** -(digits - 5)
    slack = rel * (1 + magnitude) if name in _WITH_A_ZERO else 0
    out_lo, out_hi = f_lo - abs(f_lo) * rel - slack, f_hi + abs(f_hi) * rel + slack
    if name in ("exp", "cosh"):
        out_lo = max(out_lo, mpmath.mpf(0))
    if not (mpmath.isfinite(out_lo) and mpmath.isfinite(out_hi)):
        raise _Unresolved
    return iv.mpf([out_lo, out_hi])


def _call(name: str, a: Interval, digits: int) -> Interval:
    """An enclosure of name(a) (module docstring: the functions are evaluated here, then widened)."""
    if name == "log" and not _positive(a) or name == "sqrt" and _sign(a._mpi_[0]) < 0:
        raise _Unresolved
    with mpmath.workprec(_precision(a, digits=digits)):
        lo, hi = (mpmath.mpf(e) for e in a._mpi_)  # exact: no end point is rounded
        if name in _ON_UNIT_INTERVAL and not (-1 <= lo and hi <= 1):
            raise _Unresolved  # no real value beyond [-1, 1]
        if name in _INCREASING:
            f_lo, f_hi = _INCREASING[name](lo), _INCREASING[name](hi)
        elif name in _DECREASING:
            f_lo, f_hi = _DECREASING[name](hi), _DECREASING[name](lo)
        elif name == "cosh":  # decreasing to 0, increasing after
            ends = (mpmath.cosh(lo), mpmath.cosh(hi))
            f_lo, f_hi = (mpmath.mpf(1) if lo <= 0 <= hi else min(ends)), max(ends)
        else:  # sin, cos, tan: mpmath.iv finds the extrema and the poles
            r = getattr(iv, name)(a)
            if not _finite(r):
                raise _Unresolved
            f_lo, f_hi = (mpmath.mpf(e) for e in r._mpi_)
        return _widened(name, f_lo, f_hi, max(abs(lo), abs(hi)), digits)


def _atan2(y: Interval, x: Interval, digits: int) -> Interval:
    """An enclosure of atan2(y, x) over the box [x] x [y]. Off the cut {x <= 0, y = 0}, which
    holds the origin, the extrema are at the box's corners (ccmcert.arith.interval.atan2 says
    why): evaluated there, then widened. On the cut: pi where y is exactly 0 and x < 0 (the
    value, atan2(0, x) for x < 0); _Unresolved elsewhere on it (the value may lie near -pi or
    near pi, or at the origin not exist)."""
    if not (_finite(y) and _finite(x)):
        raise _Unresolved
    (y_lo, y_hi), (x_lo, x_hi) = y._mpi_, x._mpi_
    on_cut = _sign(x_lo) <= 0 and _contains_zero(y)
    if on_cut and not (_sign(y_lo) == _sign(y_hi) == 0 and _sign(x_hi) < 0):
        raise _Unresolved
    with mpmath.workprec(_precision(y, x, digits=digits)):
        ys, xs = [mpmath.mpf(e) for e in (y_lo, y_hi)], [mpmath.mpf(e) for e in (x_lo, x_hi)]  # exact
        corners = [mpmath.pi] if on_cut else [mpmath.atan2(yv, xv) for yv in ys for xv in xs]
        return _widened("atan2", min(corners), max(corners), max(abs(v) for v in ys + xs), digits)
