"""The results table of issue 3 item 6 (docs/results.md): train every shipped system with
its defaults, and push the domains of the paper's systems outwards until certification
stops. Prints a table and writes bench/out/results.json.

    python bench/results.py                 # everything (tens of minutes on 2 cores)
    python bench/results.py pendulum        # one family
"""

from __future__ import annotations

import re
import sys
import tempfile
from pathlib import Path

import torch

from _common import ROOT, machine, run_cli, table, write_json
from ccmcert.region.region import in_region

TIME_LIMIT = 300  # seconds of training per run (--time-limit)


def _with_domain(text: str, domain: dict[str, str]) -> str:
    for state, pair in domain.items():
        text, k = re.subn(rf"(?m)^(\s+){state}: \[.*\]$", rf"\g<1>{state}: {pair}", text)
        assert k == 1, (state, text)
    return text


def run(name: str, text: str, time_limit: float, tmp: Path, extra_point=None) -> dict:
    sysf = tmp / f"{name}.yaml"
    sysf.write_text(text)
    cert = tmp / f"{name}.pt"
    rc, secs, out = run_cli("train", sysf, "-o", cert, "--time-limit", time_limit)
    row = {"run": name, "exit": rc, "train_s": f"{secs:.1f}"}
    if not cert.exists():
        row["verdict"] = "no file"
        return row
    rec = torch.load(cert, weights_only=True)
    v = rec["verdict"]
    ev = {**((rec.get("training") or {}).get("search") or {}).get("evidence", {}), **v.get("evidence", {})}
    pre = (rec.get("training") or {}).get("prestabilization") or {}
    row["linear"] = f"{pre.get('kind', '')}: {(pre.get('baseline') or {}).get('verdict', '')}"
    row.update(verdict=v["verdict"], boxes=ev.get("boxes", ""), leaves=ev.get("leaves", ""),
               certified=f"{100 * ev.get('certified_fraction', 0):.1f}%" if "certified_fraction" in ev else "",
               rho=rec["rho"], domain=[[round(a, 3), round(b, 3)] for a, b in rec["domain"].tolist()])
    rc_v, t_v, _ = run_cli("verify", cert, "--falsify", 100000)
    row.update(verify_exit=rc_v, verify_s=f"{t_v:.1f}")
    roa = rec.get("roa")
    if roa:
        row["ball_R"] = f"{roa['ball_radius']:.3g}"
        ell = roa.get("ellipsoid")
        if ell and ell.get("semi_axes"):
            row["ellipsoid_axes"] = [round(a, 3) for a in ell["semi_axes"]]
        r_p = roa.get("equilibrium_radius_M")
        if r_p is not None and roa.get("equilibrium_residual", 0.0) > 1e-6:
            row["r_p"] = f"{r_p:.3g}"
        if extra_point is not None:
            row["x0_in_region"] = bool(in_region(roa, torch.tensor([extra_point], dtype=torch.float64))[0])
    return row


def families() -> dict:
    pend = (ROOT / "systems/pendulum.yaml").read_text()
    inv = (ROOT / "systems/inverted_pendulum.yaml").read_text()
    m3 = (ROOT / "systems/manchester3d.yaml").read_text()
    quad = (ROOT / "systems/quadrotor10.yaml").read_text()

    def quad_box(k: float) -> str:
        # the hover box scaled by k: positions and velocities +- 0.2 k, thrust grav +- 0.2 k, angles +- 0.05 k
        d = {s: f"[-{0.2 * k:g}, {0.2 * k:g}]" for s in ("px", "py", "pz", "vx", "vy", "vz")}
        d["f"] = f"[grav - {0.2 * k:g}, grav + {0.2 * k:g}]"
        d.update({s: f"[-{0.05 * k:g}, {0.05 * k:g}]" for s in ("phi", "theta", "psi")})
        return _with_domain(quad, d)
    fam = {
        "pendulum": [("pendulum (default domain)", pend, None)] + [
            (f"pendulum [x* +- pi] x [-{w}, {w}]", _with_domain(pend, {"theta": "[pi/4 - pi, pi/4 + pi]", "omega": f"[-{w}, {w}]"}), None)
            for w in (8, 16, 32)],
        "inverted_pendulum": [("inverted pendulum (default domain)", inv, None)] + [
            (f"inverted pendulum [x* +- pi] x [-{w}, {w}]", _with_domain(inv, {"theta": "[2 - pi, 2 + pi]", "omega": f"[-{w}, {w}]"}), None)
            for w in (8, 16)],
        "manchester3d": [(f"manchester3d [-{h}, {h}]^3", _with_domain(m3, {s: f"[-{h}, {h}]" for s in ("x1", "x2", "x3")}),
                          [10.0, 10.0, 10.0]) for h in (2, 3, 4, 5)],
        "quadrotor10": [("quadrotor10 (default hover box)", quad, None)] + [
            (f"quadrotor10 hover box x {k}", quad_box(k), None) for k in (2, 4, 8)],
        "others": [(p.stem, p.read_text(), None) for p in sorted((ROOT / "systems").glob("*.yaml"))
                   if p.stem in ("vanderpol", "pvtol", "coupled_oscillators")],
        # issue 15: g(x) and uncertain parameters
        "plants": [(s, (ROOT / f"systems/{s}.yaml").read_text(), None)
                   for s in ("cartpole", "quadrotor2d", "two_link_arm", "pendulum_uncertain")],
        # issue 16: global certificates (X = R^n), and what cannot be global
        "global": [(s, (ROOT / f"systems/{s}.yaml").read_text(), [100.0, 100.0])
                   for s in ("pendulum_global", "inverted_pendulum_global", "coupled_oscillators", "coupled_oscillators_box")]
        + [("pendulum_global, tau in [-1.5, 2.5]", (ROOT / "systems/pendulum_global.yaml").read_text().replace(
            "certificate:", "input_bounds: {tau: [-1.5, 2.5]}\ncertificate:"), None),
           ("manchester3d on R^3", _with_domain(m3, {s: "[-.inf, .inf]" for s in ("x1", "x2", "x3")}), None)],
    }
    return fam


def main() -> None:
    which = sys.argv[1:] or list(families())
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for fam in which:
            for name, text, pt in families()[fam]:
                row = run(re.sub(r"[^A-Za-z0-9_]+", "_", name), text, TIME_LIMIT, Path(tmp), pt)
                row["run"] = name
                rows.append(row)
                print(row, flush=True)
    cols = ["run", "verdict", "rho", "linear", "train_s", "boxes", "leaves", "certified", "verify_exit", "verify_s", "ball_R",
            "ellipsoid_axes", "r_p", "x0_in_region"]
    print(table(rows, cols))
    print("machine:", machine())
    print("wrote", write_json("results-" + "-".join(which), {"rows": rows, "machine": machine()}))


if __name__ == "__main__":
    main()
