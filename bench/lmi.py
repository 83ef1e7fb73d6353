"""The linear baseline of issue 12: for every shipped system (method box), the robust
contraction LMI's K and M (ccmcert/design/synthesis.py) with the network output zero, checked by
ccmcert's own branch and bound on the file's X. Prints a table and writes bench/out/lmi.json.

    python bench/lmi.py                      # every system in systems/ (a few minutes on 2 cores)
    python bench/lmi.py pendulum quadrotor_hcd

Columns: the Jacobian samples (count; 'hull' when their convex hull provably holds df/dx
over X), the SDP's time and margin at the file's rho, the gain bound |Y|_F <= y_max of the
design (1000; 100 where the first design was not certified: large gains widen the
verifier's enclosures), the verdict of region_search on X at that rho (time, boxes,
leaves), and a coarse scan of rho: the largest rate at which the LMI is feasible AND
region_search certifies, and what stopped the scan at the next rate.
"""

from __future__ import annotations

import sys
import time

import torch

from _common import ROOT, machine, table, write_json
from ccmcert.design import synthesis as sy
from ccmcert.claims.required import region_search
from ccmcert.model.spec import load_system

sys.path.insert(0, str(ROOT / "tests"))
from problems import linear_closed_loop  # noqa: E402  the one place that builds ccmcert's loop classes

RATES = (0.01, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0, 20.0)
POINTS = 5             # grid points per coordinate df/dx depends on
MAX_BOXES = 500_000
GAIN_BOUNDS = (1000.0, 100.0)  # y_max of the design; the smaller one is tried only where the first is not certified
TIME_LIMIT = 120.0     # seconds per region_search (the verdict is UNKNOWN past it)


def design(spec, samples, rho: float, y_max: float = GAIN_BOUNDS[0]) -> sy.LmiResult:
    return sy.robust_contraction_lmi(samples.A, spec.g, rho, y_max=y_max)


def check(spec, r: sy.LmiResult, rho: float):
    loop = linear_closed_loop(spec, r.K, r.M, rho)
    c = spec.certificate
    return region_search(loop, loop.plant.domain, c.delta, MAX_BOXES, c.max_depth, time_limit=TIME_LIMIT)


def certified_design(spec, samples, rho: float) -> tuple[sy.LmiResult, object | None, float]:
    """The design at rho with the default gain bound, and, if the branch and bound does not
    certify it, with the smaller one (large gains widen the verifier's enclosures): the
    last design, its report (None if the LMI is infeasible) and its y_max."""
    r, rep, y = None, None, GAIN_BOUNDS[0]
    for y in GAIN_BOUNDS:
        r = design(spec, samples, rho, y)
        if not r.feasible:
            break
        rep = check(spec, r, rho)
        if rep.certified:
            break
    return r, (rep if r.feasible else None), y


def scan(spec, samples) -> tuple[float | None, str, list[dict]]:
    """The coarse scan: stops at the first rate where the LMI is infeasible or the branch
    and bound does not certify (both are monotone in rho for a fixed design; the design
    changes with rho, so this is the largest rate on the scan, not a sharp threshold)."""
    best, stop, trail = None, "", []
    for rho in RATES:
        r, rep, y = certified_design(spec, samples, rho)
        step = {"rho": rho, "y_max": y, "margin": r.margin, "sdp_s": round(r.seconds, 2), "rate_bound": r.rate_bound}
        trail.append(step)
        if rep is None:
            stop = f"LMI infeasible at {rho:g} (margin {r.margin:.3g})"
            break
        step.update(verdict=rep.verdict, bb_s=round(rep.seconds, 1), boxes=rep.evidence.get("boxes"),
                    leaves=rep.evidence.get("leaves"))
        if not rep.certified:
            stop = f"{rep.verdict} at {rho:g}"
            break
        best = rho
    return best, stop or f"certified up to the scan's end {RATES[-1]:g}", trail


def skipped(spec) -> str | None:
    """Why a system is left out of the linear comparison (method thm2, or an unbounded domain), or None."""
    if spec.certificate.method != "box" or not spec.bounded:
        return f"skipped: method {spec.certificate.method}, {'bounded' if spec.bounded else 'unbounded'} domain"
    return None


def row(path) -> dict:
    spec = load_system(path)
    out = {"system": spec.name, "n": spec.n, "rho": spec.certificate.rho}
    if skipped(spec):
        out["note"] = skipped(spec)
        return out
    t = time.perf_counter()
    samples = sy.jacobian_samples(spec, POINTS)
    out["samples"] = f"{len(samples.A)}{' hull' if samples.covers else ''}"
    out["sample_s"] = f"{time.perf_counter() - t:.2f}"
    r, rep, y = certified_design(spec, samples, spec.certificate.rho)
    out.update(sdp_s=f"{r.seconds:.2f}", margin=f"{r.margin:.4g}", y_max=y, lmi=r.message)
    if rep is not None:
        out.update(verdict=rep.verdict, bb_s=f"{rep.seconds:.1f}", boxes=rep.evidence.get("boxes", ""),
                   leaves=rep.evidence.get("leaves", ""))
    else:
        out["verdict"] = "LMI infeasible"
    best, stop, trail = scan(spec, samples)
    out.update(largest_rho=best if best is not None else "none", stops=stop, scan=trail)
    return out


def main() -> None:
    torch.set_num_threads(1)
    names = sys.argv[1:]
    paths = [ROOT / "systems" / f"{n}.yaml" for n in names] if names else sorted((ROOT / "systems").glob("*.yaml"))
    rows = []
    for p in paths:
        rows.append(row(p))
        print({k: v for k, v in rows[-1].items() if k not in ("scan", "lmi")}, flush=True)
    cols = ["system", "n", "rho", "samples", "sdp_s", "margin", "y_max", "verdict", "bb_s", "boxes", "leaves",
            "largest_rho", "stops", "note"]
    print(table(rows, cols))
    print("margin by rho (SDP seconds):")
    for r in rows:
        if "scan" in r:
            print(f"  {r['system']}: " + ", ".join(f"{s['rho']:g}: {s['margin']:.4g} ({s['sdp_s']} s"
                                                   f"{', y_max ' + format(s['y_max'], 'g') if s['y_max'] != GAIN_BOUNDS[0] else ''})"
                                                   for s in r["scan"]))
    print("machine:", machine())
    print("wrote", write_json("lmi", {"rows": rows, "machine": machine(), "points": POINTS, "rates": RATES}))


if __name__ == "__main__":
    main()
