"""The per-call time of the verifier's bound (q_upper_bound) on 1024 small boxes of three shipped
systems' domains, one torch thread: the figure issue 11 compares before and after a change.
Prints {system: [min ms, median ms]} over 25 calls.

    taskset -c 0 python bench/bound_speed.py                          # this checkout
    PYTHONPATH=/path/to/old/checkout taskset -c 0 python bench/bound_speed.py   # another one

(alternate the two a few times on a quiet machine and compare the minima)
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import torch

from ccmcert.claims.bounds import q_upper_bound
from ccmcert.arith.interval import Interval
from ccmcert.model.spec import load_system
from ccmcert.train.train import build_loop

SYSTEMS = Path(__file__).resolve().parents[1] / "systems"


def main() -> None:
    torch.set_num_threads(1)
    gen = torch.Generator().manual_seed(0)
    res = {}
    for name in ("pendulum", "manchester3d", "quadrotor10"):
        spec = load_system(SYSTEMS / f"{name}.yaml")
        loop, _ = build_loop(spec)
        dom = torch.tensor(spec.domain, dtype=torch.float64)
        c = dom[:, 0] + torch.rand(1024, spec.n, generator=gen, dtype=torch.float64) * (dom[:, 1] - dom[:, 0])
        w = 0.005 * (dom[:, 1] - dom[:, 0])
        box = Interval(c - w, c + w)
        with torch.no_grad():
            for _ in range(3):
                q_upper_bound(loop, box)
            ts = []
            for _ in range(25):
                t = time.perf_counter()
                q_upper_bound(loop, box)
                ts.append(time.perf_counter() - t)
        ts.sort()
        res[name] = [round(1e3 * ts[0], 1), round(1e3 * ts[len(ts) // 2], 1)]
    print(json.dumps(res))


if __name__ == "__main__":
    main()
