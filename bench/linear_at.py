"""Every linear design ccmcert has, alone (network output zero), on x* + s (X - x*) of a shipped
system: training's candidates (ccmcert.design.prestabilize.candidates: the roundest-metric LMI, the
LQR), then the high-gain design that `auto` tries after them (prestabilize.high_gain), each
checked by the branch and bound with bench/lmi.py's budget (frontier.linear_report). Prints a
table: the design's message (cond(M), |K|), the verdict, seconds, boxes, leaves, and the share
of the box certified.

    python bench/linear_at.py quadrotor_hcd_steep 0.875 0.96875 1
"""

from __future__ import annotations

import sys
import time

import torch

from _common import ROOT, machine, table
from ccmcert.design import prestabilize as ps
from ccmcert.model.spec import load_system
from frontier import linear_report, scaled


def designs(spec) -> list:
    return [*ps.candidates(spec), ps.high_gain(spec)]


def check(spec, pre) -> dict:
    if pre is None:
        return {"design": "high-gain", "message": "not tried: input limits, g(x), or infeasible on the samples"}
    t = time.perf_counter()
    rep = linear_report(spec, pre)
    ev = rep.evidence
    cond = (pre.lmi or {}).get("cond_M")
    return {"design": pre.kind, "message": pre.message[:70], "verdict": str(rep.verdict),
            "cond_M": "" if cond is None else f"{cond:.3g}", "K": f"{float(pre.K.norm()):.3g}",
            "seconds": f"{time.perf_counter() - t:.1f}", "boxes": ev.get("boxes"), "leaves": ev.get("leaves") or "",
            "certified": f"{ev.get('certified_fraction', 0.0):.4f}"}


def main() -> None:
    torch.set_num_threads(1)
    name, scales = sys.argv[1], [float(a) for a in sys.argv[2:]] or [1.0]
    base = load_system(ROOT / "systems" / f"{name}.yaml")
    rows = []
    for s in scales:
        spec = scaled(base, s)
        for pre in designs(spec):
            rows.append({"scale": s, **check(spec, pre)})
            print(rows[-1], flush=True)
    print(table(rows, ["scale", "design", "cond_M", "K", "verdict", "seconds", "boxes", "leaves", "certified",
                       "message"]))
    print("machine:", machine())


if __name__ == "__main__":
    main()
