"""The rates rho at which each global certificate (X = R^n) holds (docs/results.md, "Global
certificates"): `ccmcert train FILE --rho R --time-limit 30` on a grid of rates (each run's verdict
is verify's), the file's defaults otherwise. A grid, not a bisection: the LQR part is designed
for the rate (it shifts the linearization by rho), so a lower rate is not always easier.

    python bench/global_rate.py                       # the global files (a few minutes)
    python bench/global_rate.py pendulum_global       # one
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import torch

from _common import ROOT, machine, run_cli, table, write_json

FILES = ("pendulum_global", "pendulum_global:auto", "inverted_pendulum_global", "coupled_oscillators_box")
# NAME:auto is the file with controller.prestabilize: auto (the default) in place of its lqr
RATES = (0.1, 0.2, 0.5, 1.0, 2.0, 5.0)
TIME_LIMIT = 30


def system_file(name: str, tmp: Path) -> Path:
    stem, _, variant = name.partition(":")
    path = ROOT / "systems" / f"{stem}.yaml"
    if variant != "auto":
        return path
    out = tmp / f"{stem}-auto.yaml"
    out.write_text(path.read_text().replace("prestabilize: lqr", "prestabilize: auto"))
    return out


def one(name: str, rho: float, tmp: Path) -> dict:
    out = tmp / f"{name.replace(':', '-')}-{rho:g}.pt"
    rc, secs, _ = run_cli("train", system_file(name, tmp), "-o", out, "--rho", rho, "--time-limit", TIME_LIMIT)
    row = {"system": name, "rho": rho, "exit": rc, "train_s": f"{secs:.1f}"}
    if out.exists():
        rec = torch.load(out, weights_only=True)
        ev = rec["verdict"].get("evidence") or {}
        row.update(verdict=rec["verdict"]["verdict"], leaves=ev.get("leaves", ""),
                   network_zero=bool(rec["controller"]["state"]["W_o"].abs().max() == 0))
    return row


def main() -> None:
    names = sys.argv[1:] or list(FILES)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in names:
            for rho in RATES:
                rows.append(one(n, rho, Path(tmp)))
                print(rows[-1], flush=True)
    print(table(rows, ["system", "rho", "verdict", "exit", "train_s", "leaves", "network_zero"]))
    print("machine:", machine())
    print("wrote", write_json("global-rate", {"rows": rows, "machine": machine()}))


if __name__ == "__main__":
    main()
