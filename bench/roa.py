"""Certified regions of attraction under actuator limits (issue 13): for each row, the region
ccmcert certifies with its defaults, the regions of the linear controllers alone under the same
limits (LQR with its Riccati metric; the invariant-ellipsoid LMI design), and the basin of the
certified controller with the actuator saturating at U, estimated by simulation from a grid of X.
Prints a table, writes bench/out/roa.json and, for two states, bench/out/roa_<row>.png.

    python bench/roa.py              # every row (a few minutes on 2 cores)
    python bench/roa.py pendulum_6   # rows whose name contains the argument
    python bench/roa.py --fresh      # recompute rows kept in bench/out/roa_rows/

Columns: `certified` the area (volume) of the certified region of `ccmcert train` with the
file's settings and `prestabilize: auto` (under input limits: the best linear part, then
train.region_rounds rounds enlarging the region, ccmcert.train.objective); `lqr` and `lmi` those of
the linear controllers alone (0 where the linear controller is not certified on X); `basin` the
volume of the points of X whose saturated trajectory reaches x* (grid fraction times vol X);
`cert/basin` the share of the simulated basin that is certified; `gain` the certified region
over the better linear one.
"""

from __future__ import annotations

import math
import sys
import time

import numpy as np
import torch
import yaml

from _common import ROOT, machine, table, write_json
from ccmcert.design.prestabilize import candidates, with_baseline
from ccmcert.region.region import Region
from ccmcert.model.spec import loads_system
from ccmcert.train.train import build_loop, record_from_training, train
from ccmcert.run import Run

D = torch.float64
MGL = "m*grav*l"


def variant(name: str, system: str, changes: dict) -> tuple[str, str]:
    data = yaml.safe_load((ROOT / "systems" / f"{system}.yaml").read_text())
    for key, value in changes.items():
        if isinstance(value, dict) and isinstance(data.get(key), dict):
            data[key] = {**data[key], **value}
        else:
            data[key] = value
    data["name"] = name
    return name, yaml.safe_dump(data, sort_keys=False)


ROWS = [
    variant("pendulum_6", "pendulum", {"input_bounds": {"tau": [-6, 6]}, "controller": {"prestabilize": "auto"}}),
    variant("pendulum_tight", "pendulum", {"input_bounds": {"tau": [f"-1.2*{MGL}", f"1.2*{MGL}"]},
                                           "controller": {"prestabilize": "auto"}}),
    variant("inverted_6", "inverted_pendulum", {"input_bounds": {"tau": [-6, 6]}, "controller": {"prestabilize": "auto"}}),
    variant("inverted_tight", "inverted_pendulum", {"input_bounds": {"tau": [f"-1.2*{MGL}", f"1.2*{MGL}"]},
                                                    "controller": {"prestabilize": "auto"}}),
    variant("manchester3d_neural", "manchester3d", {"certificate": {"metric": "neural"},
                                                    "controller": {"prestabilize": "auto"}}),
    variant("manchester3d_wide", "manchester3d", {"domain": {"x1": [-12, 12], "x2": [-12, 12], "x3": [-12, 12]},
                                                  "controller": {"prestabilize": "auto"}}),
    variant("vanderpol", "vanderpol", {}),
    variant("coupled_oscillators", "coupled_oscillators", {}),
    variant("pvtol", "pvtol", {}),
]


def with_settings(text: str, **sections) -> str:
    data = yaml.safe_load(text)
    for section, values in sections.items():
        data[section] = {**(data.get(section) or {}), **values}
    return yaml.safe_dump(data, sort_keys=False)


def certified(text: str, name: str, time_limit: float = 240.0) -> tuple[dict | None, object, float]:
    """The certificate's region (None unless CERTIFIED), the closed loop, the seconds."""
    spec = loads_system(text, f"{name}.yaml")
    t0 = time.perf_counter()
    result = train(spec, Run(time_limit=time_limit))
    _, final = record_from_training(spec, result)
    return (final.report.roa if final.report.certified else None), result.loop, time.perf_counter() - t0


def linear_volume(text: str, name: str, kind: str) -> float:
    """The certified region's volume of the linear controller alone (0 if not certified on X)."""
    spec = loads_system(with_settings(text, controller={"prestabilize": kind}), f"{name}.yaml")
    pre = candidates(spec)[0]
    if kind == "lmi" and pre.kind != "lmi":
        return 0.0
    loop, pre = build_loop(spec, 0, pre)
    pre, _ = with_baseline(pre, loop)
    return float(pre.baseline.get("region_volume", 0.0))


def saturated_basin(loop, points_per_axis: int = 41, samples: int = 2000) -> tuple[float, np.ndarray, np.ndarray]:
    """The volume of the points of X whose trajectory under u = sat_U(u(x)) ends within 1% of
    X's half-widths of x* (a grid for two states, random samples above), and the start points
    and their outcome. The horizon, max(20, 12 / rho) s (at most 150), lets a trajectory that
    decays at the certified rate reach that 1%."""
    horizon = min(150.0, max(20.0, 12.0 / loop.rho))
    plant, ctrl = loop.plant, loop.controller.frozen()
    X, xs = plant.domain, plant.x_star
    n = X.shape[0]
    if n == 2:
        axes = [torch.linspace(float(X[i, 0]), float(X[i, 1]), points_per_axis, dtype=D) for i in range(2)]
        x = torch.cartesian_prod(*axes)
    else:
        gen = torch.Generator().manual_seed(0)
        x = X[:, 0] + torch.rand(samples, n, generator=gen, dtype=D) * (X[:, 1] - X[:, 0])
    start = x.clone()
    A = plant.jacobian(xs[None])[0] + plant.g @ loop.controller.jacobian(xs[None])[0]
    dt = min(0.01, 0.5 / float(torch.linalg.eigvals(A.detach()).abs().max()))

    def F(x):
        with torch.no_grad():
            return plant.closed_loop(x, plant.saturate(ctrl(x)))
    for _ in range(int(horizon / dt)):
        k1 = F(x); k2 = F(x + dt / 2 * k1); k3 = F(x + dt / 2 * k2); k4 = F(x + dt * k3)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    half = (X[:, 1] - X[:, 0]) / 2
    ok = ((x - xs).abs() <= 0.01 * half).all(-1) & torch.isfinite(x).all(-1)
    vol_X = float(torch.prod(X[:, 1] - X[:, 0]))
    return float(ok.double().mean()) * vol_X, start.numpy(), ok.numpy()


def plot(name: str, loop, roa: dict | None, lqr_roa: dict | None, start, ok) -> str:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    X = loop.plant.domain.numpy()
    fig, ax = plt.subplots(figsize=(6, 4.5))
    ax.scatter(start[ok, 0], start[ok, 1], s=4, c="tab:green", label="simulated basin (saturated)")
    g = np.stack(np.meshgrid(np.linspace(*X[0], 300), np.linspace(*X[1], 300)), -1).reshape(-1, 2)
    for r, colour, label in ((roa, "tab:blue", "certified R (ccmcert)"), (lqr_roa, "tab:red", "certified R (LQR alone)")):
        if r is not None:
            inside = Region.of(r).contains(torch.tensor(g, dtype=D)).numpy().reshape(300, 300)
            ax.contour(np.linspace(*X[0], 300), np.linspace(*X[1], 300), inside.astype(float), levels=[0.5], colors=colour)
            ax.plot([], [], c=colour, label=label)
    ax.set_xlim(*X[0]); ax.set_ylim(*X[1]); ax.legend(loc="upper right", fontsize=8); ax.set_title(name)
    path = ROOT / "bench" / "out" / f"roa_{name}.png"
    path.parent.mkdir(exist_ok=True)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return str(path.relative_to(ROOT))


def lqr_region(text: str, name: str) -> dict | None:
    from ccmcert.design.prestabilize import linear_part
    from ccmcert.region.region import region_of_attraction

    spec = loads_system(with_settings(text, controller={"prestabilize": "lqr"}), f"{name}.yaml")
    loop, pre = build_loop(spec, 0, candidates(spec)[0])
    pre, rep = with_baseline(pre, loop)
    if rep is None or not rep.certified:
        return None
    lin = linear_part(loop)
    with torch.no_grad():
        return region_of_attraction(lin, lin.plant.domain, lin.plant.x_star, lin.residual())


def row(name: str, text: str) -> dict:
    roa, loop, secs = certified(text, name)
    vol = Region.of(roa).volume if roa else 0.0
    lqr_v, lmi_v = linear_volume(text, name, "lqr"), linear_volume(text, name, "lmi")
    bounded = bool(torch.isfinite(loop.plant.domain).all())
    basin, start, ok = saturated_basin(loop) if bounded else (0.0, None, None)  # no grid of an unbounded X
    U = loop.plant.input_bounds
    out = {"row": name, "n": loop.plant.n, "limits": "none" if U is None else
           ", ".join(f"[{lo:.4g}, {hi:.4g}]" for lo, hi in U.tolist()), "certified": f"{vol:.4g}", "lqr": f"{lqr_v:.4g}", "lmi": f"{lmi_v:.4g}",
           "basin": f"{basin:.4g}",
           "cert/basin": f"{vol / basin:.3g}" if basin > 0 else "-",
           "gain": f"{vol / max(lqr_v, lmi_v):.3g}" if 0 < max(lqr_v, lmi_v) < math.inf else "-",
           "train s": f"{secs:.1f}", "verdict": "CERTIFIED" if roa else "not certified"}
    if name.startswith("manchester3d"):
        far = torch.tensor([[10.0, 10.0, 10.0]], dtype=D)
        out["(10,10,10) in R"] = bool(Region.of(roa).contains(far)[0]) if roa else False
    if loop.plant.n == 2 and bounded:
        out["figure"] = plot(name, loop, roa, lqr_region(text, name), start, ok)
    return out


def cached_row(name: str, text: str, fresh: bool) -> dict:
    """A row, computed once: bench/out/roa_rows/NAME.json keeps it (--fresh recomputes)."""
    import json
    path = ROOT / "bench" / "out" / "roa_rows" / f"{name}.json"
    if path.exists() and not fresh:
        return json.loads(path.read_text())
    r = row(name, text)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(r, default=str))
    return r


def main() -> None:
    torch.set_num_threads(1)
    fresh = "--fresh" in sys.argv
    wanted = [a for a in sys.argv[1:] if a != "--fresh"]
    rows = [cached_row(name, text, fresh) for name, text in ROWS if not wanted or any(w in name for w in wanted)]
    cols = ["row", "n", "limits", "verdict", "certified", "lqr", "lmi", "basin", "cert/basin", "gain", "train s"]
    print(table(rows, cols))
    for r in rows:
        if "(10,10,10) in R" in r:
            print(f"{r['row']}: (10, 10, 10) in the certified region: {r['(10,10,10) in R']}")
        if "figure" in r:
            print(f"{r['row']}: {r['figure']}")
    print(f"machine: {machine()}")
    write_json("roa", {"rows": rows, "machine": machine()})


if __name__ == "__main__":
    main()
