"""Issue 30: `ccmcert track` on every shipped reference with its system's shipped certificate, and
optionally `simulate --reference` from N starts in each certified tube. Prints a table and
writes bench/out/tracking.json.

    python bench/tracking.py                 # the verdicts and tubes (about a minute on 2 cores)
    python bench/tracking.py --simulate 50   # and 50 rollouts per certified tube (minutes each)

Columns: the verdict, the largest initial error r0 (M-norm), sup |e|_M over the span, the offset
(sup |e|_M / rho), the margin that binds (where, when), the time segments, the seconds; with
--simulate, whether every start stayed within r(t) and the limits, and max |x - x_d|_M / r(t).
"""

from __future__ import annotations

import argparse
import time

import torch

from _common import ROOT, machine, table, write_json
from ccmcert.artifact.artifact import load_certificate
from ccmcert.sim.tracked import simulate_tracking
from ccmcert.track.tracking import load_reference, track


def one(ref_path, n_sim: int) -> dict:
    system = ref_path.parent.name
    cert = load_certificate(ROOT / "certificates" / f"{system}.pt")
    ref = load_reference(ref_path, cert.system)
    res = track(cert, ref)
    m = res.state_margin
    row = {"reference": f"{system}/{ref_path.stem}", "verdict": res.verdict, "r0": res.r0, "residual": res.residual,
           "offset": res.offset, "binds": None if m is None else f"{m.what} at t = {m.t:.3g}",
           "segments": res.segments, "seconds": round(res.seconds, 1),
           "reason": res.reason if not res.certified else ""}
    if n_sim and res.certified:
        t0 = time.time()
        run = simulate_tracking(cert, ref, res, n=n_sim)
        row.update(sim_ok=run.ok, worst_ratio=run.worst_ratio, sim_seconds=round(time.time() - t0, 1))
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--simulate", type=int, default=0, metavar="N", help="rollouts per certified tube")
    args = ap.parse_args()
    torch.set_num_threads(1)
    rows = [one(p, args.simulate) for p in sorted((ROOT / "references").glob("*/*.yaml"))]
    cols = ["reference", "verdict", "r0", "residual", "offset", "binds", "segments", "seconds"]
    if args.simulate:
        cols += ["sim_ok", "worst_ratio", "sim_seconds"]
    print(table(rows, cols))
    for r in rows:
        if r["reason"]:
            print(f"{r['reference']}: {r['reason']}")
    print(write_json("tracking", {"machine": machine(), "rows": rows}))


if __name__ == "__main__":
    main()
