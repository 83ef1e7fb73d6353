"""A catalogue of test systems with known answers (linear systems whose contraction
threshold is known in closed form), shared by the tests."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from ccmcert.model import activation as act
from ccmcert.model.loop import ClosedLoop
from ccmcert.model.metric_constant import ConstantMetric
from ccmcert.model.metric_identity import IdentityMetric
from ccmcert.model.nets import Controller
from ccmcert.model.spec import loads_system


# xdot1 = -x1 + x2^2 (unactuated), xdot2 = u on [-1, 1]^2. With V = e1, (CF) is 2 (rho - 1) W11 +
# 4 x2 W12 < 0 on x2 in [-1, 1]; its values at x2 = +-1 add up to 4 (rho - 1) W11: impossible for
# rho >= 1, and W = I satisfies it for rho < 1. So a constant metric exists exactly below rho* = 1,
# whatever u is (docs/theory.md 8.3). A str.format template: SQUARE.format(rho=0.9).
SQUARE = """name: square
states: [x1, x2]
inputs: [u]
f: [-x1 + x2**2, 0]
g: [[0], [1]]
equilibrium: {{x: [0, 0], u: [0]}}
domain: {{x1: [-1, 1], x2: [-1, 1]}}
certificate: {{rho: {rho}}}
"""


def linear_yaml(A: np.ndarray, B: np.ndarray, half_width: float = 1.0, rho: float = 0.1, method: str = "box",
                metric: str = "identity") -> str:
    n, m = B.shape
    names = [f"x{i}" for i in range(n)]
    f = [" + ".join(f"({float(A[i, j])!r})*{names[j]}" for j in range(n)) for i in range(n)]
    g = [[float(B[i, j]) for j in range(m)] for i in range(n)]
    dom = "\n".join(f"  {s}: [{-half_width}, {half_width}]" for s in names)
    return (f"name: linear\nstates: [{', '.join(names)}]\ninputs: [{', '.join(f'u{j}' for j in range(m))}]\n"
            f"f:\n" + "".join(f"  - {e}\n" for e in f) + f"g: {g}\nequilibrium:\n  x: {[0.0] * n}\n"
            f"domain:\n{dom}\ncertificate: {{method: {method}, rho: {rho}, metric: {metric}}}\n")


def linear_loop(A, B, K, rho: float, M: np.ndarray | None = None, hidden=(8,)) -> tuple:
    """Closed loop xdot = (A - B K) x with the NN bypassed (W_o = 0): du/dx = -K exactly."""
    spec = loads_system(linear_yaml(np.asarray(A, float), np.asarray(B, float), rho=rho))
    dyn = spec.plant
    n, m = spec.n, spec.m
    ctrl = Controller(n, m, hidden, 0.3, dyn.x_star, dyn.u_star, torch.tensor(K, dtype=torch.float64))
    with torch.no_grad():
        ctrl.W_o.zero_()
    if M is None:
        metric = IdentityMetric(n)
    else:
        metric = ConstantMetric(n, 0.0, torch.tensor(M, dtype=torch.float64))
    return spec, ClosedLoop(dyn, ctrl, metric, rho)


def threshold_rho(A, B, K, M=None) -> float:
    """The exact rho* with lambda_max(Sym[M Acl] + 2 rho M) = 0, i.e. Q < 0 iff rho < rho*."""
    Acl = np.asarray(A, float) - np.asarray(B, float) @ np.asarray(K, float)
    M = np.eye(Acl.shape[0]) if M is None else np.asarray(M, float)
    # Q < 0  <=>  M^{-1/2} Sym[M Acl] M^{-1/2} + 2 rho I < 0
    w, V = np.linalg.eigh(M)
    Mih = V @ np.diag(w ** -0.5) @ V.T
    S = Mih @ (M @ Acl + Acl.T @ M) @ Mih
    return -float(np.linalg.eigvalsh(S)[-1]) / 2.0


PENDULUM_DYNAMICS = dict(grav=9.81, m=0.15, l=0.5, c=0.1)


def linear_closed_loop(spec, K, M, rho: float) -> ClosedLoop:
    """The closed loop of u = u* - K (x - x*) and the constant metric M on `spec`, the
    network bypassed (W_o = 0, so du/dx = -K exactly). The one place where the tests and
    bench/lmi.py build ccmcert's closed-loop classes for an LMI design."""
    dyn = spec.plant
    ctrl = Controller(spec.n, spec.m, (2,), 0.3, dyn.x_star, dyn.u_star, torch.tensor(K, dtype=torch.float64))
    with torch.no_grad():
        ctrl.W_o.zero_()
    metric = ConstantMetric(spec.n, 0.0, torch.tensor(M, dtype=torch.float64))
    return ClosedLoop(dyn, ctrl, metric, float(rho))


# The activation's piece enclosures as the affine linearisation takes them: its raw bounds
# widened by their margins (the tests check that these enclose sigma' and sigma'').


def activation_slope_pieces(t: Tensor, alpha: float) -> tuple[Tensor, Tensor]:
    """Enclosures of sigma' over the pieces of the grid t (the raw bounds widened by their margin)."""
    lo, hi = act.slope_pieces_raw(torch.sigmoid(t), alpha)
    m = act.slope_margin(alpha)
    return lo - m, hi + m


def activation_curvature_pieces(t: Tensor, alpha: float) -> tuple[Tensor, Tensor]:
    """Enclosures of sigma'' over the pieces of the grid t."""
    lo, hi = act.curvature_pieces_raw(torch.sigmoid(t), alpha)
    m = act.curvature_margin(alpha)
    return (lo - m).clamp(min=0.0), hi + m


def verify_edited(path, out, **changes):
    """verify's result on the certificate at `path` with some record fields replaced (written to
    `out` first, as an edited file would be)."""
    from ccmcert.artifact.artifact import load_certificate, read_record, save
    from ccmcert.artifact.verify import verify_certificate

    save(read_record(path).replace(**changes), out)
    return verify_certificate(load_certificate(out))


def trained(system, folder):
    """The certificate `ccmcert train` writes for a system file (which must certify), saved in
    `folder` as SYSTEM.pt: its path."""
    from pathlib import Path

    from ccmcert.artifact import artifact
    from ccmcert.model.spec import load_system
    from ccmcert.train.train import record_from_training, train

    system = Path(system)
    spec = load_system(system)
    result = train(spec)
    assert result.report.certified, result.report.reason
    out = Path(folder) / f"{system.stem}.pt"
    artifact.save(record_from_training(spec, result)[0], out)
    return out
