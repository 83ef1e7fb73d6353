"""The corrected Theorem 2 (docs/theory.md, section 4): Algorithm 1's global bounds of du/dx,
element-wise bounds [L, U] of Y = M g du/dx + Mdot / 2 over X, c1 and c2 (ccmcert.claims.gridbound),
and the Gershgorin rows 2 U_ii + sum_{j != i} max(|L_ij + L_ji|, |U_ij + U_ji|) + c1 + c2 < 0."""

from __future__ import annotations

import time

import torch

from ccmcert.arith import interval as iv
from ccmcert.arith._rounding import UNIT
from ccmcert.model.enclosures import algorithm1
from ccmcert.claims.gridbound import grid_bound
from ccmcert.arith.interval import Interval
from ccmcert.model.loop import ClosedLoop
from ccmcert.claims.report import CERTIFIED, UNKNOWN, Report

# Grid size behind the c1, c2 that a certificate file records and verify recomputes: fine for
# Theorem 2, whose verdict rests on them; coarse for the box method, where they are only reported.
RECORD_GRID_POINTS = {"thm2": 1_000_000, "box": 100_000}
RECORD_GRID_WORK = {"thm2": 10**9, "box": 2_000_000}  # points x n^2: the box method's c1, c2 are only reported


def record_grid_points(method: str, n: int) -> int:
    """The grid budget behind the c1, c2 a certificate records (and verify recomputes)."""
    method = method if method in RECORD_GRID_POINTS else "thm2"
    return max(1, min(RECORD_GRID_POINTS[method], RECORD_GRID_WORK[method] // (n * n)))


def theorem2_numbers(loop: ClosedLoop, domain: torch.Tensor, resolution: int = 201,
                     max_points: int = RECORD_GRID_POINTS["thm2"]) -> dict:
    """The quantities of Theorem 2 (docs/theory.md, section 4): Algorithm 1's bounds of du/dx,
    element-wise bounds [L, U] of Y = M g du/dx + Mdot / 2 over X, and c1, c2."""
    dyn, ctrl, metric = loop.plant, loop.controller, loop.metric
    with torch.no_grad():
        du = algorithm1(ctrl)
        whole = Interval(domain[None, :, 0], domain[None, :, 1])
        # where g varies, its enclosure over X (the numbers are then reported, never a proof: theorem2 refuses)
        gdu = iv.matmul(dyn.g_box(whole)[0], du) if dyn.g_varies else iv.matmul_point(dyn.g, du)
        me = metric.enclose(whole, loop.flow_box(whole))
        Y = me.plus_mdot(me.times(gdu), 0.5)
        gb = grid_bound(dyn, metric, loop.rho, domain, resolution, max_points=max_points)
    n = dyn.n
    return {"L": Y.lo.reshape(n, n), "U": Y.hi.reshape(n, n), "du_L": du.lo, "du_U": du.hi, "c1": gb.c1, "c2": gb.c2, "grid_bound": gb}


def theorem2(loop: ClosedLoop, domain: torch.Tensor, resolution: int = 201, numbers: dict | None = None) -> Report:
    """The corrected Theorem 2: Q < 0 on X if for every row i
    2 U_ii + sum_{j != i} max(|L_ij + L_ji|, |U_ij + U_ji|) + c1 + c2 < 0."""
    t0 = time.time()
    n, m = loop.plant.n, loop.plant.m
    if loop.plant.g_varies:
        return Report(UNKNOWN, "thm2", loop.rho, "Theorem 2 needs a constant g (its bound of M g du/dx takes g as one "
                      "matrix, and A has no sum_j u_j dg_j/dx term); use certificate.method: box")
    nums = numbers or theorem2_numbers(loop, domain, resolution)
    L, U, c1, c2, gb = nums["L"], nums["U"], nums["c1"], nums["c2"], nums["grid_bound"]
    sL, sU = L + L.T, U + U.T
    off = torch.maximum(sL.abs(), sU.abs())
    off = off - torch.diag(off.diagonal())
    rows = 2.0 * U.diagonal() + off.sum(1) + c1 + c2
    rows = rows + 8 * (n + 4) * UNIT * (2.0 * U.diagonal().abs() + off.sum(1) + abs(c1) + abs(c2))
    evidence = {"c1": c1, "c2": c2, "eta": -(c1 + c2), "rows": rows.tolist(), "grid_bound": gb.to_dict()}
    if bool(torch.isfinite(rows).all()) and bool((rows < 0).all()):
        scope = "all of R^n" if not bool(torch.isfinite(domain).any()) else "X"
        return Report(CERTIFIED, "thm2", loop.rho,
                      f"Theorem 2 holds on {scope}: every row 2 U_ii + sum_j max(|L_ij+L_ji|, |U_ij+U_ji|) + c1 + c2 < 0 "
                      f"(worst row {float(rows.max()):.4g}, c1 = {c1:.4g}, c2 = {c2:.4g})",
                      evidence=evidence, seconds=time.time() - t0)
    failing = [i for i in range(n) if not (float(rows[i]) < 0)]
    reason = (f"Theorem 2 does not hold: rows {failing} are >= 0 (worst {float(rows.max()):.4g}; "
              f"c1 = {c1:.4g}, c2 = {c2:.4g}, c1 + c2 = {c1 + c2:.4g})")
    if m < n and c1 + c2 >= 0:
        reason += (f". No training can fix this: the system is under-actuated (m = {m} < n = {n}), so "
                   "Sym[M g du/dx] has a zero eigenvalue (for d in the kernel of du/dx, d^T Sym[M g du/dx] d = 0) "
                   "and Mdot(x*) = 0, so the Gershgorin rows cannot all be negative while c1 + c2 >= 0. "
                   "Theorem 2 certifies such a system only when its open loop already contracts in M "
                   "(c1 + c2 < 0). Use certificate.method: box, which certifies a region instead.")
        evidence["structural_limit"] = True
    return Report(UNKNOWN, "thm2", loop.rho, reason, evidence=evidence, seconds=time.time() - t0)
