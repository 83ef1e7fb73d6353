"""CasADi expression graph -> batched float64 torch evaluator and interval evaluator.

A CasADi SX function is a straight-line program ("algorithm") of elementary
operations. `CompiledExpr` walks that program once per call, applying either the
torch rule or the interval rule of each operation from the single table `OPS`.
An operation not in the table raises `UnsupportedOpError` when the expression is
compiled, never when it is evaluated: there is no fallback that could be unsound.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import casadi as ca
import mpmath
import torch

from ccmcert.arith import interval as iv
from ccmcert.errors import UnsupportedOpError
from ccmcert.arith.interval import Interval

Tensor = torch.Tensor


@dataclass(frozen=True)
class OpRule:
    name: str
    arity: int
    torch: Callable
    interval: Callable
    exact: Callable  # on mpmath numbers at high precision; None where undefined (ccmcert.system.expressions)


def _defined(fn):
    """An exact rule that is None where any argument is, or where the real result does not exist."""
    def rule(*args):
        if any(a is None for a in args):
            return None
        try:
            v = fn(*args)
        except (ZeroDivisionError, ValueError, OverflowError):
            return None
        return v if isinstance(v, mpmath.mpf) and mpmath.isfinite(v) else None
    return rule


def _mp_div(a, b):
    return None if b == 0 else a / b


def _mp_pow(a, b):
    if a < 0 and not mpmath.isint(b):
        return None
    if a == 0 and b < 0:
        return None
    return mpmath.power(a, b)


def _mp_log(a):
    return None if a <= 0 else mpmath.log(a)


def _mp_sqrt(a):
    return None if a < 0 else mpmath.sqrt(a)


def _mp_sign(a):
    return mpmath.mpf(mpmath.sign(a))


def _ivl_constpow(a: Interval, c: Interval) -> Interval:
    # The exponent of OP_CONSTPOW is a constant: a point interval.
    return iv.powc(a, float(c.lo.flatten()[0]))


def _t_inv(a):
    return 1.0 / a


# The one table of supported operations: CasADi op code -> (torch rule, interval rule, exact rule).
OPS: dict[int, OpRule] = {
    ca.OP_ADD: OpRule("add", 2, torch.add, iv.add, _defined(lambda a, b: a + b)),
    ca.OP_SUB: OpRule("sub", 2, torch.sub, iv.sub, _defined(lambda a, b: a - b)),
    ca.OP_MUL: OpRule("mul", 2, torch.mul, iv.mul, _defined(lambda a, b: a * b)),
    ca.OP_DIV: OpRule("div", 2, torch.div, iv.div, _defined(_mp_div)),
    ca.OP_NEG: OpRule("neg", 1, torch.neg, iv.neg, _defined(lambda a: -a)),
    ca.OP_SQ: OpRule("sq", 1, torch.square, iv.sq, _defined(lambda a: a * a)),
    ca.OP_TWICE: OpRule("twice", 1, lambda a: 2.0 * a, lambda a: iv.scale(2.0, a), _defined(lambda a: 2 * a)),
    ca.OP_INV: OpRule("inv", 1, _t_inv, iv.inv, _defined(lambda a: _mp_div(mpmath.mpf(1), a))),
    ca.OP_CONSTPOW: OpRule("constpow", 2, torch.pow, _ivl_constpow, _defined(_mp_pow)),
    ca.OP_POW: OpRule("pow", 2, torch.pow, iv.pow_, _defined(_mp_pow)),
    ca.OP_SQRT: OpRule("sqrt", 1, torch.sqrt, iv.sqrt, _defined(_mp_sqrt)),
    ca.OP_EXP: OpRule("exp", 1, torch.exp, iv.exp, _defined(mpmath.exp)),
    ca.OP_LOG: OpRule("log", 1, torch.log, iv.log, _defined(_mp_log)),
    ca.OP_SIN: OpRule("sin", 1, torch.sin, iv.sin, _defined(mpmath.sin)),
    ca.OP_COS: OpRule("cos", 1, torch.cos, iv.cos, _defined(mpmath.cos)),
    ca.OP_TAN: OpRule("tan", 1, torch.tan, iv.tan, _defined(mpmath.tan)),
    ca.OP_TANH: OpRule("tanh", 1, torch.tanh, iv.tanh, _defined(mpmath.tanh)),
    ca.OP_SINH: OpRule("sinh", 1, torch.sinh, iv.sinh, _defined(mpmath.sinh)),
    ca.OP_COSH: OpRule("cosh", 1, torch.cosh, iv.cosh, _defined(mpmath.cosh)),
    ca.OP_ATAN: OpRule("atan", 1, torch.atan, iv.atan, _defined(mpmath.atan)),
    ca.OP_FABS: OpRule("fabs", 1, torch.abs, iv.fabs, _defined(abs)),
    ca.OP_SIGN: OpRule("sign", 1, torch.sign, iv.sign, _defined(_mp_sign)),
}

_OP_NAMES = {getattr(ca, n): n for n in dir(ca) if n.startswith("OP_")}
_ZERO = object()


class CompiledExpr:
    """A dense CasADi SX matrix expression of the symbols `x` (n,), compiled.

    `__call__(x)` with x of shape (B, n) returns (B, rows, cols) float64;
    `interval(box)` with box.lo, box.hi of shape (B, n) returns an Interval of
    shape (B, rows, cols) enclosing the expression over each box.
    """

    def __init__(self, expr: ca.SX, x: ca.SX, name: str = "expr"):
        expr = ca.densify(expr)
        self.rows, self.cols = expr.shape
        self.n = x.numel()
        fn = ca.Function("expr", [x], [expr])
        self._program: list[tuple] = []
        for k in range(fn.n_instructions()):
            op = fn.instruction_id(k)
            out = fn.instruction_output(k)
            ins = fn.instruction_input(k)
            if op == ca.OP_INPUT:
                self._program.append(("in", out[0], ins[1]))
            elif op == ca.OP_OUTPUT:
                self._program.append(("out", ins[0], out[1]))
            elif op == ca.OP_CONST:
                self._program.append(("const", out[0], float(fn.instruction_constant(k))))
            elif op == ca.OP_ASSIGN:
                self._program.append(("assign", out[0], ins[0]))
            elif op in OPS:
                rule = OPS[op]
                self._program.append(("op", out[0], rule, tuple(ins[: rule.arity])))
            else:
                raise UnsupportedOpError(
                    f"{name}: operation {_OP_NAMES.get(op, op)} has no sound interval rule; "
                    f"supported: {', '.join(sorted(r.name for r in OPS.values()))}"
                )

    @property
    def op_names(self) -> frozenset[str]:
        """The names of the operations the expression uses."""
        return frozenset(ins[2].name for ins in self._program if ins[0] == "op")

    def _run(self, inputs: list, make_const, apply, batch_shape, like) -> list:
        work: dict[int, object] = {}
        outs: list = [_ZERO] * (self.rows * self.cols)  # entries no instruction writes are structural zeros
        for ins in self._program:
            kind = ins[0]
            if kind == "in":
                work[ins[1]] = inputs[ins[2]]
            elif kind == "const":
                work[ins[1]] = make_const(ins[2])
            elif kind == "assign":
                work[ins[1]] = work[ins[2]]
            elif kind == "op":
                work[ins[1]] = apply(ins[2], [work[i] for i in ins[3]])
            else:  # out
                outs[ins[2]] = work[ins[1]]
        return [make_const(0.0) if o is _ZERO else o for o in outs]

    def __call__(self, x: Tensor) -> Tensor:
        B = x.shape[0]
        cols = [x[:, i] for i in range(self.n)]
        const = lambda c: torch.full((B,), c, dtype=x.dtype)  # noqa: E731
        outs = self._run(cols, const, lambda r, a: r.torch(*a), (B,), x)
        outs = [o.expand(B) if o.dim() == 1 else o.reshape(1).expand(B) for o in outs]
        # CasADi is column-major: nonzero k of a dense matrix is (k % rows, k // rows).
        return torch.stack(outs, dim=-1).reshape(B, self.cols, self.rows).transpose(1, 2)

    def exact(self, x: list) -> list:
        """The expression's entries at one point x (n mpmath numbers), column-major, evaluated at
        the current mpmath precision; None where an operation is undefined there."""
        return self._run(list(x), mpmath.mpf, lambda r, a: r.exact(*a), (), None)

    def interval(self, box: Interval) -> Interval:
        B = box.lo.shape[0]
        cols = [Interval(box.lo[:, i], box.hi[:, i]) for i in range(self.n)]

        def const(c: float) -> Interval:
            t = torch.full((B,), c, dtype=box.lo.dtype)
            return Interval(t, t)

        outs = self._run(cols, const, lambda r, a: r.interval(*a), (B,), box.lo)
        lo = torch.stack([o.lo for o in outs], -1).reshape(B, self.cols, self.rows).transpose(1, 2)
        hi = torch.stack([o.hi for o in outs], -1).reshape(B, self.cols, self.rows).transpose(1, 2)
        return Interval(lo, hi)
