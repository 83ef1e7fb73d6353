"""Time to verdict (issue 28): boxes per CPU second and the achieved flop rate of the verifier's
bound, alone and inside the branch and bound, against a one-core float64 matmul measured in the
same run.

On cartpole, quadrotor2d and two_link_arm, one torch thread:

  bound   q_upper_bound on B boxes (centres uniform in the domain, half-width 1% of its extent)
          of the loop the search runs on (below) for B = 16 .. 4096: CPU ms per call (best of the repetitions), boxes per CPU second,
          flops per box and GFLOP/s;
  step    a training step's CPU ms (the box loss and its backward pass), the plant's
          enclosures over the open boxes recomputed at every step (0.3.0) or reused;
  search  the branch and bound within `--boxes` boxes on the trained certificates of a folder
          (`--certificates DIR`: DIR/NAME.pt, made by `ccmcert train`; their loop, domain and
          delta) or else on the untrained loop's linear part over the file's domain (as
          bench/same_proofs.py): verdict, boxes, leaves, worst bound, CPU seconds, boxes per
          CPU second (the boxes the search examined, its `boxes` evidence), bounds per CPU
          second (the boxes whose bound was computed: the `best` rule bounds both children
          of every tried side), GFLOP/s; with `--workers 2` also on two processes (wall seconds: the CPU
          time of the workers is not this process's).

Flops are counted by a dispatch mode over every aten call (`Flops`): a matrix product counts
2 m n k, a symmetric eigenvalue problem 4 n^3 / 3 + 9 n^2 (tridiagonal reduction and QR steps),
every other call one flop per output entry (comparisons, copies and index operations included:
an upper figure for the element-wise part). The peak is a 2048 x 2048 float64 matmul on one
thread, best of 3, measured at the start of each run.

    taskset -c 0 python bench/bound_speed.py                              # this checkout
    taskset -c 0 python bench/bound_speed.py --baseline /path/to/old      # and another one, same run
    python bench/bound_speed.py --certificates certs/ --baseline /path/to/old   # trained loops' searches
    python bench/bound_speed.py --workers 2                               # the search on 2 processes too

The baseline runs this script in a subprocess with PYTHONPATH at the other checkout (its
`ccmcert`), the two alternating system by system, and the table gives after / before. The load
average (1 minute) is printed beside every figure. Writes bench/out/bound_speed.json.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import torch
from torch.utils._python_dispatch import TorchDispatchMode

from _common import ROOT, machine, table, write_json

SYSTEMS = ("cartpole", "quadrotor2d", "two_link_arm")
BATCHES = (16, 64, 256, 1024, 4096)
DEPTH = 30
aten = torch.ops.aten
MATMULS = {aten.mm.default: lambda a, b: 2 * a.shape[0] * a.shape[1] * b.shape[1],
           aten.bmm.default: lambda a, b: 2 * a.shape[0] * a.shape[1] * a.shape[2] * b.shape[2],
           aten.addmm.default: lambda c, a, b, *r: 2 * a.shape[0] * a.shape[1] * b.shape[1],
           aten.baddbmm.default: lambda c, a, b, *r: 2 * a.shape[0] * a.shape[1] * a.shape[2] * b.shape[2]}


def loadavg() -> float:
    return os.getloadavg()[0]


class Flops(TorchDispatchMode):
    """Counts the flops of every aten call made inside it (module docstring)."""

    def __init__(self):
        super().__init__()
        self.flops = 0
        self.calls = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        self.calls += 1
        if func in MATMULS:
            self.flops += MATMULS[func](*args)
        elif func.__name__.startswith("linalg_eigh") or func.__name__.startswith("_linalg_eigh"):
            a = args[0]
            n = a.shape[-1]
            self.flops += a.numel() // (n * n) * (4 * n ** 3 // 3 + 9 * n * n)
        else:
            for t in out if isinstance(out, (tuple, list)) else (out,):
                if isinstance(t, torch.Tensor):
                    self.flops += t.numel()
        return out


def peak_gflops() -> float:
    a = torch.randn(2048, 2048, dtype=torch.float64)
    a @ a
    best = min(_cpu(lambda: a @ a) for _ in range(3))
    return 2 * 2048 ** 3 / best / 1e9


def _cpu(fn) -> float:
    t = time.process_time()
    fn()
    return time.process_time() - t


def _loop(name: str):
    from ccmcert.model.spec import load_system
    from ccmcert.train.train import build_loop

    spec = load_system(ROOT / "systems" / f"{name}.yaml")
    loop, _ = build_loop(spec, 0)
    return spec, loop


def bound_rows(name: str, certificates: str | None = None) -> list[dict]:
    """q_upper_bound on random boxes of each batch size, on the loop the search runs on."""
    from ccmcert.arith.interval import Interval
    from ccmcert.claims.bounds import q_upper_bound

    loop, dom, _, _ = _searched(name, certificates)
    spec = loop.plant.spec
    gen = torch.Generator().manual_seed(0)
    rows = []
    for B in BATCHES:
        c = dom[:, 0] + torch.rand(B, spec.n, generator=gen, dtype=torch.float64) * (dom[:, 1] - dom[:, 0])
        w = 0.01 * (dom[:, 1] - dom[:, 0])
        box = Interval(c - w, c + w)
        with torch.no_grad():
            q_upper_bound(loop, box)
            reps = max(3, min(30, 8192 // B))
            best = min(_cpu(lambda: q_upper_bound(loop, box)) for _ in range(reps))
            with Flops() as fl:
                q_upper_bound(loop, box)
        rows.append({"system": name, "batch": B, "ms": 1e3 * best, "boxes/cpu s": B / best,
                     "flops/box": fl.flops / B, "aten calls": fl.calls, "GFLOP/s": fl.flops / best / 1e9,
                     "load": loadavg()})
    return rows


def plant_rows(name: str, B: int = 1024) -> list[dict]:
    """df/dx and d2f/dx2 over B boxes: the levelled schedule against the scalar interpreter."""
    from ccmcert.arith.interval import Interval

    spec, loop = _loop(name)
    plant = loop.plant
    if not hasattr(plant._jac, "interval_by_levels"):
        return []
    gen = torch.Generator().manual_seed(0)
    dom = torch.tensor(spec.domain, dtype=torch.float64)
    c = dom[:, 0] + torch.rand(B, spec.n, generator=gen, dtype=torch.float64) * (dom[:, 1] - dom[:, 0])
    w = 0.01 * (dom[:, 1] - dom[:, 0])
    xp = torch.cat([c - w, plant.p_nominal.expand(B, -1)], 1), torch.cat([c + w, plant.p_nominal.expand(B, -1)], 1)
    box = Interval(*xp)
    rows = []
    for what, ce in (("df/dx", plant._jac), ("d2f/dx2", plant._hess)):
        ce.interval_by_levels(box)
        new = min(_cpu(lambda: ce.interval_by_levels(box)) for _ in range(5))
        old = min(_cpu(lambda: ce.interval_by_instruction(box)) for _ in range(5))
        sc = ce.schedule
        rows.append({"system": name, "expression": what, "instructions": sum(1 for i in ce._program if i[0] == "op"),
                     "groups": len(sc.groups), "scalar ms": 1e3 * old, "schedule ms": 1e3 * new,
                     "speed-up": old / new, "runs by": "levels" if ce.levelled else "instruction",
                     "load": loadavg()})
    return rows


def step_rows(name: str, open_boxes: int = 4096, steps: int = 10) -> list[dict]:
    """A training step's CPU ms (the box loss on the file's batch and 256 of `open_boxes` open
    boxes, and its backward pass), with the plant's enclosures recomputed at every step and, where
    the code has train.PlantCache, reused."""
    from ccmcert.train import train as T

    spec, loop = _loop(name)
    dom = loop.plant.domain
    gen = torch.Generator().manual_seed(1)
    c = dom[:, 0] + torch.rand(open_boxes, spec.n, generator=gen, dtype=torch.float64) * (dom[:, 1] - dom[:, 0])
    w = 0.005 * (dom[:, 1] - dom[:, 0])
    hard = torch.stack([c - w, c + w], -1)
    x = T.sample_domain(dom, loop.plant.x_star, spec.train.batch, gen)
    cache = T.PlantCache() if hasattr(T, "PlantCache") else None

    def step(cached: bool):
        rows = torch.randint(0, open_boxes, (256,), generator=gen)
        enc = (cache.rows(loop, hard, rows),) if cached else ()
        T.box_loss(loop, x, 0.01, hard[rows], *enc)[0].backward()

    out = []
    for cached in ([False, True] if cache is not None else [False]):
        step(cached)
        ms = 1e3 * _cpu(lambda: [step(cached) for _ in range(steps)]) / steps
        out.append({"system": name, "plant enclosures": "reused" if cached else "recomputed", "ms/step": ms,
                    "load": loadavg()})
    return out


def _region_search():
    try:
        from ccmcert.claims.required import region_search
    except ImportError:
        from ccmcert.claims.search import region_search
    return region_search


def _searched(name: str, certificates: str | None):
    """(loop, domain, delta, what): the trained certificate's loop where `certificates` holds
    NAME.pt, else the untrained loop's linear part over the file's domain."""
    path = Path(certificates or "") / f"{name}.pt"
    if certificates and path.exists():
        from ccmcert.artifact.artifact import load_certificate
        cert = load_certificate(path)
        return cert.loop(), cert.domain, cert.delta, f"trained ({path.name})"
    from ccmcert.design.prestabilize import linear_part
    spec, loop = _loop(name)
    lin = linear_part(loop)
    return lin, lin.plant.domain, spec.certificate.delta, "linear part, untrained"


def search_row(name: str, boxes: int, workers: int = 1, certificates: str | None = None) -> dict:
    loop, domain, delta, what = _searched(name, certificates)
    kw = {}
    backend = None
    if workers > 1:
        from ccmcert.parallel.parallel import Backend, Workers
        backend = Backend(Workers(workers))
        kw["backend"] = backend
    go = lambda: _region_search()(loop, domain, delta, boxes, DEPTH, **kw)  # noqa: E731
    from ccmcert.claims.obligations import InProcess
    bounded, plain = [0], InProcess.bounds

    def counted(self, obligations, b):  # the boxes whose bound is computed (every tried side's children)
        bounded[0] += b.shape[0]
        return plain(self, obligations, b)
    try:
        with torch.no_grad():
            InProcess.bounds = counted
            t, w = time.process_time(), time.perf_counter()
            rep = go()
            cpu, wall = time.process_time() - t, time.perf_counter() - w
            InProcess.bounds = plain
            flops = None
            if workers == 1:
                with Flops() as fl:
                    go()
                flops = fl.flops
    finally:
        InProcess.bounds = plain
        if backend is not None:
            backend.close()
    ev = rep.evidence
    seconds = cpu if workers == 1 else wall
    return {"system": name, "loop": what, "workers": workers, "verdict": str(rep.verdict), "boxes": ev.get("boxes"),
            "leaves": ev.get("leaves"), "worst": ev.get("worst_leaf_bound", ev.get("worst_bound")),
            "cpu s": cpu, "wall s": wall, "boxes/s": ev.get("boxes", 0) / seconds,
            "bounds/s": bounded[0] / seconds if workers == 1 else None,
            "GFLOP/s": None if flops is None else flops / cpu / 1e9, "load": loadavg()}


def measure(name: str, boxes: int, workers: tuple, certificates: str | None) -> dict:
    torch.set_num_threads(1)
    return {"peak": peak_gflops(), "load": loadavg(), "bound": bound_rows(name, certificates), "step": step_rows(name),
            "search": [search_row(name, boxes, w, certificates) for w in workers]}


def _baseline(path: str, name: str, boxes: int, workers: tuple, certificates: str | None) -> dict:
    env = {**os.environ, "PYTHONPATH": str(Path(path).resolve())}
    cmd = [sys.executable, __file__, "--one", name, "--boxes", str(boxes), "--workers", *map(str, workers)]
    if certificates:
        cmd += ["--certificates", str(Path(certificates).resolve())]
    p = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=Path(__file__).parent)
    if p.returncode:
        raise SystemExit(f"the baseline at {path} failed:\n{p.stderr[-2000:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def _shown(res: dict, label: str, peak: float) -> tuple[list, list]:
    bound = [{"code": label, **r, "% peak": 100 * r["GFLOP/s"] / peak} for r in res["bound"]]
    search = [{"code": label, **r, "% peak": None if r["GFLOP/s"] is None else 100 * r["GFLOP/s"] / peak}
              for r in res["search"]]
    return bound, search


def _fmt(rows: list[dict]) -> list[dict]:
    out = []
    for r in rows:
        out.append({k: (f"{v:.4g}" if isinstance(v, float) else v) for k, v in r.items()})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--baseline", help="another checkout to measure in the same run (its ccmcert package)")
    ap.add_argument("--boxes", type=int, default=20_000, help="the search's box budget")
    ap.add_argument("--workers", type=int, nargs="+", default=[1], help="process counts of the search")
    ap.add_argument("--systems", nargs="+", default=list(SYSTEMS))
    ap.add_argument("--certificates", help="a folder of trained certificates NAME.pt: the search runs on their "
                    "loops (else on the untrained loops' linear parts)")
    ap.add_argument("--one", help=argparse.SUPPRESS)  # a baseline's subprocess: one system, JSON out
    a = ap.parse_args()
    if a.one:
        print(json.dumps(measure(a.one, a.boxes, tuple(a.workers), a.certificates), default=str))
        return
    t0, results = time.perf_counter(), {}
    torch.set_num_threads(1)
    plant = [r for name in dict.fromkeys(a.systems + ["quadrotor10", "pendulum"]) for r in plant_rows(name)]
    for name in a.systems:
        results[name] = {"new": measure(name, a.boxes, tuple(a.workers), a.certificates)}
        if a.baseline:
            results[name]["old"] = _baseline(a.baseline, name, a.boxes, tuple(a.workers), a.certificates)
        print(f"  {name}: {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    bound, search, ratios = [], [], []
    for name, r in results.items():
        peak = r["new"]["peak"]
        for label in ("old", "new"):
            if label in r:
                b, s = _shown(r[label], label, r[label]["peak"])
                bound += b
                search += s
        if "old" in r:
            for o, n in zip(r["old"]["search"], r["new"]["search"]):
                same = all(o[k] == n[k] for k in ("verdict", "boxes", "leaves", "worst"))
                ratios.append({"system": name, "workers": n["workers"], "speed-up (boxes/s)": n["boxes/s"] / o["boxes/s"],
                               "same verdict, boxes, leaves, worst": same})
        print(f"{name}: one-core float64 matmul peak {peak:.1f} GFLOP/s (load {r['new']['load']:.2f})")
    print(table(_fmt(bound), ["system", "code", "batch", "ms", "boxes/cpu s", "flops/box", "aten calls", "GFLOP/s",
                              "% peak", "load"]))
    print()
    print(table(_fmt(search), ["system", "loop", "code", "workers", "verdict", "boxes", "leaves", "worst", "cpu s", "wall s",
                               "boxes/s", "bounds/s", "GFLOP/s", "% peak", "load"]))
    steps = [{"code": label, **row} for r in results.values() for label in ("old", "new") if label in r
             for row in r[label].get("step", [])]
    print()
    print("A training step (box loss on the file's batch and 256 open boxes, and its backward pass), CPU ms:")
    print(table(_fmt(steps), ["system", "code", "plant enclosures", "ms/step", "load"]))
    print()
    print("The plant's program over 1024 boxes, CPU ms (best of 5):")
    print(table(_fmt(plant), ["system", "expression", "instructions", "groups", "scalar ms", "schedule ms", "speed-up",
                              "runs by", "load"]))
    if ratios:
        print()
        print(table(_fmt(ratios), list(ratios[0])))
    print("machine:", machine(), "affinity:", sorted(os.sched_getaffinity(0)), f"total {time.perf_counter() - t0:.0f} s")
    print("wrote", write_json("bound_speed", {"command": " ".join([sys.executable] + sys.argv), "results": results,
                                              "plant": plant,
                                              "machine": machine(), "affinity": sorted(os.sched_getaffinity(0))}))


if __name__ == "__main__":
    main()
