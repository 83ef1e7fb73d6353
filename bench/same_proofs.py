"""Fingerprints of the proofs ccmcert finds, to compare two versions of the code bit for bit.

For every shipped system: the branch and bound on the untrained loop's linear part (the
search alone, seeded, no time limit) and, for the systems that train in seconds, a full
`ccmcert train` with the file's defaults; for each, the verdict, the leaves, the region and a
SHA-256 of the proof's split bits, split sides and every obligation's leaf margins. Run it at
two commits and diff the JSON:

    PYTHONPATH=/path/to/old python bench/same_proofs.py old.json
    PYTHONPATH=/path/to/new python bench/same_proofs.py new.json
    diff old.json new.json       # empty: the same proofs, bit for bit
"""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
TRAINED = ("pendulum", "pendulum_global", "vanderpol", "quadrotor_hcd", "pvtol", "quadrotor10")
BOXES, DEPTH = 20_000, 30


def _region_search():
    try:
        from ccmcert.claims.required import region_search  # 0.3.0 after issue 27
    except ImportError:
        from ccmcert.claims.search import region_search  # 0.3.0 before it
    return region_search


def fingerprint(trees) -> str:
    """SHA-256 of a proof's trees: bits, dims, and each obligation's margins (names sorted)."""
    h = hashlib.sha256()
    for t in trees:
        h.update(np.ascontiguousarray(t.bits).tobytes() + b"|" + np.ascontiguousarray(t.dims).tobytes())
        for k in sorted(t.margins):
            h.update(k.encode() + np.ascontiguousarray(t.margins[k], dtype=np.float64).tobytes())
    return h.hexdigest()


def searched(path: Path) -> dict:
    from ccmcert.design.prestabilize import linear_part
    from ccmcert.model.spec import load_system
    from ccmcert.train.train import build_loop

    spec = load_system(path)
    loop, _ = build_loop(spec, 0)
    lin = linear_part(loop)
    rep = _region_search()(lin, lin.plant.domain, spec.certificate.delta, BOXES, DEPTH)
    out = {"verdict": str(rep.verdict), "reason": rep.reason,
           "evidence": {k: v for k, v in rep.evidence.items() if k not in ("worst_box",)}}
    if rep.proof is not None:
        out.update(leaves=rep.proof.n_leaves, proof=fingerprint([rep.proof.top, *rep.proof.trees]))
    return out


def trained(path: Path, tmp: Path) -> dict:
    out = tmp / f"{path.stem}.pt"
    p = subprocess.run([sys.executable, "-m", "ccmcert", "train", str(path), "-o", str(out)], capture_output=True,
                       text=True, cwd=tmp)
    if not out.exists():
        return {"exit": p.returncode, "verdict": "no file", "stderr": p.stderr[-300:]}
    from ccmcert.artifact.artifact import read_record

    rec = read_record(out)
    roa = rec.roa or {}
    row = {"exit": p.returncode, "verdict": rec.verdict.get("verdict"), "reason": rec.verdict.get("reason"),
           "roa": {k: roa[k] for k in sorted(roa) if isinstance(roa[k], (int, float, str, type(None)))}}
    if rec.proof is not None:
        forest = rec.proof_forest()
        row.update(leaves=forest.n_leaves, proof=fingerprint([forest.top, *forest.trees]))
    return row


def main(out: str) -> None:
    torch.set_num_threads(1)
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        for path in sorted((ROOT / "systems").glob("*.yaml")):
            rows[path.stem] = {"search": searched(path)}
            if path.stem in TRAINED:
                rows[path.stem]["train"] = trained(path, Path(tmp))
            print(path.stem, rows[path.stem]["search"]["verdict"], rows[path.stem].get("train", {}).get("verdict", ""),
                  flush=True)
    Path(out).write_text(json.dumps(rows, indent=1, sort_keys=True, default=str) + "\n")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "same_proofs.json")
