"""The largest rate rho at which each global certificate (X = R^n) holds (docs/results.md,
"Global certificates"): bisection on `ccmcert train FILE --rho R` (each run's verdict is verify's),
with the defaults of the file otherwise.

    python bench/global_rate.py                       # the three global files (a few minutes)
    python bench/global_rate.py pendulum_global       # one
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import torch

from _common import ROOT, machine, run_cli, table, write_json

FILES = ("pendulum_global", "inverted_pendulum_global", "coupled_oscillators_box")
LO, HI, STEPS = 0.05, 20.0, 9  # bisection in log(rho)


def certified(name: str, rho: float, tmp: Path) -> tuple[bool, float, dict]:
    out = tmp / f"{name}-{rho:.6g}.pt"
    rc, secs, _ = run_cli("train", ROOT / "systems" / f"{name}.yaml", "-o", out, "--rho", rho, "--time-limit", 120)
    ev = {}
    if out.exists():
        rec = torch.load(out, weights_only=True)
        ev = {**(rec["verdict"].get("evidence") or {}), "network_zero": bool(rec["controller"]["state"]["W_o"].abs().max() == 0)}
    return rc == 0, secs, ev


def largest_rate(name: str, tmp: Path) -> dict:
    lo, hi, last = LO, HI, {}
    ok, secs, ev = certified(name, lo, tmp)
    if not ok:
        return {"system": name, "largest_rho": f"< {LO}"}
    for _ in range(STEPS):
        mid = (lo * hi) ** 0.5
        ok, secs, ev = certified(name, mid, tmp)
        if ok:
            lo, last = mid, {"train_s": f"{secs:.1f}", "leaves": ev.get("leaves"), "network_zero": ev.get("network_zero")}
        else:
            hi = mid
    return {"system": name, "largest_rho": f"{lo:.3g}", "first_failing": f"{hi:.3g}", **last}


def main() -> None:
    names = sys.argv[1:] or list(FILES)
    with tempfile.TemporaryDirectory() as tmp:
        rows = [largest_rate(n, Path(tmp)) for n in names]
        for r in rows:
            print(r, flush=True)
    print(table(rows, ["system", "largest_rho", "first_failing", "train_s", "leaves", "network_zero"]))
    print("machine:", machine())
    print("wrote", write_json("global-rate", {"rows": rows, "machine": machine()}))


if __name__ == "__main__":
    main()
