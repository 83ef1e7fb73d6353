"""`verify`: re-check a certificate file from its weights, never trusting its numbers.

Recomputes Algorithm 1's bounds, L, U, c1, c2, eta, the verdict (leaf re-check of the
stored proof, a fresh search, or Theorem 2) and the region of attraction; any recorded
number that disagrees with the recomputation beyond `tolerance` is named, and the
verdict is then not CERTIFIED.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from . import __version__
from .artifact import Certificate, unpack_bits
from .certify import (FALSIFIED, RECORD_GRID_POINTS, UNKNOWN, Proof, Report, falsify, recheck_leaves,
                      region_of_attraction, region_search, theorem2, theorem2_numbers)

DTYPE = torch.float64


@dataclass
class VerifyResult:
    report: Report
    recorded_verdict: str
    disagreements: list = field(default_factory=list)
    numbers: dict = field(default_factory=dict)
    falsifier: dict | None = None
    equilibrium_residual: float = 0.0
    seconds: float = 0.0

    def to_dict(self) -> dict:
        return {"verdict": self.report.verdict, "report": self.report.to_dict(),
                "recorded_verdict": self.recorded_verdict, "disagreements": self.disagreements,
                "numbers": self.numbers, "falsifier": self.falsifier,
                "equilibrium_residual": self.equilibrium_residual, "seconds": self.seconds}


def _close(a, b, tol: float) -> bool:
    try:
        a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    except (TypeError, ValueError):
        return False
    if a.shape != b.shape:
        return False
    both_inf = np.isinf(a) & np.isinf(b) & (np.sign(a) == np.sign(b))
    with np.errstate(invalid="ignore"):
        ok = both_inf | (np.abs(a - b) <= tol * (1.0 + np.abs(a)))
    return bool(ok.all())


def equilibrium_residual(loop) -> float:
    dyn = loop.dynamics
    with torch.no_grad():
        xs = dyn.x_star[None]
        return float((dyn.f(xs) + loop.controller(xs) @ dyn.g.T).norm())


def verify_certificate(cert: Certificate, search: bool = False, falsify_n: int = 0, seed: int = 0,
                       tolerance: float = 1e-9, progress=None, max_boxes: int | None = None,
                       max_memory: int | None = None) -> VerifyResult:
    t0 = time.time()
    rec, spec = cert.record, cert.system
    loop = cert.loop()
    domain = cert.domain
    disagreements: list[str] = []

    nums = theorem2_numbers(loop, domain, max_points=RECORD_GRID_POINTS.get(cert.method, RECORD_GRID_POINTS["thm2"]))
    for key in ("L", "U", "du_L", "du_U", "c1", "c2"):
        if key in rec and not _close(nums[key].tolist() if torch.is_tensor(nums[key]) else nums[key],
                                     rec[key].tolist() if torch.is_tensor(rec[key]) else rec[key], tolerance):
            disagreements.append(key)
    if not _close(-(nums["c1"] + nums["c2"]), rec["eta"], tolerance):
        disagreements.append("eta")
    if not np.allclose(domain.numpy(), spec.domain, rtol=0, atol=0):
        disagreements.append("domain (differs from the embedded system file's domain)")
    if abs(cert.rho - spec.certificate.rho) > 0 and cert.method == spec.certificate.method:
        disagreements.append("rho (differs from the embedded system file's certificate.rho)")

    resid = equilibrium_residual(loop)
    scale = 1.0 + float(loop.dynamics.f(loop.dynamics.x_star[None]).norm())
    if cert.method == "thm2":
        report = theorem2(loop, domain, numbers=nums)
    elif search:
        report = region_search(loop, domain, cert.delta, max_boxes or spec.certificate.max_boxes,
                               spec.certificate.max_depth, progress=progress, max_memory=max_memory)
    elif rec["proof"] is None:
        report = Report(UNKNOWN, "box", cert.rho, "the file holds no proof (no certified partition of X); "
                        "`ccmcert verify --search` searches for one")
    else:
        pr = rec["proof"]
        try:
            bits = unpack_bits(pr["bits"], int(pr["n_bits"]))
            margins = pr["margins"].numpy().astype(np.float64)
            dims = pr["dims"].numpy().astype(np.uint8)
        except KeyError as exc:
            report = Report(UNKNOWN, "box", cert.rho, f"field proof is malformed: it has no {exc} entry")
        except (TypeError, ValueError, AttributeError) as exc:
            report = Report(UNKNOWN, "box", cert.rho, f"field proof is malformed: {exc}")
        else:
            report = recheck_leaves(loop, domain, Proof(bits, margins, dims), cert.delta, tolerance=tolerance,
                                    progress=progress, max_memory=max_memory)
            ev = report.evidence or {}
            made_by = str(rec.get("versions", {}).get("ccmcert", "?"))
            if not report.certified and ev.get("failed_leaves") == 0 and ev.get("max_margin_disagreement", 0) > 0 \
                    and made_by != __version__:
                report.reason += (f" (the file was written by ccmcert {made_by}, this is ccmcert {__version__}, whose "
                                  "bounds differ; every stored leaf still passes: `ccmcert verify --search` "
                                  "certifies afresh, or train again)")

    if resid > 1e-9 * scale and report.certified:
        report = Report(UNKNOWN, report.method, cert.rho,
                        f"the controller does not hold the equilibrium: |f(x*) + g u(x*)| = {resid:.3g}, "
                        "so contraction does not certify convergence to x*", evidence=report.evidence)

    fals = None
    if falsify_n > 0:
        fals = falsify(loop, domain, loop.dynamics.x_star, falsify_n, seed=seed)
        if fals["counterexample"]:
            report = Report(FALSIFIED, report.method, cert.rho,
                            f"the falsifier found lambda_max(Q(x)) = {fals['worst_lambda']:.6g} > 0 at x = {fals['worst_x']}",
                            evidence=report.evidence, counterexample=fals["worst_x"],
                            counterexample_lambda=fals["worst_lambda"])

    if report.certified:
        report.roa = region_of_attraction(loop, domain, loop.dynamics.x_star)
        rec_roa = rec.get("roa")
        if rec_roa is None or not _close(report.roa["ball_radius"], rec_roa.get("ball_radius", math.nan), 1e-6):
            disagreements.append("roa")
    if disagreements and report.certified:
        report = Report(UNKNOWN, report.method, cert.rho,
                        f"recorded fields disagree with the recomputation: {', '.join(disagreements)}; "
                        "the file was altered or made by another build, so it is not certified as it stands",
                        evidence=report.evidence)
    numbers = {"c1": nums["c1"], "c2": nums["c2"], "eta": -(nums["c1"] + nums["c2"]),
               "L": nums["L"].tolist(), "U": nums["U"].tolist(),
               "du_L": nums["du_L"].tolist(), "du_U": nums["du_U"].tolist()}
    return VerifyResult(report, str(rec["verdict"].get("verdict")), disagreements, numbers, fals, resid,
                        time.time() - t0)
