"""The train-to-verdict comparison of issue 12, item 5: every shipped system trained with its
own file's settings, except controller.prestabilize, set to each of the modes compared (lqr
and auto; the file's own value is shown), with seed 0, through the library as `ccmcert train`
runs it (ccmcert.train.train.train, then record_from_training: the verdict the file would hold),
each run in a new Python process. Prints a table and writes bench/out/prestabilize.json.

    taskset -c 1 python bench/prestabilize.py                 # every system in systems/ (twice each)
    taskset -c 1 python bench/prestabilize.py pendulum manchester3d
    taskset -c 1 python bench/prestabilize.py --modes lqr,auto,none --repeat 3 pendulum

Columns: the file's own prestabilize (`file`), the mode asked for, the linear part training
actually used (TrainResult.prestabilization kind: auto and lmi fall back to LQR where the LMI
is infeasible, and auto skips the LMI above 12 states), the verifier's verdict on that linear
controller alone on X (the baseline line of `ccmcert train`; 'skipped' for method thm2 and
where train.linear_first is false), the train-to-verdict wall time (loading the file,
training, the falsifier and verify's checks of the record: the minimum over the repeats, all
repeats in `walls`), training's own seconds (what `ccmcert train` prints: it starts after the
linear part's design and baseline), rounds, the verdict, the leaves of the proof, and the LMI
design's seconds (cvxpy's import on first use, the Jacobian samples and the SDP). Timings are only as good as the machine is quiet: pin the run to
one core (taskset) and read the minimum.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import torch
import yaml

from _common import ROOT, machine, table, write_json
from ccmcert.errors import CcmcertError
from ccmcert.model.spec import loads_system
from ccmcert.train.train import record_from_training, train
from ccmcert.run import Run

SEED = 0
MODES = ("lqr", "auto")


def with_mode(text: str, mode: str) -> str:
    """The system file's text with controller.prestabilize set to `mode` (all else as written)."""
    data = yaml.safe_load(text)
    data["controller"] = {**(data.get("controller") or {}), "prestabilize": mode}
    return yaml.safe_dump(data, sort_keys=False)


def once(path: Path, mode: str) -> dict:
    t0 = time.perf_counter()
    text = with_mode(path.read_text(), mode)
    spec = loads_system(text, str(path))
    result = train(spec, Run(seed=SEED))
    _, final = record_from_training(spec, result, Run(seed=SEED))
    wall = time.perf_counter() - t0
    pre = result.prestabilization or {}
    base = pre.get("baseline") or {}
    rep = final.report
    return {"used": pre.get("kind", ""), "linear_alone": base.get("verdict", "skipped"),
            "linear_fraction": base.get("certified_fraction"), "linear_s": base.get("seconds"),
            "lmi": pre.get("lmi"), "message": pre.get("message", ""),
            "wall": wall, "train": result.seconds, "rounds": result.rounds, "verdict": str(rep.verdict),
            "leaves": (rep.evidence or {}).get("leaves", "")}


def fresh(path: Path, mode: str) -> dict:
    """`once` in a new Python process (as each `ccmcert train` is: cvxpy's import, on first use of
    the LMI, and CasADi's compilation are paid by every run; torch's and ccmcert's imports are not timed)."""
    p = subprocess.run([sys.executable, __file__, "--one", str(path), mode], capture_output=True, text=True,
                       env={**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))})
    if p.returncode:
        raise RuntimeError(f"{path.name} {mode}: {p.stderr[-2000:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def row(path: Path, mode: str, repeat: int) -> dict:
    runs = [fresh(path, mode) for _ in range(repeat)]
    best = min(runs, key=lambda r: (math.isnan(r["wall"]), r["wall"]))
    file_mode = (yaml.safe_load(path.read_text()).get("controller") or {}).get("prestabilize", "(auto)")
    out = {"system": path.stem, "file": file_mode, "mode": mode, **best,
           "wall_s": f"{best['wall']:.1f}", "train_s": f"{best['train']:.1f}",
           "walls": [round(r["wall"], 2) for r in runs],
           "same": all((r["verdict"], r["rounds"], r["leaves"], r["used"]) ==
                       (best["verdict"], best["rounds"], best["leaves"], best["used"]) for r in runs)}
    if best.get("lmi") and best["lmi"].get("seconds") is not None:  # cvxpy's import, the samples, the SDP
        out["design_s"] = f"{best['lmi']['seconds']:.2f}"
    if math.isnan(best["wall"]):
        out.update(wall_s="", train_s="")
    if best["linear_alone"] not in ("CERTIFIED", "skipped", "none") and best.get("linear_fraction") is not None:
        out["linear_alone"] = f"{best['linear_alone']} ({100 * best['linear_fraction']:.0f}% of X)"
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("names", nargs="*", help="system names (files systems/NAME.yaml); default: all")
    ap.add_argument("--modes", default=",".join(MODES), help="controller.prestabilize values to compare")
    ap.add_argument("--repeat", type=int, default=2, help="runs per system and mode (the minimum time is shown)")
    ap.add_argument("--one", nargs=2, metavar=("PATH", "MODE"), help=argparse.SUPPRESS)  # the worker of `fresh`
    args = ap.parse_args()
    torch.set_num_threads(1)
    if args.one:
        try:
            print(json.dumps(once(Path(args.one[0]), args.one[1]), default=str))
        except CcmcertError as exc:  # what `ccmcert train` would print, and exit 2
            print(json.dumps({"verdict": f"error: {exc}", "wall": math.nan, "train": math.nan, "used": "",
                              "linear_alone": "", "rounds": "", "leaves": ""}))
        return
    paths = [ROOT / "systems" / f"{n}.yaml" for n in args.names] if args.names else sorted((ROOT / "systems").glob("*.yaml"))
    rows = []
    for p in paths:
        for mode in args.modes.split(","):
            rows.append(row(p, mode, args.repeat))
            print({k: v for k, v in rows[-1].items() if k not in ("lmi", "wall", "train", "linear_fraction")},
                  flush=True)
    cols = ["system", "file", "mode", "used", "linear_alone", "wall_s", "walls", "train_s", "rounds", "verdict", "leaves",
            "design_s", "same"]
    print(table(rows, cols))
    print("machine:", machine())
    print("wrote", write_json("prestabilize", {"rows": rows, "machine": machine(), "seed": SEED,
                                               "repeat": args.repeat}))


if __name__ == "__main__":
    main()
