"""What every export format shares: the controller's numbers (`Weights`), the formula of u(x)
written once against small backends (`formula`; CasADi MX here, ONNX nodes in export_onnx), the
CasADi function the CasADi and C formats are made from, and the metadata helpers.

The formats are one module each behind the `Format` protocol (export_casadi, export_c,
export_onnx), listed in ccmcert.export.export_formats; `export.py` decides what is checked and written.

The function is the formula of `nets.Controller.forward` (docs/theory.md, section 8), in
float64, with the same order of operations:

    u(x) = u* - K (x - x*) + s (N(x) - N(x*))      (anchor)
    u(x) =    - K (x - x*) + s N(x)               (no anchor)
    N(x) = W_o z_L + b_o,  z_l = sigma(W_l z_{l-1} + b_l),  sigma(s) = alpha s + (1 - alpha) softplus(s),
    softplus(s) = max(s, 0) + log1p(exp(-|s|))     (activation.softplus: accurate for every s).

It is written once (`_formula`) against two small backends, CasADi MX and ONNX nodes, so the
formats cannot drift apart; the C code is generated from the CasADi function.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from ccmcert.errors import ExportError, shown
from ccmcert.model.activation import leaky_softplus

DTYPE = torch.float64
EXPORT_FORMAT = "ccmcert-export"
CASADI_NAME = "ccmcert_u"
EXTRA_HINT = "pip install 'ccmcert[export]'"


class Format(Protocol):
    """One export format (as cvxpy keys its solvers: one module each, one registry)."""

    name: str      # --format NAME
    suffix: str    # the main file's suffix

    def available(self) -> None: ...                                # raise ConfigError naming the extra to install
    def check_name(self, output: Path) -> str | None: ...           # why this file name cannot be used, or None
    def main_file(self, path: Path) -> Path | None: ...             # the export a file name belongs to, or None
    def build(self, w: "Weights", meta: dict, output: Path) -> dict: ...   # {path: bytes}, the main file first
    def evaluate(self, path: Path, X: np.ndarray, n: int, m: int, fallback: "Weights | None" = None) -> tuple: ...
    def read_metadata(self, path: Path) -> tuple[dict, list]: ...   # the metadata and any problem with it


# ------------------------------------------------------------------ the controller's numbers


@dataclass(frozen=True)
class Weights:
    """The controller's numbers as float64 arrays, read once through its public attributes."""

    layers: tuple
    W_o: np.ndarray
    b_o: np.ndarray
    K: np.ndarray
    x_star: np.ndarray
    u_star: np.ndarray
    n_star: np.ndarray      # N(x*), computed exactly as Controller.forward computes it
    scale: float
    alpha: float
    anchor: bool
    n: int
    m: int
    tracking: bool = False  # the function is the tracking law of (x, x_d, u_d), not u(x)

    @property
    def n_in(self) -> int:
        """The length of the function's input: x, or (x, x_d, u_d) for the tracking law."""
        return 2 * self.n + self.m if self.tracking else self.n


def _array(t: torch.Tensor) -> np.ndarray:
    return t.detach().to(DTYPE).cpu().numpy().copy()


def controller_weights(ctrl) -> Weights:
    """Read a `nets.Controller` through its public attributes only (layers(), W_o, b_o, K, x_star,
    u_star, scale, anchor, alpha, n, m)."""
    with torch.no_grad():
        z = ctrl.x_star[None].to(DTYPE)
        for W, b in ctrl.layers():
            z = leaky_softplus(z @ W.T + b, ctrl.alpha)
        n_star = (z @ ctrl.W_o.T + ctrl.b_o)[0]
    return Weights(tuple((_array(W), _array(b)) for W, b in ctrl.layers()), _array(ctrl.W_o), _array(ctrl.b_o),
                   _array(ctrl.K), _array(ctrl.x_star), _array(ctrl.u_star), _array(n_star), float(ctrl.scale),
                   float(ctrl.alpha), bool(ctrl.anchor), int(ctrl.n), int(ctrl.m))


def formula(ops, w: Weights, x):
    """Controller.forward, step for step; `ops` is a backend (CasADi MX or ONNX nodes)."""
    z = x
    for W, b in w.layers:
        s = ops.add(ops.affine(W, z), b)
        z = ops.add(ops.mul(s, w.alpha), ops.mul(ops.softplus(s), 1.0 - w.alpha))
    net = ops.add(ops.affine(w.W_o, z), w.b_o)
    lin = ops.affine(w.K, ops.neg(ops.sub(x, w.x_star)))
    if w.anchor:
        return ops.add(ops.add(w.u_star, lin), ops.mul(ops.sub(net, w.n_star), w.scale))
    return ops.add(lin, ops.mul(net, w.scale))


def tracking_formula(ops, w: Weights, z):
    """The tracking law u_d + u(x) - u(x_d) of the input z = (x, x_d, u_d) (docs/tracking.md): the
    parts picked by selection matrices, which both backends multiply exactly."""
    eye = np.eye(w.n_in)
    x, xd, ud = (ops.affine(eye[a:b], z) for a, b in ((0, w.n), (w.n, 2 * w.n), (2 * w.n, w.n_in)))
    return ops.add(ud, ops.sub(formula(ops, w, x), formula(ops, w, xd)))


def controller_formula(ops, w: Weights, z):
    """What an export computes: u(x), or the tracking law (Weights.tracking)."""
    return tracking_formula(ops, w, z) if w.tracking else formula(ops, w, z)


class CasadiOps:
    """The formula on CasADi MX column vectors; constants become DM."""

    def __init__(self, ca):
        self.ca = ca

    def _c(self, v):
        return self.ca.DM(v) if isinstance(v, np.ndarray) else v

    def affine(self, W, z):
        return self.ca.mtimes(self.ca.DM(W), z)

    def add(self, a, b):
        return self._c(a) + self._c(b)

    def sub(self, a, b):
        return self._c(a) - self._c(b)

    def mul(self, a, c: float):
        return a * c

    def neg(self, a):
        return -a

    def softplus(self, s):
        ca = self.ca
        return ca.fmax(s, 0.0) + ca.log1p(ca.exp(-ca.fabs(s)))


# ------------------------------------------------------------------ shared by the formats


def casadi_function(w: Weights):
    """u(x) as a CasADi Function of x (n) -> u (m), float64 MX (the tracking law: of (x, x_d, u_d))."""
    import casadi as ca

    x = ca.MX.sym("x", w.n_in)
    return ca.Function(CASADI_NAME, [x], [ca.densify(controller_formula(CasadiOps(ca), w, x))], ["x"], ["u"])


def first_line(exc: BaseException) -> str:
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    return lines[-1][:300] if lines else type(exc).__name__


def casadi_at(f, X: np.ndarray, m: int) -> np.ndarray:
    import casadi as ca

    U = np.array(f.map(X.shape[0], "serial")(ca.DM(X.T)), dtype=np.float64).T
    return U.reshape(X.shape[0], m)


def read_text(path: Path, limit: int = 1 << 31) -> str:
    try:
        if path.stat().st_size > limit:
            raise ExportError(str(path), f"is over {limit} bytes")
        return path.read_text(encoding="utf-8", errors="replace")
    except FileNotFoundError:
        raise ExportError(str(path), "no such file") from None
    except OSError as exc:
        raise ExportError(str(path), f"cannot read: {exc.strerror or exc}") from None


def parse_json(text: str, where: Path) -> dict:
    try:
        meta = json.loads(text)
    except ValueError as exc:
        raise ExportError(str(where), f"its metadata is not valid JSON ({exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != EXPORT_FORMAT:
        raise ExportError(str(where), f"holds no ccmcert export metadata (format is "
                          f"{shown(meta.get('format') if isinstance(meta, dict) else meta)})")
    return meta
