"""What a network with a constant metric can add over a linear controller (docs/theory.md 8.3):
for a shipped system on x* + s (X - x*), the least cond(W) of a constant dual metric W satisfying

    controller-free:  V^T (A W + W A^T + 2 rho W) V <= 0          (any controller: K(x) pointwise)
    common gain:      A W + W A^T - g Y - Y^T g^T + 2 rho W <= 0  (one linear u = -K x, K = Y W^-1)

at every state of synthesis.grid_points, and ccmcert.design.obstruction's verdict (a proof that the
first is infeasible). The two condition numbers bound the metric either controller class needs on
the grid: where they are close, a network has little room over the linear controller with a
constant metric, and where the obstruction is proved, none at all with a metric of cond(M)
below the proof's kappa.

    python bench/obstruction.py quadrotor_hcd_steep 0.75 0.875 1
"""

from __future__ import annotations

import sys

import numpy as np

from _common import ROOT, table
from ccmcert.design import synthesis as sy
from ccmcert.design.obstruction import constant_metric_obstruction
from ccmcert.model.spec import load_system
from frontier import scaled

KAPPA_MAX, Y_MAX = 1e7, 1e5  # bounds that keep the SDPs bounded, far past what the verifier can use


def least_condition(spec, common_gain: bool) -> float:
    """min kappa: I <= W <= kappa I and the LMI above on the grid (inf: infeasible for kappa <= KAPPA_MAX;
    nan: the solvers gave no answer)."""
    cp = sy.cvxpy_module()
    A = sy.jacobians_at(spec, sy.grid_points(spec, 5))
    n, m, V = spec.n, spec.m, spec.kernel
    W, Y, k = cp.Variable((n, n), symmetric=True), cp.Variable((m, n)), cp.Variable()
    cons = [W >> np.eye(n), W << k * np.eye(n), k <= KAPPA_MAX, cp.norm(Y, "fro") <= Y_MAX]
    for Ai in A:
        L = Ai @ W + W @ Ai.T + 2 * spec.certificate.rho * W
        P = L - spec.g @ Y - Y.T @ spec.g.T if common_gain else V.T @ L @ V
        cons.append(0.5 * (P + P.T) << 0)
    status, _, _ = sy.solve_sdp(cp.Problem(cp.Minimize(k), cons))
    if status == "infeasible":
        return float("inf")
    return float(k.value) if status in ("optimal", "optimal_inaccurate") and k.value is not None else float("nan")


def main() -> None:
    name, scales = sys.argv[1], [float(a) for a in sys.argv[2:]] or [1.0]
    base = load_system(ROOT / "systems" / f"{name}.yaml")
    rows = []
    for s in scales:
        sp = scaled(base, s)
        ob = constant_metric_obstruction(sp)
        rows.append({"scale": s, "rho": sp.certificate.rho,
                     "cond_any_controller": f"{least_condition(sp, False):.4g}",
                     "cond_common_gain": f"{least_condition(sp, True):.4g}",
                     "obstruction": "n/a" if ob is None else (f"proved, cond(M) < {ob.kappa:.3g}" if ob.proved
                                                              else "not proved"),
                     "states": "" if ob is None else ob.states})
        print(rows[-1], flush=True)
    print(table(rows, list(rows[0])))
    print("inf: no such W with cond <= 1e7 on the grid; nan: the SDP solvers gave no answer")


if __name__ == "__main__":
    main()
