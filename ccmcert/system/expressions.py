"""Expressions of a system file: parsed, never evaluated as code, turned into CasADi SX, and
checked to be what the user wrote.

Allowed: numbers, the names given (states and parameters), pi, e, + - * / **, unary minus,
parentheses and the calls in FUNCTIONS (each with its ARITY of arguments); anything else is a
SpecError naming the file and key.

CasADi simplifies while it builds: `c1 * (c2 * x)` becomes `fl(c1 c2) * x`. That product can
underflow to 0 or a subnormal, or lose digits, and then the expression every enclosure works
on is not the file's (1e100*(1e308*(1e-200*(1e-200*x))) would become 0). `check_faithful`
evaluates the parsed syntax tree and the CasADi expression exactly (mpmath, 60 digits) at a
few points and refuses the entry where they differ by more than 1e-12 of the largest
intermediate value: the certificate is then about the expression the file states, with its
float64 constants.
"""

from __future__ import annotations

import ast
from fractions import Fraction
import math
from typing import Any

import casadi as ca
import mpmath

from ccmcert.system.compile import CompiledExpr
from ccmcert.errors import SpecError, shown

FUNCTIONS = {
    "sin": ca.sin, "cos": ca.cos, "tan": ca.tan, "exp": ca.exp, "log": ca.log,
    "sqrt": ca.sqrt, "tanh": ca.tanh, "sinh": ca.sinh, "cosh": ca.cosh, "atan": ca.atan,
    "asin": ca.asin, "acos": ca.acos, "atan2": ca.atan2,
}
ARITY = {"atan2": 2}  # the number of arguments of each function: 1 unless listed (atan2(y, x))
_ARGUMENTS = {1: "one argument", 2: "two arguments"}
CONSTANTS = {"pi": math.pi, "e": math.e}
MAX_EXPR_CHARS = 20_000
MAX_EXPONENT = 64  # |c| of a constant power x**c of a state-dependent base
FAITHFUL_DIGITS = 60
FAITHFUL_TOL = 1e-12
_BINOPS = {ast.Add: lambda a, b: a + b, ast.Sub: lambda a, b: a - b, ast.Mult: lambda a, b: a * b,
           ast.Div: lambda a, b: a / b, ast.Pow: lambda a, b: a**b}


class Stated(float):
    """A number as the file wrote it: the float64 nearest its decimal, which f and g use, with the
    decimal's exact value in `exact` (ccmcert.system.stated reads every other field from it) and, for a
    YAML number, its text."""

    exact: Fraction
    text: str | None

    def __new__(cls, value: float, exact: Fraction, text: str | None = None):
        obj = super().__new__(cls, value)
        obj.exact, obj.text = exact, text
        return obj


def literal_value(value: int | float) -> Fraction:
    """The exact value of a number of a file: a `Stated` decimal's, an int's, or a float's own."""
    return value.exact if isinstance(value, Stated) else Fraction(value)


def _stated_literals(tree: ast.AST, src: str) -> ast.AST:
    """The float literals of an expression's text as `Stated` numbers (their decimals exact)."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and type(node.value) is float and math.isfinite(node.value):
            segment = ast.get_source_segment(src, node)
            try:
                node.value = Stated(node.value, Fraction(segment.replace("_", "")))
            except (AttributeError, ValueError):  # no segment: the float itself is what was written
                pass
    return tree


def parse_tree(text: Any, path: str, key: str) -> ast.AST:
    """The syntax tree of one expression (a YAML number or string)."""
    if isinstance(text, bool) or text is None:
        raise SpecError(path, key, f"expected a number or an expression, got {shown(text)}")
    if isinstance(text, (int, float)):
        try:
            value = float(text)
        except OverflowError:
            raise SpecError(path, key, f"number {shown(text)} is too large") from None
        if not math.isfinite(value):
            raise SpecError(path, key, f"value {shown(text)} is not finite")
        return ast.Expression(ast.Constant(text if isinstance(text, (Stated, int)) else value))  # as written
    if not isinstance(text, str):
        raise SpecError(path, key, f"expected a number or an expression, got {type(text).__name__} {shown(text)}")
    src = text.strip()
    if not src:
        raise SpecError(path, key, "empty expression")
    if len(src) > MAX_EXPR_CHARS:
        raise SpecError(path, key, f"expression of {len(src)} characters is longer than the limit {MAX_EXPR_CHARS}")
    try:
        return _stated_literals(ast.parse(src, mode="eval"), src)
    except SyntaxError as exc:
        raise SpecError(path, key, f"cannot parse expression {shown(src)}: {exc.msg}") from None
    except (RecursionError, MemoryError, ValueError) as exc:
        raise SpecError(path, key, f"cannot parse expression {shown(src)}: {type(exc).__name__}") from None


class _Builder:
    """The whitelist walk from a syntax tree to CasADi SX."""

    def __init__(self, names: dict, path: str, key: str, src: str):
        self.names, self.path, self.key, self.src = names, path, key, src

    def error(self, message: str) -> SpecError:
        return SpecError(self.path, self.key, message)

    def finite(self, v: ca.SX, node: ast.AST) -> ca.SX:
        # CasADi folds constant sub-expressions: 10**400 or exp(1000) become inf here.
        if v.is_constant() and not math.isfinite(float(ca.evalf(v))):
            raise self.error(f"{shown(ast.unparse(node))} in {shown(self.src)} evaluates to "
                             f"{float(ca.evalf(v))}, out of the range of float64")
        return v

    def power(self, base: ca.SX, exponent: ca.SX, node: ast.AST) -> ca.SX:
        if exponent.is_constant() and not base.is_constant() and abs(float(ca.evalf(exponent))) > MAX_EXPONENT:
            raise self.error(f"exponent {float(ca.evalf(exponent)):g} in {shown(ast.unparse(node))} is out of "
                             f"range: constant powers of the states are limited to |c| <= {MAX_EXPONENT}")
        return base**exponent

    def constant(self, node: ast.Constant) -> ca.SX:
        if isinstance(node.value, bool) or not isinstance(node.value, (int, float)):
            raise self.error(f"constant {shown(node.value)} in {shown(self.src)} is not a number")
        try:
            value = float(node.value)
        except OverflowError:
            raise self.error(f"number {shown(node.value)} in {shown(self.src)} is too large") from None
        if not math.isfinite(value):
            raise self.error(f"number {shown(node.value)} in {shown(self.src)} is not finite")
        return ca.SX(value)

    def name(self, node: ast.Name) -> ca.SX:
        if node.id in self.names:
            return self.names[node.id]
        if node.id in CONSTANTS:
            return ca.SX(CONSTANTS[node.id])
        known = sorted(set(self.names) | set(CONSTANTS))
        raise self.error(f"unknown symbol {shown(node.id)} in {shown(self.src)}; known: {', '.join(known)}")

    def call(self, node: ast.Call) -> ca.SX:
        fname = node.func.id if isinstance(node.func, ast.Name) else None
        if fname not in FUNCTIONS:
            fn_text = fname if fname else ast.unparse(node.func)
            raise self.error(f"function {shown(fn_text)} is not allowed in {shown(self.src)}; "
                             f"allowed: {', '.join(FUNCTIONS)}")
        arity = ARITY.get(fname, 1)
        if node.keywords or len(node.args) != arity:
            raise self.error(f"{fname}() takes exactly {_ARGUMENTS[arity]} in {shown(self.src)}")
        args = [self.build(a) for a in node.args]
        if fname == "atan2" and all(a.is_constant() and float(ca.evalf(a)) == 0 for a in args):
            # CasADi folds it to 0; it has no value (no enclosure sees a folded constant)
            raise self.error(f"{shown(ast.unparse(node))} in {shown(self.src)} is atan2(0, 0), which is undefined")
        return self.finite(FUNCTIONS[fname](*args), node)

    def build(self, node: ast.AST) -> ca.SX:
        if isinstance(node, ast.Expression):
            return self.build(node.body)
        if isinstance(node, ast.Constant):
            return self.constant(node)
        if isinstance(node, ast.Name):
            return self.name(node)
        if isinstance(node, ast.BinOp):
            op = _BINOPS.get(type(node.op))
            if op is None:
                hint = " (use ** for powers)" if isinstance(node.op, ast.BitXor) else ""
                raise self.error(f"operator {type(node.op).__name__} is not allowed in {shown(self.src)}{hint}")
            left, right = self.build(node.left), self.build(node.right)
            value = self.power(left, right, node) if isinstance(node.op, ast.Pow) else op(left, right)
            return self.finite(value, node)
        if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
            v = self.build(node.operand)
            return -v if isinstance(node.op, ast.USub) else v
        if isinstance(node, ast.Call):
            return self.call(node)
        if isinstance(node, ast.Attribute):
            raise self.error(f"attribute access {shown(ast.unparse(node))} is not allowed in {shown(self.src)}")
        raise self.error(f"{type(node).__name__} is not allowed in {shown(self.src)}")


def _source(text: Any) -> str:
    return text.strip() if isinstance(text, str) else repr(text)


def build(tree: ast.AST, names: dict[str, Any], path: str, key: str, text: Any = "") -> ca.SX:
    """CasADi SX of a parsed expression; the names map to SX symbols or constants."""
    try:
        return _Builder(names, path, key, _source(text)).build(tree)
    except RecursionError:
        raise SpecError(path, key, f"expression {shown(_source(text))} is nested too deeply") from None


def parse_expr(text: Any, names: dict[str, Any], path: str, key: str) -> ca.SX:
    """Parse one expression (a YAML number or string) into CasADi SX (module docstring)."""
    return build(parse_tree(text, path, key), names, path, key, text)


# ----------------------------------------------------- the faithfulness check


_MP_FUNCTIONS = {"sin": mpmath.sin, "cos": mpmath.cos, "tan": mpmath.tan, "exp": mpmath.exp, "log": mpmath.log,
                 "sqrt": mpmath.sqrt, "tanh": mpmath.tanh, "sinh": mpmath.sinh, "cosh": mpmath.cosh,
                 "atan": mpmath.atan, "asin": mpmath.asin, "acos": mpmath.acos, "atan2": mpmath.atan2}


class _Undefined(Exception):
    pass


def _exact(node: ast.AST, values: dict, states: frozenset, peak: list) -> tuple[mpmath.mpf, bool]:
    """The tree's value at the current mpmath precision, every constant the float64 the parser
    makes of it (as f and g use it), and whether it depends on the states; the largest magnitude of a sub-expression
    that does goes to peak[0] (the scale at which the folding must be exact). _Undefined where a
    real result does not exist."""
    if isinstance(node, ast.Expression):
        return _exact(node.body, values, states, peak)
    dep = False
    if isinstance(node, ast.Constant):
        v = mpmath.mpf(float(node.value))
    elif isinstance(node, ast.Name):
        v, dep = (values[node.id] if node.id in values else mpmath.mpf(CONSTANTS[node.id])), node.id in states
    elif isinstance(node, ast.UnaryOp):
        v, dep = _exact(node.operand, values, states, peak)
        v = -v if isinstance(node.op, ast.USub) else v
    elif isinstance(node, ast.BinOp):
        (a, da), (b, db) = _exact(node.left, values, states, peak), _exact(node.right, values, states, peak)
        if isinstance(node.op, ast.Div) and b == 0:
            raise _Undefined
        if isinstance(node.op, ast.Pow) and ((a < 0 and not mpmath.isint(b)) or (a == 0 and b < 0)):
            raise _Undefined
        v, dep = _BINOPS[type(node.op)](a, b), da or db
    else:  # a call: the builder admitted only FUNCTIONS, each with its ARITY
        args = [_exact(a, values, states, peak) for a in node.args]
        a, dep = args[0][0], any(d for _, d in args)
        name = node.func.id
        if (name == "log" and a <= 0) or (name == "sqrt" and a < 0) or (name in ("asin", "acos") and abs(a) > 1):
            raise _Undefined
        if name == "atan2" and a == 0 and args[1][0] == 0:  # atan2(0, 0)
            raise _Undefined
        v = _MP_FUNCTIONS[name](*[value for value, _ in args])
    if not isinstance(v, mpmath.mpf) or not mpmath.isfinite(v):
        raise _Undefined
    if dep:
        peak[0] = max(peak[0], abs(v))
    return v, dep


def check_faithful(tree: ast.AST, expr: ca.SX, x: ca.SX, states: tuple, params: dict, points: list,
                   path: str, key: str, text: Any = "") -> None:
    """Refuse the entry where CasADi's expression differs from the file's at one of the points
    (module docstring); points where either is undefined are skipped."""
    compiled = CompiledExpr(expr, x, f"{path}: {key}")
    with mpmath.workdps(FAITHFUL_DIGITS):
        base = {p: mpmath.mpf(v) for p, v in params.items()}
        for pt in points:
            values = {**base, **{s: mpmath.mpf(float(v)) for s, v in zip(states, pt)}}
            peak = [mpmath.mpf(0)]
            try:
                want, _ = _exact(tree, values, frozenset(states), peak)
            except _Undefined:
                continue
            got = compiled.exact([values[s] for s in states])[0]
            if got is None or abs(got - want) > FAITHFUL_TOL * max(peak[0], abs(want)):
                where = f" at {shown(dict(zip(states, [float(v) for v in pt])))}" if states else ""
                folded = "is undefined (a constant overflowed)" if got is None else f"gives {mpmath.nstr(got, 6)}"
                raise SpecError(path, key, f"{shown(_source(text))} loses its value when CasADi folds its constants "
                                f"({mpmath.nstr(want, 6)}{where}, where the folded expression {folded}): products "
                                "of its constants over- or underflow float64; rescale them")
