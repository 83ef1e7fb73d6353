"""The network's gain as a number (issue 14, item 3): for every shipped system (method box,
bounded domain), the largest domain scale about x* and the largest rate rho that the robust LMI
linear controller certifies, against the same for the trained network. Prints a table and writes
bench/out/frontier.json.

    python bench/frontier.py                          # every shipped system (hours on 2 cores)
    python bench/frontier.py pendulum vanderpol       # some
    python bench/frontier.py --time-limit 60 pendulum # training seconds per network run (default 120)

Linear side (bench/lmi.py's design and check): the polytopic contraction LMI over the Jacobian
samples of each domain, the network output zero, checked by ccmcert's branch and bound. The
domain x* + s (X - x*) is scanned over SCALES upwards at the file's rho, and rho over the
bench/lmi.RATES from the file's rho upwards on the file's X, each until the first rate or scale
that is not certified (the linear parts are designed for the rate, so a lower rate is not always
easier: the scan starts at the file's).

Network side: `ccmcert.train` with the file's defaults (the linear part it picks, then the
network), verified as `ccmcert train` does (`record_from_training`: verify's verdict), tagged
"net" where the certificate's network output is not zero and "lin" where training kept a
linear part alone (LQR where the LMI failed, say), tried
from the first scale (rate) where the linear controller failed, upwards, while it certifies
(at most TRIES points). A scale or rate the linear controller certifies the network certifies
too (training keeps the linear part where it is certified), so the network's frontier is at
least the linear one.

The scans are coarse (a factor 2 per step): the table gives the last certified grid point, not a
sharp threshold.
"""

from __future__ import annotations

import sys
import time

import numpy as np
import torch
import yaml

from _common import ROOT, machine, table, write_json
from ccmcert import synthesis as sy
from ccmcert.spec import load_system, loads_system
from ccmcert.train import record_from_training, train
from lmi import POINTS, RATES, certified_design, skipped

SCALES = (0.25, 0.5, 1.0, 2.0, 4.0, 8.0)
TRIES = 2


def _rewritten(spec, change) -> object:
    """The system file's text with a change applied, loaded again: the certificate embeds the text
    it certifies, and verify requires the record's domain and rate to be the text's."""
    data = yaml.safe_load(spec.source)
    change(data)
    return loads_system(yaml.safe_dump(data, sort_keys=False), spec.path)


def scaled(spec, s: float):
    """The system on x* + s (X - x*) (s > 1 widens X)."""
    xs = np.asarray(spec.x_star, dtype=float)[:, None]
    dom = xs + s * (np.asarray(spec.domain, dtype=float) - xs)

    def change(data):
        data["domain"] = {k: [float(lo), float(hi)] for k, (lo, hi) in zip(spec.states, dom)}
    return _rewritten(spec, change)


def with_rate(spec, rho: float):
    def change(data):
        data["certificate"] = {**(data.get("certificate") or {}), "rho": float(rho)}
    return _rewritten(spec, change)


def linear_ok(spec) -> bool:
    samples = sy.jacobian_samples(spec, POINTS)
    _, rep, _ = certified_design(spec, samples, spec.certificate.rho)
    return rep is not None and rep.certified


def network_ok(spec, time_limit: float) -> tuple[bool, float, str]:
    """Whether training certifies `spec`, its seconds, and what certified: "net" (the network's
    output is not zero) or "lin" (training kept a linear part alone: LQR where the LMI failed)."""
    t = time.perf_counter()
    result = train(spec, time_limit=time_limit)
    if result.report is None:
        return False, time.perf_counter() - t, ""
    _, final = record_from_training(spec, result, 0)
    kind = "lin" if bool((result.loop.controller.W_o == 0).all()) else "net"
    return bool(final.report.certified), time.perf_counter() - t, kind


def frontier(variants: list, time_limit: float) -> dict:
    """The last grid point each side certifies along one axis (`variants`: (value, spec) upwards)."""
    lin, first_fail = None, None
    for i, (v, sp) in enumerate(variants):
        if linear_ok(sp):
            lin = v
        else:
            first_fail = i
            break
    out = {"linear": lin, "network": lin, "network_s": [], "kind": ""}
    if first_fail is None:
        return out
    for v, sp in variants[first_fail:first_fail + TRIES]:
        ok, secs, kind = network_ok(sp, time_limit)
        out["network_s"].append(round(secs, 1))
        if not ok:
            break
        out["network"], out["kind"] = v, kind
    return out


def row(path, time_limit: float) -> dict:
    spec = load_system(path)
    out = {"system": spec.name, "n": spec.n, "file_rho": spec.certificate.rho}
    if skipped(spec):
        out["note"] = skipped(spec)
        return out
    t = time.perf_counter()
    sc = frontier([(s, scaled(spec, s)) for s in SCALES], time_limit)
    rates = [r for r in RATES if r >= spec.certificate.rho]  # upwards from the file's rate
    rt = frontier([(r, with_rate(spec, r)) for r in rates], time_limit)
    out.update(lin_scale=sc["linear"], net_scale=f"{sc['network']} {sc['kind']}".strip(), lin_rho=rt["linear"],
               net_rho=f"{rt['network']} {rt['kind']}".strip(),
               net_train_s=sc["network_s"] + rt["network_s"], seconds=round(time.perf_counter() - t, 1))
    return out


def main() -> None:
    torch.set_num_threads(1)
    args = sys.argv[1:]
    time_limit = 120.0
    if "--time-limit" in args:
        i = args.index("--time-limit")
        time_limit = float(args[i + 1])
        args = args[:i] + args[i + 2:]
    paths = [ROOT / "systems" / f"{n}.yaml" for n in args] if args else sorted((ROOT / "systems").glob("*.yaml"))
    rows = []
    for p in paths:
        rows.append(row(p, time_limit))
        print(rows[-1], flush=True)
    print(table(rows, ["system", "n", "file_rho", "lin_scale", "net_scale", "lin_rho", "net_rho", "net_train_s",
                       "seconds", "note"]))
    print("scales:", SCALES, "rates:", RATES, "training seconds per network run:", time_limit)
    print("machine:", machine())
    print("wrote", write_json("frontier", {"rows": rows, "machine": machine(), "scales": SCALES, "rates": RATES,
                                           "time_limit": time_limit}))


if __name__ == "__main__":
    main()
