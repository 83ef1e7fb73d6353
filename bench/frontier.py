"""The network's gain as a number (issue 14, item 3): for every shipped system (method box,
bounded domain), the largest domain scale about x* and the largest rate rho that the robust LMI
linear controller certifies, against the same for the trained network. Prints a table and writes
bench/out/frontier.json.

    python bench/frontier.py                          # every shipped system (hours on 2 cores)
    python bench/frontier.py pendulum vanderpol       # some
    python bench/frontier.py --time-limit 60 pendulum # training seconds per network run (default 120)
    python bench/frontier.py --obstruction-only       # only the const_m columns (a minute)

Linear side: the strongest linear designs ccmcert has, each with the network output zero and
checked by ccmcert's branch and bound with bench/lmi.py's budget (MAX_BOXES, TIME_LIMIT s):
the linear parts training itself starts from (ccmcert.design.prestabilize.candidates: the roundest-
metric LMI, the LQR), then bench/lmi.py's margin-maximising LMI at two gain bounds. The first
that certifies names the column's tag (lmi-round, lqr, lmi-margin). The domain x* + s (X - x*)
is scanned over SCALES upwards at the file's rho, and rho over the bench/lmi.RATES from the
file's rho upwards on the file's X, each until the first rate or scale that is not certified
(the linear parts are designed for the rate, so a lower rate is not always easier: the scan
starts at the file's). An early version checked bench/lmi.py's design alone, which certifies
less than the roundest-metric one on quadrotor10_wide (scale 0.5 against 0.625).

Network side: `ccmcert.train.train` with the file's defaults (the linear part it picks, then the
network), verified as `ccmcert train` does (`record_from_training`: verify's verdict), tagged
"net" where the certificate's network output is not zero and "lin" where training kept a
linear part alone (LQR where the LMI failed, say), tried
from the first scale (rate) where the linear controller failed, upwards, while it certifies
(at most TRIES points). The network's column starts at the linear one: below it training
keeps a certified linear part of its own candidates (the roundest-metric LMI, the LQR), but not
lmi.py's margin design, which training does not try (a point tagged lmi-margin is one where
`ccmcert train` may still have to train).

Limit of the constant metric (columns const_m_scale, const_m_rho): the first grid point at
which ccmcert.design.obstruction proves that no constant metric contracts, whatever the controller
(a dual certificate on the grid of df/dx's coordinates): a network with a constant metric
certifies nothing there or beyond, so a gain past it needs a metric that varies with x.

The scans are coarse (steps of 1/8 up to the file's X, then a factor 2): the table gives the
last certified grid point, not a sharp threshold. `--linear-only` scans the linear side alone.
Rows are merged into bench/out/frontier.json by system name, so runs on a few systems add up.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time

import numpy as np
import torch
import yaml

from _common import ROOT, machine, table, write_json
from ccmcert.design import prestabilize as ps
from ccmcert.design import synthesis as sy
from ccmcert.design.obstruction import constant_metric_obstruction
from ccmcert.claims.required import region_search
from ccmcert.model.spec import load_system, loads_system
from ccmcert.train.train import build_loop, record_from_training, train
from ccmcert.run import Run
from lmi import MAX_BOXES, POINTS, RATES, TIME_LIMIT, certified_design, skipped

SCALES = (0.25, 0.375, 0.5, 0.625, 0.75, 0.875, 1.0, 2.0, 4.0, 8.0)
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


def linear_report(spec, pre):
    """The branch and bound's report on one of training's linear parts (ccmcert.design.prestabilize)
    alone on `spec` (bench/lmi.py's budget), None without a linear part."""
    if pre.K is None:
        return None
    lin = ps.linear_part(build_loop(spec, 0, pre)[0])
    c = spec.certificate
    return region_search(lin, lin.plant.domain, c.delta, MAX_BOXES, c.max_depth, time_limit=TIME_LIMIT)


def candidate_ok(spec, pre) -> bool:
    """Whether one of training's linear parts (ccmcert.design.prestabilize), alone, certifies `spec`."""
    rep = linear_report(spec, pre)
    return rep is not None and rep.certified


def linear_ok(spec) -> str:
    """Which linear design certifies `spec` ("" if none): training's candidates first, then
    bench/lmi.py's margin-maximising design."""
    auto = dataclasses.replace(spec, controller=dataclasses.replace(spec.controller, prestabilize="auto"))
    for pre in ps.candidates(auto):
        if candidate_ok(spec, pre):
            return design_tag(pre)
    high = ps.high_gain(auto)  # as training does: only after the candidates
    if high is not None and candidate_ok(spec, high):
        return design_tag(high)
    samples = sy.jacobian_samples(spec, POINTS)
    _, rep, _ = certified_design(spec, samples, spec.certificate.rho)
    return "lmi-margin" if rep is not None and rep.certified else ""


def design_tag(pre) -> str:
    """lqr, lmi-ellipsoid (the invariant ellipsoid under input limits), lmi-round (the roundest
    metric), lmi-gain (the high-gain design, no bound on the gain) or lmi-margin
    (prestabilize's fallback to the margin design)."""
    if pre.kind != "lmi":
        return pre.kind
    info = pre.lmi or {}
    if info.get("design") == "invariant ellipsoid":
        return "lmi-ellipsoid"
    message = str(info.get("message", ""))
    return "lmi-round" if "roundest" in message else "lmi-gain" if "high-gain" in message else "lmi-margin"


def network_ok(spec, time_limit: float) -> tuple[bool, float, str]:
    """Whether training certifies `spec`, its seconds, and what certified: "net" (the network's
    output is not zero) or "lin" (training kept a linear part alone: LQR where the LMI failed)."""
    t = time.perf_counter()
    result = train(spec, Run(time_limit=time_limit))
    if result.report is None:
        return False, time.perf_counter() - t, ""
    _, final = record_from_training(spec, result)
    kind = "lin" if bool((result.loop.controller.W_o == 0).all()) else "net"
    return bool(final.report.certified), time.perf_counter() - t, kind


def frontier(variants: list, time_limit: float | None) -> dict:
    """The last grid point each side certifies along one axis (`variants`: (value, spec) upwards);
    the network side is skipped where `time_limit` is None."""
    lin, first_fail, design = None, None, ""
    for i, (v, sp) in enumerate(variants):
        which = linear_ok(sp)
        if not which:
            first_fail = i
            break
        lin, design = v, which
    # the network's entry is a point training certified past the linear one, else "none past"
    out = {"linear": lin, "design": design, "network": "not run" if time_limit is None else "none past",
           "network_s": [], "kind": ""}
    if first_fail is None:
        out["network"] = "grid end"
    if first_fail is None or time_limit is None:
        return out
    for v, sp in variants[first_fail:first_fail + TRIES]:
        ok, secs, kind = network_ok(sp, time_limit)
        out["network_s"].append(round(secs, 1))
        if not ok:
            break
        out["network"], out["kind"] = v, kind
    return out


def first_obstructed(variants: list) -> str:
    """The first grid point (upwards) at which no constant metric contracts, whatever the
    controller (ccmcert.design.obstruction): no network with a constant metric certifies it or beyond;
    "n/a" where the test does not apply (g(x), Ker(g^T) not on state axes)."""
    for v, sp in variants:
        ob = constant_metric_obstruction(sp)
        if ob is None:
            return "n/a"
        if ob.proved:
            return f"{v:g}"
    return "none on the grid"


def rates_from(spec) -> list:
    """bench/lmi.RATES from the file's rate upwards (the linear parts are designed for the rate,
    so the scans start at the file's)."""
    return [r for r in RATES if r >= spec.certificate.rho]


def obstruction_columns(spec) -> dict:
    return {"const_m_scale": first_obstructed([(s, scaled(spec, s)) for s in SCALES]),
            "const_m_rho": first_obstructed([(r, with_rate(spec, r)) for r in rates_from(spec)])}


def row(path, time_limit: float | None, obstruction_only: bool = False) -> dict:
    spec = load_system(path)
    out = {"system": spec.name, "n": spec.n, "file_rho": spec.certificate.rho}
    if skipped(spec):
        out["note"] = skipped(spec)
        return out
    out.update(obstruction_columns(spec))
    if obstruction_only:
        return out
    t = time.perf_counter()
    sc = frontier([(s, scaled(spec, s)) for s in SCALES], time_limit)
    rt = frontier([(r, with_rate(spec, r)) for r in rates_from(spec)], time_limit)
    out.update(lin_scale=f"{sc['linear']} {sc['design']}".strip(), net_scale=f"{sc['network']} {sc['kind']}".strip(),
               lin_rho=f"{rt['linear']} {rt['design']}".strip(), net_rho=f"{rt['network']} {rt['kind']}".strip(),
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
    if "--linear-only" in args:
        args.remove("--linear-only")
        time_limit = None
    only = "--obstruction-only" in args
    if only:
        args.remove("--obstruction-only")
    paths = [ROOT / "systems" / f"{n}.yaml" for n in args] if args else sorted((ROOT / "systems").glob("*.yaml"))
    rows = []
    for p in paths:
        rows.append(row(p, time_limit, only))
        print(rows[-1], flush=True)
    print(table(rows, ["system", "n", "file_rho", "lin_scale", "net_scale", "const_m_scale", "lin_rho", "net_rho",
                       "const_m_rho", "net_train_s", "seconds", "note"]))
    print("scales:", SCALES, "rates:", RATES, "training seconds per network run:", time_limit)
    print("const_m_*: the first grid point where no constant metric contracts with any controller (ccmcert.design.obstruction)")
    print("machine:", machine())
    print("wrote", write_json("frontier", merged(rows, time_limit, only)))


RUN_FIELDS = ("machine", "scales", "rates", "time_limit")
NETWORK_FIELDS = ("net_scale", "net_rho", "net_train_s")


def merged(rows: list[dict], time_limit: float | None, obstruction_only: bool = False) -> dict:
    """This run's rows over those of earlier runs in bench/out/frontier.json (by system name),
    each row with the settings of the run that made it; a --linear-only run keeps a row's
    earlier network columns (with that run's settings under network_run), an --obstruction-only
    run all of its other columns."""
    path = ROOT / "bench" / "out" / "frontier.json"
    old = json.loads(path.read_text()) if path.exists() else {}
    kept = {r["system"]: {**{k: old[k] for k in RUN_FIELDS if k in old}, **r} for r in old.get("rows", [])}
    run = {"machine": machine(), "scales": SCALES, "rates": RATES, "time_limit": time_limit}
    for r in rows:
        was = kept.get(r["system"], {})
        if obstruction_only:
            kept[r["system"]] = {**was, **r}
            continue
        new = {**r, **run}
        if time_limit is None and was.get("time_limit") is not None and "net_scale" in was:
            new.update({k: was[k] for k in NETWORK_FIELDS if k in was})
            new["network_run"] = {k: was.get(k) for k in RUN_FIELDS}
        kept[r["system"]] = new
    return {"rows": list(kept.values()), **run}


if __name__ == "__main__":
    main()
