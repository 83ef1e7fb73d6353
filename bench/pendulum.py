"""Benchmark of issue 3 item 7: train and verify the pendulum; verifier throughput and the
share of time in each stage of the per-box test. Prints a table and writes bench/out/pendulum.json.

    python bench/pendulum.py
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import torch

torch.set_num_threads(1)  # as the CLI does: many small batched ops

from _common import ROOT, machine, run_cli, table, write_json
from ccmcert.artifact.artifact import load_certificate
from ccmcert.claims.bounds import q_upper_bound
from ccmcert.model.enclosures import controller_jacobian_box
from ccmcert.arith.interval import Interval


def stage_times(cert, B: int = 1024, reps: int = 5) -> dict:
    loop = cert.loop()
    dyn, n = loop.plant, cert.system.n
    dom = cert.domain
    gen = torch.Generator().manual_seed(0)
    c = dom[:, 0] + torch.rand(B, n, generator=gen, dtype=torch.float64) * (dom[:, 1] - dom[:, 0])
    w = 0.005 * (dom[:, 1] - dom[:, 0])
    box = Interval(c - w, c + w)
    out = {}
    with torch.no_grad():
        for name, fn in [("df/dx enclosure", lambda: (dyn.jacobian_box(box), dyn.jacobian_affine(box))),
                         ("du/dx enclosure", lambda: controller_jacobian_box(loop.controller, box)),
                         ("whole test", lambda: q_upper_bound(loop, box))]:
            fn()
            t = time.perf_counter()
            for _ in range(reps):
                fn()
            out[name] = (time.perf_counter() - t) / reps
    total = out["whole test"]
    rest = total - out["df/dx enclosure"] - out["du/dx enclosure"]
    return {"boxes_per_second": B / total, "batch": B,
            "share": {"df/dx enclosure": out["df/dx enclosure"] / total, "du/dx enclosure": out["du/dx enclosure"] / total,
                      "two rotated tests (interval and affine centres), majorant, Rohn": rest / total}}


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        cert_path = Path(tmp) / "p.pt"
        rc_t, t_train, _ = run_cli("train", ROOT / "systems/pendulum.yaml", "-o", cert_path)
        rc_v, t_verify, _ = run_cli("verify", cert_path)
        rc_f, t_fals, _ = run_cli("verify", cert_path, "--falsify", 100000)
        rc_h, t_help, _ = run_cli("--help")
        cert = load_certificate(cert_path)
        st = stage_times(cert)
        proof = cert.record.proof_forest()
        leaves = proof.n_leaves if proof is not None else 0
    rows = [
        {"figure": "train systems/pendulum.yaml (wall, s)", "value": f"{t_train:.1f}", "target": "< 180", "exit": rc_t},
        {"figure": "verify p.pt, leaf re-check (wall incl. start-up, s)", "value": f"{t_verify:.2f}", "target": "< 5", "exit": rc_v},
        {"figure": "verify p.pt --falsify 100000 (wall, s)", "value": f"{t_fals:.2f}", "target": "", "exit": rc_f},
        {"figure": "ccmcert --help (start-up alone, s)", "value": f"{t_help:.2f}", "target": "", "exit": rc_h},
        {"figure": "leaves in the proof", "value": leaves, "target": "", "exit": ""},
        {"figure": f"verifier boxes/s (batch {st['batch']})", "value": f"{st['boxes_per_second']:.0f}", "target": "", "exit": ""},
    ] + [{"figure": f"share of time: {k}", "value": f"{100 * v:.0f}%", "target": "", "exit": ""} for k, v in st["share"].items()]
    print(table(rows, ["figure", "value", "target", "exit"]))
    print("machine:", machine())
    print("wrote", write_json("pendulum", {"rows": rows, "stages": st, "machine": machine()}))


if __name__ == "__main__":
    main()
