"""CasADi expression graph -> batched float64 torch evaluator and interval evaluator.

A CasADi SX function is a straight-line program ("algorithm") of elementary
operations. `CompiledExpr` rewrites it once into levels (`Schedule`): an operation's level is
one more than its arguments' highest, and the operations of one level that apply the same rule
run as one torch call on the stacked rows of all their arguments. A call then costs a few tensor
operations per (level, rule) pair instead of several per scalar instruction (docs/performance.md,
"The plant's program"); a program whose levels group little (a handful of instructions) runs
one instruction at a time, where that takes fewer torch calls. The rules of `OPS` are
element-wise, so each entry of a stacked call is the value, or the enclosure, that the rule
gives that entry alone: both ways give the same numbers. The mpmath evaluation (`exact`) walks
the instructions one by one. An operation not in the table raises `UnsupportedOpError` when the
expression is compiled, never when it is evaluated: there is no fallback that could be unsound.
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
    # Where over the argument intervals the operation may jump (atan2 across its cut): (B,) bool. The
    # derivative CasADi takes of it misses the jump (`CompiledExpr.jumps`). None: continuous where defined.
    jump: Callable | None = None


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


def _mp_asin(a):
    return None if abs(a) > 1 else mpmath.asin(a)


def _mp_acos(a):
    return None if abs(a) > 1 else mpmath.acos(a)


def _mp_atan2(y, x):
    return None if x == 0 and y == 0 else mpmath.atan2(y, x)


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
    ca.OP_ASIN: OpRule("asin", 1, torch.asin, iv.asin, _defined(_mp_asin)),
    ca.OP_ACOS: OpRule("acos", 1, torch.acos, iv.acos, _defined(_mp_acos)),
    ca.OP_ATAN2: OpRule("atan2", 2, torch.atan2, iv.atan2, _defined(_mp_atan2), iv.atan2_cut),  # atan2(y, x): y first
    ca.OP_FABS: OpRule("fabs", 1, torch.abs, iv.fabs, _defined(abs)),
    ca.OP_SIGN: OpRule("sign", 1, torch.sign, iv.sign, _defined(_mp_sign)),
}

_OP_NAMES = {getattr(ca, n): n for n in dir(ca) if n.startswith("OP_")}
_ZERO = object()
CHUNK_BYTES = 32 << 20  # the rows of a call's values (lower and upper) per batch chunk: they stay within this


@dataclass(frozen=True)
class _Group:
    """Operations of one level that apply one rule: their arguments' rows, their results' rows."""

    rule: OpRule
    args: tuple[Tensor, ...]  # (k,) row indices, one tensor per argument
    start: int                # the results fill rows start .. start + k
    stop: int


@dataclass(frozen=True)
class Schedule:
    """The program in static single assignment, by levels: rows 0 .. n-1 hold the inputs, the
    next rows the distinct constants, then each group's results in order."""

    n_inputs: int
    n_rows: int
    constants: Tensor  # (C,) float64, rows n_inputs .. n_inputs + C
    groups: tuple[_Group, ...]
    outputs: Tensor    # (rows * cols,) row of each entry, column-major


def _nodes(program: list, n_entries: int) -> tuple[list, list]:
    """The program's values as nodes ("in", i) | ("const", v) | ("op", rule, argument nodes),
    and the node of each output entry (structural zeros: a constant 0)."""
    nodes, slot, known = [], {}, {}

    def node(key) -> int:
        if key not in known:
            known[key] = len(nodes)
            nodes.append(key)
        return known[key]

    outs = [None] * n_entries
    for ins in program:
        kind = ins[0]
        if kind == "in":
            slot[ins[1]] = node(("in", ins[2]))
        elif kind == "const":  # keyed by the bits: -0.0 and 0.0 stay apart
            slot[ins[1]] = node(("const", torch.tensor(ins[2], dtype=torch.float64).view(torch.int64).item(), ins[2]))
        elif kind == "assign":
            slot[ins[1]] = slot[ins[2]]
        elif kind == "op":
            nodes.append(("op", ins[2], tuple(slot[i] for i in ins[3])))
            slot[ins[1]] = len(nodes) - 1
        else:
            outs[ins[2]] = slot[ins[1]]
    zero = None
    for k, o in enumerate(outs):
        if o is None:
            zero = node(("const", 0, 0.0)) if zero is None else zero
            outs[k] = zero
    return nodes, outs


def _group_key(nodes: list, node: tuple, name: str) -> tuple:
    """Operations that may share one call: the same rule (and, for a constant power, the same exponent)."""
    rule = node[1]
    if rule.name != "constpow":
        return (rule.name,)
    exponent = nodes[node[2][1]]
    if exponent[0] != "const":
        raise UnsupportedOpError(f"{name}: a constant power whose exponent is not a constant has no interval rule")
    return (rule.name, exponent[1])


def schedule(program: list, n_inputs: int, n_entries: int, name: str) -> Schedule:
    """The `Schedule` of a straight-line program (module docstring)."""
    nodes, outs = _nodes(program, n_entries)
    level = [0] * len(nodes)
    groups: dict[tuple, list[int]] = {}
    for i, nd in enumerate(nodes):
        if nd[0] == "op":
            level[i] = 1 + max((level[a] for a in nd[2]), default=0)
            groups.setdefault((level[i],) + _group_key(nodes, nd, name), []).append(i)
    row = {i: nd[1] for i, nd in enumerate(nodes) if nd[0] == "in"}
    consts = [i for i, nd in enumerate(nodes) if nd[0] == "const"]
    row.update({i: n_inputs + k for k, i in enumerate(consts)})
    at, made = n_inputs + len(consts), []
    for key in sorted(groups):
        members = groups[key]
        row.update({i: at + k for k, i in enumerate(members)})
        rule = nodes[members[0]][1]
        args = tuple(torch.tensor([row[nodes[i][2][j]] for i in members], dtype=torch.long)
                     for j in range(rule.arity))
        made.append(_Group(rule, args, at, at + len(members)))
        at += len(members)
    return Schedule(n_inputs, at, torch.tensor([nodes[i][2] for i in consts], dtype=torch.float64),
                    tuple(made), torch.tensor([row[o] for o in outs], dtype=torch.long))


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
        self.schedule = schedule(self._program, self.n, self.rows * self.cols, name)
        # Levels pay where they group: a call by levels costs about arity + 2 torch calls per
        # group and a few more per call, one by instruction about three per instruction (and a
        # stack of every entry, which a constant matrix skips by levels).
        n_ops = sum(1 for ins in self._program if ins[0] == "op")
        self.levelled = n_ops == 0 or 4 * len(self.schedule.groups) + 8 < 3 * n_ops
        self._constants = {}  # the schedule's constants in each dtype asked for
        # whether an operation may jump somewhere (OpRule.jump: atan2), so that `jumps` has work to do
        self.may_jump = any(ins[2].jump is not None for ins in self._program if ins[0] == "op")

    @property
    def op_names(self) -> frozenset[str]:
        """The names of the operations the expression uses."""
        return frozenset(ins[2].name for ins in self._program if ins[0] == "op")

    def jumps(self, box: Interval) -> Tensor:
        """(B,) bool: where over the boxes (B, n) an operation of the expression may meet its jump
        (OpRule.jump: atan2 on its cut), its arguments enclosed by the interval rules. CasADi's
        derivative of such an operation is continuous across the jump (d atan2 = (x dy - y dx) /
        (x^2 + y^2)): no enclosure of the expression's derivatives says how the expression varies
        over such a box (ccmcert.system.plant fails them closed there)."""
        B = box.lo.shape[0]
        found = torch.zeros(B, dtype=torch.bool)
        if not self.may_jump:
            return found
        cols = [Interval(box.lo[:, i], box.hi[:, i]) for i in range(self.n)]

        def const(c: float) -> Interval:
            t = torch.full((B,), c, dtype=box.lo.dtype)
            return Interval(t, t)

        def apply(rule: OpRule, args: list) -> Interval:
            if rule.jump is not None:
                found.logical_or_(rule.jump(*args))
            return rule.interval(*args)

        self._run(cols, const, apply)
        return found

    def _run(self, inputs: list, make_const, apply) -> list:
        """The instructions one by one (the mpmath evaluation, and the torch evaluation of a
        program that levels do not group)."""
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

    def _consts(self, dtype) -> Tensor:
        """The schedule's constants as a column in `dtype` (converted once per dtype)."""
        if dtype not in self._constants:
            self._constants[dtype] = self.schedule.constants.to(dtype)[:, None]
        return self._constants[dtype]

    def _chunk(self) -> int:
        return max(1, CHUNK_BYTES // (16 * self.schedule.n_rows))

    def _matrix(self, rows: Tensor) -> Tensor:
        """(rows * cols, B) entries, column-major -> (B, rows, cols)."""
        B = rows.shape[1]
        return rows.T.reshape(B, self.cols, self.rows).transpose(1, 2)

    def _values(self, x: Tensor) -> Tensor:
        """Every row of the schedule at the points x (B, n): (n_rows, B)."""
        sc = self.schedule
        v = torch.empty(sc.n_rows, x.shape[0], dtype=x.dtype)
        v[:sc.n_inputs] = x.T
        v[sc.n_inputs:sc.n_inputs + sc.constants.numel()] = self._consts(x.dtype)
        for g in sc.groups:
            v[g.start:g.stop] = g.rule.torch(*[v.index_select(0, a) for a in g.args])
        return v

    def __call__(self, x: Tensor) -> Tensor:
        return self.points_by_levels(x) if self.levelled else self.points_by_instruction(x)

    def points_by_levels(self, x: Tensor) -> Tensor:
        parts = [self._values(x[s:s + self._chunk()]).index_select(0, self.schedule.outputs)
                 for s in range(0, max(1, x.shape[0]), self._chunk())]
        return self._matrix(_joined(parts))

    def points_by_instruction(self, x: Tensor) -> Tensor:
        B = x.shape[0]
        const = lambda c: torch.full((B,), c, dtype=x.dtype)  # noqa: E731
        outs = self._run([x[:, i] for i in range(self.n)], const, lambda r, a: r.torch(*a))
        outs = [o.expand(B) if o.dim() == 1 else o.reshape(1).expand(B) for o in outs]
        # CasADi is column-major: nonzero k of a dense matrix is (k % rows, k // rows).
        return torch.stack(outs, dim=-1).reshape(B, self.cols, self.rows).transpose(1, 2)

    def _enclosures(self, box: Interval) -> Interval:
        """Every row of the schedule enclosed over the boxes: (n_rows, B) each."""
        sc = self.schedule
        B, c = box.lo.shape[0], self._consts(box.lo.dtype)
        lo = torch.empty(sc.n_rows, B, dtype=box.lo.dtype)
        hi = torch.empty_like(lo)
        lo[:sc.n_inputs], hi[:sc.n_inputs] = box.lo.T, box.hi.T
        lo[sc.n_inputs:sc.n_inputs + c.shape[0]], hi[sc.n_inputs:sc.n_inputs + c.shape[0]] = c, c
        for g in sc.groups:
            r = g.rule.interval(*[Interval(lo.index_select(0, a), hi.index_select(0, a)) for a in g.args])
            lo[g.start:g.stop], hi[g.start:g.stop] = r.lo, r.hi
        return Interval(lo, hi)

    def exact(self, x: list) -> list:
        """The expression's entries at one point x (n mpmath numbers), column-major, evaluated at
        the current mpmath precision; None where an operation is undefined there."""
        return self._run(list(x), mpmath.mpf, lambda r, a: r.exact(*a))

    def interval(self, box: Interval) -> Interval:
        return self.interval_by_levels(box) if self.levelled else self.interval_by_instruction(box)

    def interval_by_instruction(self, box: Interval) -> Interval:
        B = box.lo.shape[0]
        cols = [Interval(box.lo[:, i], box.hi[:, i]) for i in range(self.n)]

        def const(c: float) -> Interval:
            t = torch.full((B,), c, dtype=box.lo.dtype)
            return Interval(t, t)

        outs = self._run(cols, const, lambda r, a: r.interval(*a))
        lo = torch.stack([o.lo for o in outs], -1).reshape(B, self.cols, self.rows).transpose(1, 2)
        hi = torch.stack([o.hi for o in outs], -1).reshape(B, self.cols, self.rows).transpose(1, 2)
        return Interval(lo, hi)

    def interval_by_levels(self, box: Interval) -> Interval:
        out, los, his = self.schedule.outputs, [], []
        for s in range(0, max(1, box.lo.shape[0]), self._chunk()):
            r = self._enclosures(Interval(box.lo[s:s + self._chunk()], box.hi[s:s + self._chunk()]))
            los.append(r.lo.index_select(0, out))
            his.append(r.hi.index_select(0, out))
        return Interval(self._matrix(_joined(los)), self._matrix(_joined(his)))


def _joined(parts: list) -> Tensor:
    """The chunks' columns side by side (one chunk: itself, not a copy)."""
    return parts[0] if len(parts) == 1 else torch.cat(parts, 1)
