"""A reference (x_d(t), u_d(t)) on [t0, tf] for a certificate's system, read from a file and
enclosed over intervals of time (docs/tracking.md).

A YAML reference states x_d and u_d as expressions of t in the system file's expression language
(ccmcert.system.expressions: parsed, never evaluated as code), with named constants
(`parameters`), named sub-expressions and exact symbolic derivatives (`let`), and `u: solve`
for u_d = pinv(g) (xdot_d - f(x_d)) at the nominal parameters. Its residual

    e(t, p) = xdot_d(t) - f(x_d(t), p) - g(p) u_d(t)

is built symbolically (xdot_d is CasADi's derivative of the file's x_d) and compiled, with its
t-derivative, into interval programs. Over a time interval T every quantity is enclosed twice,
by interval arithmetic and by the mean-value form v(t_m) + v'(T) (T - t_m), and the two are
intersected: both contain every value, so their intersection does. Every function of the
language is smooth on the interior of its domain, and at the edge of its domain its enclosure
or its derivative's is not finite; a segment where an atan2 may meet its cut (CompiledExpr.jumps)
is failed closed too, since atan2 jumps there while CasADi's derivative of it does not. So a
finite enclosure of x_d, of its derivative and of u_d over T means they are C^1 there
(ccmcert.track.tracking refuses the others). |.| and sign are the exceptions: CasADi writes
sqrt(y**2) as |y| and differentiates |y| to sign(y), whose derivative it takes to be 0 across its
jump; a program with either is enclosed by interval arithmetic alone (valid for any function),
and x_d with a sign is refused (it may jump).

The residual is one CasADi expression, which CasADi folds while it builds it: u_d = pinv(g) (...)
times g becomes fl(g pinv(g)) (...), and a difference of equal terms becomes 0, so the program can
differ from the exact xdot_d - f(x_d) - g u_d of the compiled parts by round-off of its terms. Each
segment's enclosure is widened by FOLD_REL = 1e-12 of |xdot_d| + |f(x_d)| + |g| |u_d| there: a
fold rounds once, to 2^-53 of the term it touches, and a residual has far fewer than the 10^4
folds that would use up the allowance (the system files' faithfulness check uses the same 1e-12). A CSV reference (ccmcert.track.samples) offers the same `initial`, `halves`, `enclose`
and `at`; ccmcert.track.tracking.load_reference reads either.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
import torch

from ccmcert.arith import interval as iv
from ccmcert.arith.interval import Interval
from ccmcert.errors import CcmcertError, SpecError, shown
from ccmcert.system.compile import CompiledExpr
from ccmcert.system.expressions import CONSTANTS, FUNCTIONS, build, check_faithful, parse_tree
from ccmcert.model.spec import read_yaml_mapping
from ccmcert.system.stated import Toward, rounded, value

DTYPE = torch.float64
KEYS = ("name", "system", "description", "t", "parameters", "let", "x", "u", "path")
REQUIRED = ("name", "t", "x", "u")
MAX_ORDER = 4      # the highest derivative a `let` entry may take
MAX_BYTES = 1 << 22
CHECK_POINTS = 8   # times at which every entry is checked against CasADi's folding
NOT_SMOOTH = frozenset({"fabs", "sign"})  # programs with these are enclosed by interval arithmetic alone
FOLD_REL = 1e-12   # the residual's allowance for CasADi's folding of its composed terms (module docstring)


@dataclass(frozen=True)
class Segments:
    """Enclosures over S time intervals (each within [lo_k, hi_k]): x_d (S, n), u_d (S, m) and
    the residual e = xdot_d - f(x_d, p) - g(p) u_d over every p of the parameter box (S, n)."""

    lo: torch.Tensor
    hi: torch.Tensor
    x: Interval
    u: Interval
    e: Interval


@dataclass(frozen=True)
class Reference:
    """x_d, u_d and the residual of a YAML reference, compiled (module docstring)."""

    name: str
    path: str
    t0: float
    tf: float
    states: tuple
    path_states: tuple | None
    p_box: torch.Tensor        # (P, 2): the system's uncertain parameters
    programs: dict             # name -> CompiledExpr of t (x, x_t, u, u_t) or of (t, p) (e, e_t)

    @property
    def t0_box(self) -> tuple[float, float]:
        """An enclosure of the exact start time (here a float: [t0, t0])."""
        return self.t0, self.t0

    def at(self, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x_d(t) (B, n) and u_d(t) (B, m) at the times t (B,)."""
        tt = t.to(DTYPE).reshape(-1, 1)
        return self.programs["x"](tt)[..., 0], self.programs["u"](tt)[..., 0]

    def initial(self, k: int) -> torch.Tensor:
        """k equal time segments of [t0, tf] as (k, 2) [lo, hi]."""
        edges = self.t0 + (self.tf - self.t0) * torch.arange(k + 1, dtype=DTYPE) / k
        edges[0], edges[-1] = self.t0, self.tf
        return torch.stack([edges[:-1], edges[1:]], -1)

    @staticmethod
    def halves(seg: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mid = 0.5 * (seg[:, 0] + seg[:, 1])
        return torch.stack([seg[:, 0], mid], -1), torch.stack([mid, seg[:, 1]], -1)

    def enclose(self, seg: torch.Tensor) -> Segments:
        """Enclosures over the time segments (S, 2) (module docstring)."""
        lo, hi = seg[:, 0], seg[:, 1]
        T = Interval(lo.to(DTYPE).reshape(-1, 1), hi.to(DTYPE).reshape(-1, 1))
        P = self.p_box.shape[0]
        pb = Interval(self.p_box[:, 0].expand(lo.numel(), P), self.p_box[:, 1].expand(lo.numel(), P))
        x = _mean_value(self.programs["x"], self.programs["x_t"], T)
        u = _mean_value(self.programs["u"], self.programs["u_t"], T)
        e = _mean_value(self.programs["e"], self.programs["e_t"], T, pb)
        return Segments(lo, hi, x, u, _with_folding(e, self._magnitude(T, pb, x, u)))

    def _magnitude(self, T: Interval, pb: Interval, x: Interval, u: Interval) -> torch.Tensor:
        """|xdot_d| + |f(x_d)| + |g| |u_d| over each segment (S, n): the scale of the residual's terms."""
        tp = _joined(T, pb)
        xt = self.programs["x_t"].interval(T).mag[..., 0]
        f = self.programs["f"].interval(tp).mag[..., 0]
        g = self.programs["g"].interval(tp).mag  # (S, n, m)
        return xt + f + (g * u.mag[:, None, :]).sum(-1)


def _with_folding(e: Interval, scale: torch.Tensor) -> Interval:
    """The residual's enclosure widened by FOLD_REL of its terms' magnitudes (module docstring)."""
    pad = FOLD_REL * torch.where(torch.isfinite(scale), scale, torch.full_like(scale, math.inf))
    return Interval(e.lo - pad, e.hi + pad)


def _joined(a: Interval, b: Interval | None) -> Interval:
    if b is None or b.lo.shape[-1] == 0:
        return a
    return Interval(torch.cat([a.lo, b.lo], -1), torch.cat([a.hi, b.hi], -1))


def _mean_value(v: CompiledExpr, v_t: CompiledExpr, T: Interval, p: Interval | None = None) -> Interval:
    """v over each (T_k, p_k), by interval arithmetic intersected with v(t_m) + v'(T) (T - t_m)."""
    natural = v.interval(_joined(T, p))
    if NOT_SMOOTH & v.op_names:  # |.| and sign (CasADi makes them of sqrt(y**2) and its derivative)
        bad = ~(torch.isfinite(natural.lo) & torch.isfinite(natural.hi))[..., 0]
        return Interval(torch.where(bad, -math.inf, natural.lo[..., 0]), torch.where(bad, math.inf, natural.hi[..., 0]))
    mid = T.mid
    at_mid = v.interval(_joined(Interval(mid, mid), p))
    slope = v_t.interval(_joined(T, p))
    dt = iv.sub(T, Interval(mid, mid))  # (S, 1)
    mv = iv.add(at_mid, iv.mul(slope, Interval(dt.lo[:, :, None], dt.hi[:, :, None])))
    lo, hi = torch.maximum(natural.lo, mv.lo)[..., 0], torch.minimum(natural.hi, mv.hi)[..., 0]
    # The mean-value form holds only where v is C^1 on T: where the natural enclosure is finite
    # (every operation inside its domain, atan2 off its cut) and the derivative's is too (the
    # module docstring). Elsewhere, and where anything is NaN, the whole line: fail closed.
    bad = ~(torch.isfinite(natural.lo) & torch.isfinite(natural.hi))[..., 0] | torch.isnan(lo) | torch.isnan(hi)
    bad |= v.jumps(_joined(T, p))[:, None]  # atan2 may cross its cut: v may jump on T
    return Interval(torch.where(bad, -math.inf, lo), torch.where(bad, math.inf, hi))


# ------------------------------------------------------------------------ reading


def read_text(path: str | Path) -> str:
    p = Path(path)
    try:
        if p.stat().st_size > MAX_BYTES:
            raise SpecError(str(p), "(file)", f"is larger than {MAX_BYTES} bytes")
        return p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise SpecError(str(p), "(file)", "no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise SpecError(str(p), "(file)", f"cannot read: {exc}") from None


def _mapping(text: str, path: str) -> dict:
    data = read_yaml_mapping(text, path, KEYS, REQUIRED)
    if not isinstance(data["name"], str) or not data["name"].strip():
        raise SpecError(path, "name", f"expected a non-empty string, got {shown(data['name'])}")
    return data


def loads_reference(text: str, spec, path: str = "<string>") -> Reference:
    """Parse and compile a YAML reference's text for the system `spec` (module docstring)."""
    data = _mapping(text, path)
    if data.get("system") is not None and data["system"] != spec.name:
        raise SpecError(path, "system", f"the reference is for system {shown(data['system'])}, the certificate's "
                        f"is {shown(spec.name)}")
    env = _Env(path, spec)
    env.constants(data.get("parameters") or {})
    t0, tf = env.span(data["t"])
    env.lets(data.get("let") or {}, t0, tf)
    xd = env.vector(data["x"], spec.states, "x", t0, tf)
    ud = env.inputs(data["u"], xd, t0, tf)
    return Reference(data["name"], path, t0, tf, spec.states, _path_states(data.get("path"), spec, path),
                     torch.tensor([list(spec.uncertain[k]) for k in spec.uncertain], dtype=DTYPE).reshape(-1, 2),
                     _programs(spec, env.t, xd, ud, path))


def _path_states(raw: Any, spec, path: str) -> tuple | None:
    if raw is None:
        return None
    if not isinstance(raw, list) or not 2 <= len(raw) <= 3 or any(s not in spec.states for s in raw):
        raise SpecError(path, "path", f"expected 2 or 3 state names of {', '.join(spec.states)}, got {shown(raw)}")
    return tuple(raw)


def _programs(spec, t: ca.SX, xd: ca.SX, ud: ca.SX, path: str) -> dict:
    """x_d, u_d, the residual and their t-derivatives as compiled programs."""
    g = ca.substitute(spec.g_xp, spec.x, xd)  # g(x_d): a g that varies with x is refused by tracking
    e = ca.jacobian(xd, t) - ca.substitute(spec.f_xp, spec.x, xd) - ca.mtimes(g, ud)
    tp = ca.vertcat(t, spec.p)
    try:
        x = CompiledExpr(xd, t, f"{path}: x")
    except CcmcertError as exc:
        raise SpecError(path, "x", str(exc)) from None
    if "sign" in x.op_names:
        raise SpecError(path, "x", "x_d uses sign() (CasADi writes the derivative of |y| = sqrt(y**2) so): it may "
                        "jump, and a reference must be continuous")
    try:
        return {"x": x, "x_t": CompiledExpr(ca.jacobian(xd, t), t, f"{path}: x'"),
                "u": CompiledExpr(ud, t, f"{path}: u"), "u_t": CompiledExpr(ca.jacobian(ud, t), t, f"{path}: u'"),
                "e": CompiledExpr(e, tp, f"{path}: residual"), "f": CompiledExpr(ca.substitute(spec.f_xp, spec.x, xd), tp, f"{path}: f(x_d)"),
                "g": CompiledExpr(g, tp, f"{path}: g"),
                "e_t": CompiledExpr(ca.jacobian(e, t), tp, f"{path}: residual'")}
    except CcmcertError as exc:
        raise SpecError(path, "x", str(exc)) from None


class _Env:
    """The names a reference's expressions may use, built entry by entry."""

    def __init__(self, path: str, spec):
        self.path, self.spec = path, spec
        self.t = ca.SX.sym("t")
        fixed = {k: v for k, v in spec.parameters.items() if k not in spec.uncertain}
        self.values = {k: float(v) for k, v in fixed.items()}   # constants, as floats
        self.exact: dict = {}                                    # the reference's own constants, exact
        self.names = {k: ca.SX(v) for k, v in self.values.items()}
        self.names["t"] = self.t

    def _fresh(self, name: str, key: str) -> None:
        if not isinstance(name, str) or not name.isidentifier() or name in FUNCTIONS or name in CONSTANTS:
            raise SpecError(self.path, key, f"{shown(name)} is not a usable name (an identifier, not a function or pi, e)")
        if name in self.names or name in self.spec.uncertain:
            raise SpecError(self.path, key, f"{shown(name)} is already defined (t, a parameter of the system, or an "
                            "earlier entry)")

    def constants(self, raw: Any) -> None:
        if not isinstance(raw, dict):
            raise SpecError(self.path, "parameters", f"expected a mapping name: value, got {shown(raw)}")
        for k, v in raw.items():
            key = f"parameters.{k}"
            self._fresh(k, key)
            exact = value(v, self.exact, self.path, key)
            self.exact[k] = exact
            self.values[k] = rounded(exact, Toward.NEAREST)
            self.names[k] = ca.SX(self.values[k])

    def span(self, raw: Any) -> tuple[float, float]:
        """[t0, tf], t0 rounded down and tf up: the claim covers the file's whole span."""
        if not isinstance(raw, list) or len(raw) != 2:
            raise SpecError(self.path, "t", f"expected [t0, tf], got {shown(raw)}")
        ends = [value(e, self.exact, self.path, f"t[{j}]") for j, e in enumerate(raw)]
        t0, tf = rounded(ends[0], Toward.DOWN), rounded(ends[1], Toward.UP)
        if not (math.isfinite(t0) and math.isfinite(tf) and t0 < tf):
            raise SpecError(self.path, "t", f"[{t0}, {tf}] is not a finite, non-empty span")
        return t0, tf

    def expression(self, raw: Any, key: str, t0: float, tf: float) -> ca.SX:
        """One entry: parsed on symbols of t and of the names it uses, checked against CasADi's
        folding (ccmcert.system.expressions) at CHECK_POINTS times, then written in t."""
        tree = parse_tree(raw, self.path, key)
        used = sorted({n.id for n in _names(tree)} & set(self.names) - {"t"} - set(self.values))
        syms = {k: ca.SX.sym(k) for k in used}
        expr = build(tree, {**self.names, **syms}, self.path, key, raw)
        inputs = ca.vertcat(self.t, *syms.values())
        times = np.linspace(t0, tf, CHECK_POINTS)
        lets = ca.Function("lets", [self.t], [ca.densify(ca.vertcat(*[self.names[k] for k in used]))] if used else [ca.SX(0)])
        points = [np.concatenate([[tk], np.asarray(lets(tk)).ravel()[: len(used)]]) for tk in times]
        check_faithful(tree, expr, inputs, ("t", *used), self.values, points, self.path, key, raw)
        if not used:
            return expr
        return ca.substitute(expr, ca.vertcat(*syms.values()), ca.densify(ca.vertcat(*[self.names[k] for k in used])))

    def lets(self, raw: Any, t0: float, tf: float) -> None:
        if not isinstance(raw, dict):
            raise SpecError(self.path, "let", f"expected an ordered mapping name: expression, got {shown(raw)}")
        for k, v in raw.items():
            key = f"let.{k}"
            self._fresh(k, key)
            self.names[k] = self._derivative(v, key) if isinstance(v, dict) else self.expression(v, key, t0, tf)

    def _derivative(self, raw: dict, key: str) -> ca.SX:
        if set(raw) - {"derivative", "order"} or "derivative" not in raw:
            raise SpecError(self.path, key, f"expected {{derivative: NAME, order: k}}, got {shown(raw)}")
        of, order = raw["derivative"], raw.get("order", 1)
        if not isinstance(of, str) or of not in self.names or of == "t" or of in self.values:
            raise SpecError(self.path, f"{key}.derivative", f"{shown(of)} is not an earlier entry of let")
        if not isinstance(order, int) or isinstance(order, bool) or not 1 <= order <= MAX_ORDER:
            raise SpecError(self.path, f"{key}.order", f"{shown(order)} must be an integer from 1 to {MAX_ORDER}")
        d = self.names[of]
        for _ in range(order):
            d = ca.jacobian(d, self.t)
        return d

    def vector(self, raw: Any, names: tuple, key: str, t0: float, tf: float) -> ca.SX:
        """One expression per name: a mapping name: expression (every name), or a list in order."""
        if isinstance(raw, dict):
            for k in raw:
                if k not in names:
                    raise SpecError(self.path, f"{key}.{k}", f"unknown name; expected {', '.join(names)}")
            missing = [k for k in names if k not in raw]
            if missing:
                raise SpecError(self.path, key, f"missing {', '.join(missing)}: give one expression for each")
            items = [(f"{key}.{k}", raw[k]) for k in names]
        elif isinstance(raw, list) and len(raw) == len(names):
            items = [(f"{key}[{i}]", v) for i, v in enumerate(raw)]
        else:
            raise SpecError(self.path, key, f"expected a mapping of {', '.join(names)} to expressions of t, got {shown(raw)}")
        return ca.vertcat(*[self.expression(v, k, t0, tf) for k, v in items])

    def inputs(self, raw: Any, xd: ca.SX, t0: float, tf: float) -> ca.SX:
        """u_d: `solve` (the least-squares input pinv(g) (xdot_d - f(x_d)) at the nominal
        parameters, for a g that does not vary with the state) or one expression per input."""
        if raw != "solve":
            return self.vector(raw, self.spec.inputs, "u", t0, tf)
        spec = self.spec
        if ca.depends_on(ca.vec(ca.densify(spec.g_xp)), spec.x):
            raise SpecError(self.path, "u", "`solve` needs a g that does not depend on the state; give u as expressions")
        G = np.linalg.pinv(np.asarray(spec.g, dtype=float))
        rhs = ca.jacobian(xd, self.t) - ca.substitute(spec.f, spec.x, xd)
        return ca.mtimes(ca.DM(G), rhs)


def _names(tree):
    import ast
    return [n for n in ast.walk(tree) if isinstance(n, ast.Name)]

