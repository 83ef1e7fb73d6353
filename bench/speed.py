"""Benchmark of issue 6 item 1: boxes per second on the CPU.

On the shipped systems pendulum, manchester3d, pvtol and quadrotor10 (the untrained closed loops of
`build_loop`, LQR-prestabilized, as the verifier sees them before training), for batches
of 1024 and 8192 boxes (centres uniform in the domain, half-width 0.5% of its extent):

  (i)   ccmcert `q_upper_bound`, the whole per-box test (df/dx and du/dx enclosures,
        rotation, radius, the majorant test, Rohn's vertex test where that misses), by
        default with the affine forms and, "interval", without (`affine=False`),
  (ii)  ccmcert `controller_jacobian_box` alone, likewise with and without the affine form,
        with 1 torch thread (as the CLI),
  (iii) immrax's du/dx inclusions (if installed) on the same weights and boxes, jit-compiled
        and vmapped over the batch (jax.jit(jax.vmap(...)), block_until_ready): natif(J),
        natif(jacfwd), jacM, jacif(J) and, for one hidden layer, linbp(J), as defined in
        bench/tightness.py.

Each figure is the best of 5 runs after a warm-up call (for jax the warm-up is the
compilation, reported separately); the methods run round robin, 5 rounds, so that a burst
of load from other processes hits all of them alike. jacif(J) (second derivatives) runs
at batch 1024 only, to keep the script within a few minutes. Other processes may share
the machine: the load average is printed before and after. A last table times the
enclosure alone on random networks of depth 1 and 2 (where each tool loses time).

    python bench/speed.py                       # ccmcert only
    /tmp/benchvenv/bin/python bench/speed.py    # with immrax
    taskset -c 0 /tmp/benchvenv/bin/python bench/speed.py --out speed_1core   # torch and XLA on one core

Prints a table and writes bench/out/speed.json.
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np
import torch

from ccmcert.arith.definiteness import ROHN_MAX_N
from _common import ROOT, machine, table, write_json
from ccmcert.claims.bounds import q_upper_bound
from ccmcert.model.enclosures import controller_jacobian_box
from ccmcert.arith.interval import Interval
from ccmcert.model.nets import Controller
from ccmcert.model.spec import load_system
from ccmcert.train.train import build_loop
from tightness import IMMRAX, LINBP_NA, immrax_methods, immrax_status

DTYPE = torch.float64
SYSTEMS = ("pendulum", "manchester3d", "pvtol", "quadrotor10")
BATCHES = (1024, 8192)
REPS = 5
# torch threads for ccmcert: 1, as the CLI uses (on a shared 2-core machine torch's default of
# one thread per core stalled at every parallel op while another process held a core: 4-41x slower).
THREADS = (1,)
JACIF_MAX_BATCH = 1024


def loadavg() -> str:
    try:
        with open("/proc/loadavg") as f:
            return " ".join(f.read().split()[:3])
    except OSError:
        return os.popen("uptime").read().strip()


def best_of(fn, reps: int = REPS) -> float:
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return min(ts)


def threaded(n: int, fn):
    """fn run with n torch threads (the thread count is restored afterwards)."""
    def run():
        saved = torch.get_num_threads()
        torch.set_num_threads(n)
        try:
            return fn()
        finally:
            torch.set_num_threads(saved)
    return run


def boxes_for(spec, B: int, gen: torch.Generator) -> Interval:
    dom = torch.tensor(np.array(spec.domain, dtype=float), dtype=DTYPE)
    c = dom[:, 0] + torch.rand(B, spec.n, generator=gen, dtype=DTYPE) * (dom[:, 1] - dom[:, 0])
    w = 0.005 * (dom[:, 1] - dom[:, 0])
    return Interval(c - w, c + w)


def rohn_share(loop, box: Interval) -> float:
    """Share of boxes on which q_upper_bound runs Rohn's vertex test (the majorant test misses)."""
    if loop.plant.n > ROHN_MAX_N:
        return 0.0
    ub = q_upper_bound(loop, box, rohn_above=float("inf"))  # the majorant only, for counting
    return float(((ub > 0.0) & torch.isfinite(ub)).double().mean())  # as q_upper_bound's default rohn_above


def main() -> None:
    t0 = time.perf_counter()
    load_before = loadavg()
    have, versions = immrax_status()
    gen = torch.Generator().manual_seed(0)
    rows = []
    for name in SYSTEMS:
        spec = load_system(ROOT / "systems" / f"{name}.yaml")
        loop, _ = build_loop(spec)
        ctrl = loop.controller
        fns = immrax_methods(ctrl) if have else {}
        for B in BATCHES:
            box = boxes_for(spec, B, gen)
            base = {"system": name, "n": spec.n, "m": spec.m, "hidden": "x".join(map(str, ctrl.hidden)), "batch": B}
            lo, hi = box.lo.numpy(), box.hi.numpy()
            with torch.no_grad():
                share = rohn_share(loop, box)
            cands, notes, compile_s = {}, {}, {}
            for th in THREADS:
                cands[f"ccmcert q_upper_bound [{th} thr]"] = threaded(th, lambda: q_upper_bound(loop, box))
                cands[f"ccmcert q_upper_bound interval [{th} thr]"] = threaded(
                    th, lambda: q_upper_bound(loop, box, affine=False))
                cands[f"ccmcert controller_jacobian_box [{th} thr]"] = threaded(th, lambda: controller_jacobian_box(ctrl, box))
                cands[f"ccmcert controller_jacobian_box interval [{th} thr]"] = threaded(
                    th, lambda: controller_jacobian_box(ctrl, box, affine=False))
                notes[f"ccmcert q_upper_bound [{th} thr]"] = f"Rohn on {100 * share:.0f}% of boxes"
            for label in IMMRAX:
                if label not in fns:
                    notes[label] = LINBP_NA if have else "not installed"
                elif B > JACIF_MAX_BATCH and label == "immrax jacif(J)":
                    notes[label] = f"skipped above batch {JACIF_MAX_BATCH} (time budget)"
                else:
                    f = fns[label]
                    cands[label] = (lambda f: lambda: f(lo, hi)[0].block_until_ready())(f)
            with torch.no_grad():
                for label, fn in list(cands.items()):  # warm-up; for jax the compilation
                    t = time.perf_counter()
                    try:
                        fn()
                    except Exception as exc:  # memory, for the second derivatives at large batches
                        notes[label] = f"failed: {type(exc).__name__}"
                        del cands[label]
                        continue
                    if label.startswith("immrax"):
                        compile_s[label] = round(time.perf_counter() - t, 2)
                times = {label: [] for label in cands}
                for _ in range(REPS):  # round robin, so that a burst of load hits every method alike
                    for label, fn in cands.items():
                        t = time.perf_counter()
                        fn()
                        times[label].append(time.perf_counter() - t)
                best = {label: min(ts) for label, ts in times.items()}
            for label in [k for k in cands if k.startswith("ccmcert")] + list(IMMRAX):
                row = {**base, "method": label, "note": notes.get(label, "")}
                if label in best:
                    row.update({"boxes/s": B / best[label], "ms/batch": 1e3 * best[label], "compile s": compile_s.get(label, ""),
                                "all_runs_s": times[label]})
                else:
                    row["boxes/s"] = None
                rows.append(row)
            print(f"  {name} batch {B}: {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    # Architecture sweep: where the per-box cost goes (random networks, n = 4, batch 1024).
    arch = []
    for depth in (1, 2):
        for width in (32, 128):
            n = 4
            ctrl = Controller(n, 1, (width,) * depth, 0.3, torch.zeros(n, dtype=DTYPE), torch.zeros(1, dtype=DTYPE),
                              seed=width + depth, out_gain=1.0)
            c = torch.randn(1024, n, generator=gen, dtype=DTYPE)
            box = Interval(c - 0.1, c + 0.1)
            lo, hi = box.lo.numpy(), box.hi.numpy()
            cands = {"ccmcert controller_jacobian_box [1 thr]": threaded(1, lambda: controller_jacobian_box(ctrl, box)),
                     "ccmcert interval only [1 thr]": threaded(1, lambda: controller_jacobian_box(ctrl, box, affine=False))}
            if have:
                fns = immrax_methods(ctrl)
                for label in ("immrax natif(J)", "immrax jacM"):
                    cands[label] = (lambda f: lambda: f(lo, hi)[0].block_until_ready())(fns[label])
            with torch.no_grad():
                for fn in cands.values():
                    fn()
                times = {label: [] for label in cands}
                for _ in range(REPS):
                    for label, fn in cands.items():
                        t = time.perf_counter()
                        fn()
                        times[label].append(time.perf_counter() - t)
            row = {"n": n, "hidden": f"{width}x{depth}", "batch": 1024}
            for label, ts in times.items():
                row[label + " ms"] = round(1e3 * min(ts), 1)
            arch.append(row)
    load_after = loadavg()
    cc = {(r["system"], r["batch"]): r["boxes/s"] for r in rows if r["method"] == f"ccmcert controller_jacobian_box [{THREADS[0]} thr]"}
    shown = []
    for r in rows:
        s = dict(r)
        if r.get("boxes/s") is None:
            s["boxes/s"] = ""
        if r.get("boxes/s"):
            s["vs cc box"] = f"{r['boxes/s'] / cc[(r['system'], r['batch'])]:.2f}x"
            s["boxes/s"] = f"{r['boxes/s']:.3g}"
            s["ms/batch"] = f"{r['ms/batch']:.1f}"
        shown.append(s)
    print(f"vs cc box: boxes/s relative to ccmcert controller_jacobian_box with {THREADS[0]} torch thread(s), same boxes")
    print(table(shown, ["system", "n", "m", "hidden", "batch", "method", "boxes/s", "ms/batch", "vs cc box", "compile s", "note"]))
    print()
    print("Architecture sweep (random networks, n = 4, 1024 boxes of half-width 0.1): ms per batch, best of 5")
    print(table(arch, list(arch[0].keys())))
    mach = machine()
    print(f"load average before: {load_before}, after: {load_after}")
    print("machine:", mach, "versions:", versions, "CPU affinity:", sorted(os.sched_getaffinity(0)),
          f"total {time.perf_counter() - t0:.0f} s")
    out = sys.argv[sys.argv.index("--out") + 1] if "--out" in sys.argv else "speed"
    p = write_json(out, {"architecture_sweep": arch, "command": " ".join([sys.executable] + sys.argv), "affinity": sorted(os.sched_getaffinity(0)),"rows": rows, "machine": mach, "versions": versions, "reps": REPS,
                             "load_average_before": load_before, "load_average_after": load_after,
                             "uptime": os.popen("uptime").read().strip(), "seconds": time.perf_counter() - t0})
    print("wrote", p)


if __name__ == "__main__":
    main()
