"""Benchmark of issue 6 item 4: cost of the du/dx bounds against the state dimension n.

Times `algorithm1` (global bounds, one call), `controller_jacobian_box(..., affine=False)`
(interval propagation, a batch of 1024 boxes) and the affine form `controller_jacobian_affine`
(a batch of 128 boxes, where its (B, h, n, n) temporaries fit in about 2 GB) for n in
{2, 4, ..., 128}, networks of depth 2 and width 32, 128 and width = n, fits
the log-log exponent (numpy.polyfit of log t on log n, over all n and over n >= 16) and
compares it with docs/theory.md's Remark 1, "O(N n^3) for width ~ n".

For a fixed width h the operation count is not n^3: Algorithm 1 does Func1 with W_1 (h x n)
on the n x n identity (h n^2), with W_2 (h x h) on an h x n interval matrix (h^2 n) and with
W_o (m h n); the per-box enclosure starts from the point matrix W_1 and costs B (h^2 n + h n)
per box batch. Only for width ~ n do both become n^3 (per box). The affine form carries n
noise symbols per entry, so it costs n times that: B ((L - 1) h^2 n^2 + ...). The "model"
column is the exponent of these operation counts fitted over the same n, for comparison.

    python bench/scaling.py [--threads N]    # torch threads, default 1

With one torch thread the figures measure the work, not the scheduler: on a shared 2-core
machine torch's default (one thread per core) stalls at every parallel operation while
another process holds a core (observed: 1.15 s instead of 20 ms for 1024 boxes).

Prints a table and writes bench/out/scaling.json.
"""

from __future__ import annotations

import sys
import time

import numpy as np
import torch

from _common import machine, table, write_json
from ccmcert.model.enclosures import algorithm1, controller_jacobian_affine, controller_jacobian_box
from ccmcert.arith.interval import Interval
from ccmcert.model.nets import Controller

DTYPE = torch.float64
NS = (2, 4, 8, 16, 32, 64, 128)
WIDTHS = (32, 128, "n")
DEPTH = 2
BATCH = 1024
AFFINE_BATCH = 128
AFFINE_MAX_WORK = 1.6e5  # h n^2 per box: (128 boxes) x (h, n, n) x about 12 temporaries ~ 2 GB
M = 1
BIG_NS = (64, 128, 256, 512, 1024)  # algorithm1 alone, width = n: far enough to see the n^3 regime


def timed(fn, min_total: float = 0.05, max_reps: int = 5, budget: float = 8.0) -> tuple[float, int]:
    """Best time of one call over up to `max_reps` runs (fewer once `budget` seconds are spent);
    calls much faster than `min_total` are repeated inside a run and averaged."""
    fn()  # warm-up
    t = time.perf_counter()
    fn()
    one = time.perf_counter() - t
    inner = max(1, int(min_total / max(one, 1e-9)))
    best, spent, reps = one, one, 1
    while reps < max_reps and spent < budget:
        t = time.perf_counter()
        for _ in range(inner):
            fn()
        dt = time.perf_counter() - t
        spent += dt
        best = min(best, dt / inner)
        reps += 1
    return best, reps


def ops_model(kind: str, n: int, h: int) -> float:
    """Multiply-adds of the matrix products (the dominant terms), per call."""
    if kind == "algorithm1":
        return h * n * n + (DEPTH - 1) * h * h * n + M * h * n
    if kind == "affine":
        return AFFINE_BATCH * ((DEPTH - 1) * h * h * n * n + M * h * n * n + DEPTH * h * n * n)
    return BATCH * ((DEPTH - 1) * h * h * n + M * h * n + DEPTH * h * n)


def fit(ns, ts) -> float:
    return float(np.polyfit(np.log(ns), np.log(ts), 1)[0])


def main() -> None:
    threads = int(sys.argv[sys.argv.index("--threads") + 1]) if "--threads" in sys.argv else 1
    torch.set_num_threads(threads)
    t0 = time.perf_counter()
    gen = torch.Generator().manual_seed(0)
    rows, cache = [], {}
    for width in WIDTHS:
        for n in NS:
            h = n if width == "n" else width
            key = (n, h)
            if key not in cache:
                ctrl = Controller(n, M, (h,) * DEPTH, 0.3, torch.zeros(n, dtype=DTYPE), torch.zeros(M, dtype=DTYPE),
                                  seed=n, out_gain=1.0)
                c = torch.randn(BATCH, n, generator=gen, dtype=DTYPE)
                box = Interval(c - 0.1, c + 0.1)
                small = Interval(box.lo[:AFFINE_BATCH], box.hi[:AFFINE_BATCH])
                with torch.no_grad():
                    ta, ra = timed(lambda: algorithm1(ctrl))
                    tb, rb = timed(lambda: controller_jacobian_box(ctrl, box, affine=False))
                    tf = timed(lambda: controller_jacobian_affine(ctrl, small))[0] if h * n * n <= AFFINE_MAX_WORK else None
                cache[key] = (ta, ra, tb, rb, tf)
                print(f"  n={n} width={h}: {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
            ta, ra, tb, rb, tf = cache[key]
            rows.append({"width": str(width), "n": n, "hidden": f"{h}x{DEPTH}", "algorithm1 ms": 1e3 * ta, "runs a1": ra,
                         f"box x{BATCH} ms": 1e3 * tb, "runs box": rb, "box us/box": 1e6 * tb / BATCH,
                         f"affine x{AFFINE_BATCH} ms": None if tf is None else 1e3 * tf,
                         "affine us/box": None if tf is None else 1e6 * tf / AFFINE_BATCH})
    fits = []
    for width in WIDTHS:
        sub = [r for r in rows if r["width"] == str(width)]
        ns = np.array([r["n"] for r in sub], dtype=float)
        big = ns >= 16
        hs = [n if width == "n" else width for n in ns.astype(int)]
        for kind, col in (("algorithm1", "algorithm1 ms"), ("controller_jacobian_box", f"box x{BATCH} ms"),
                          ("affine", f"affine x{AFFINE_BATCH} ms")):
            have = np.array([r[col] is not None for r in sub])
            ts = np.array([r[col] for r in sub if r[col] is not None], dtype=float)
            nn, hh = ns[have], np.array(hs)[have]
            bb = nn >= 16
            model = np.array([ops_model(kind, int(n), int(h)) for n, h in zip(nn, hh)])
            fits.append({"width": str(width), "method": kind, "n": f"{int(nn.min())}..{int(nn.max())}",
                         "exponent (all n)": round(fit(nn, ts), 2),
                         "exponent (n >= 16)": round(fit(nn[bb], ts[bb]), 2) if bb.sum() >= 2 else "",
                         "model (all n)": round(fit(nn, model), 2),
                         "model (n >= 16)": round(fit(nn[bb], model[bb]), 2) if bb.sum() >= 2 else "",
                         "Remark 1": "3 (width ~ n)" if width == "n" else "3 claimed for width ~ n; n.a. here"})
    big = []
    for n in BIG_NS:
        ctrl = Controller(n, M, (n,) * DEPTH, 0.3, torch.zeros(n, dtype=DTYPE), torch.zeros(M, dtype=DTYPE), seed=n, out_gain=1.0)
        with torch.no_grad():
            ta, ra = timed(lambda: algorithm1(ctrl))
        big.append({"n = width": n, "algorithm1 ms": 1e3 * ta, "runs": ra, "model multiply-adds": ops_model("algorithm1", n, n)})
    bn = np.array([r["n = width"] for r in big], dtype=float)
    big_fit = {"exponent": round(fit(bn, [r["algorithm1 ms"] for r in big]), 2),
               "model": round(fit(bn, [r["model multiply-adds"] for r in big]), 2), "n": list(BIG_NS)}
    shown = [{k: (f"{v:.3g}" if isinstance(v, float) else ("" if v is None else v)) for k, v in r.items()} for r in rows]
    print(table(shown, list(rows[0].keys())))
    print()
    print("Fitted log-log exponents of time against n (numpy.polyfit), and of the operation-count model")
    print(table(fits, list(fits[0].keys())))
    print()
    print(f"algorithm1 alone, width = n, depth {DEPTH}, n in {BIG_NS}")
    print(table([{k: (f"{v:.3g}" if isinstance(v, float) else v) for k, v in r.items()} for r in big], list(big[0].keys())))
    print(f"fitted exponent {big_fit['exponent']} (operation-count model {big_fit['model']}; Remark 1: 3)")
    mach = machine()
    print("machine:", mach, f"total {time.perf_counter() - t0:.0f} s")
    print("wrote", write_json("scaling", {"rows": rows, "fits": fits, "algorithm1_large": big, "algorithm1_large_fit": big_fit,
                                           "torch_threads": threads, "machine": mach, "batch": BATCH, "depth": DEPTH,
                                           "seconds": time.perf_counter() - t0}))


if __name__ == "__main__":
    main()
