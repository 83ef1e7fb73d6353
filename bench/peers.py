"""Certified regions of attraction on the Lyapunov peers' own benchmarks (issue 29): for each row,
`ccmcert train` with the file's defaults, then `ccmcert roa` (the invariant union of leaves,
docs/theory.md section 12) beside the certificate's ellipsoid; the certified region is their
union (a lower bound of its volume), against the peer's certified volume; then an independent check: saturated RK4 rollouts (dt 0.01) from points sampled in the
region must stay in it, keep u inside the limits unsaturated, and meet the convergence bound.

    python bench/peers.py                 # the pendulum rows (about 10 minutes on 2 cores)
    python bench/peers.py quadrotor       # rows whose name contains the argument
    python bench/peers.py --max-leaves N  # the region search's leaf budget (default 40000)

The systems are bench/peers/*.yaml (the peers' plants, limits and boxes, continuous time). The
peers' volumes are those issue 29 states, computed by a session from the peers' released weights
and level sets: the inverted pendulum of Yang et al. (ICML 2024, arXiv 2404.07956) with |u| <= 6 and
<= 0.75 on [-12, 12]^2, the two-stage Zubov training (arXiv 2506.01356) with |u| <= 6 on
[-20, 20] x [-100, 100], and the 2-D quadrotor of Yang et al. (their figure's ellipsoid, 0.7 to 1).
Writes bench/out/peers.json and, for each row, bench/out/peers_<row>.png.
"""

from __future__ import annotations

import sys
import time

import torch

from _common import ROOT, machine, table, write_json
from ccmcert.artifact import artifact
from ccmcert.artifact.roa import roa
from ccmcert.model.spec import load_system
from ccmcert.region.invariant import InvariantOptions
from ccmcert.sim.figures import plot_region
from ccmcert.sim.simulate import region_rollouts
from ccmcert.train.train import record_from_training, train

D = torch.float64
ROWS = [  # (name, the peer's certified volume, where the number comes from)
    ("pendulum_u6", 253.3, "Yang et al., released weights"),
    ("pendulum_u075", 203.0, "Yang et al., released weights"),
    ("pendulum_zubov", 3552.0, "two-stage Zubov, released weights"),
    ("quadrotor2d_yang", 0.7, "Yang et al., their figure's ellipsoid (0.7-1)"),
]
DEFAULT = ("pendulum_u6", "pendulum_u075", "pendulum_zubov")


def rollouts(cert, region, k: int = 1000, dt: float = 0.01, T: float = 30.0, seed: int = 0) -> dict:
    """RK4 with u = clip_U(pi(x)) from k points drawn in the member leaves (the nominal parameters)."""
    g = torch.Generator().manual_seed(seed)
    mem = region.leaves[region.member]
    i = torch.randint(0, mem.shape[0], (k,), generator=g)
    z = mem[i, :, 0] + torch.rand(k, mem.shape[1], generator=g, dtype=D) * (mem[i, :, 1] - mem[i, :, 0])
    x = z @ torch.linalg.inv(region.frame.T).T + region.frame.x_star if not region.frame.exact else z
    x = x[region.contains(x)]
    return region_rollouts(cert, region, x, dt=dt, T=T).to_dict()


def row(name: str, peer: float, source: str, max_leaves: int) -> dict:
    system = ROOT / "bench" / "peers" / f"{name}.yaml"
    spec = load_system(system)
    t0 = time.perf_counter()
    result = train(spec)
    t_train = time.perf_counter() - t0
    out = {"row": name, "peer": peer, "peer_source": source, "train_s": round(t_train, 1),
           "certificate": result.report.verdict}
    if not result.report.certified:
        return {**out, "reason": result.report.reason}
    path = ROOT / "bench" / "out" / f"peers_{name}.pt"
    path.parent.mkdir(exist_ok=True)
    artifact.save(record_from_training(spec, result)[0], path)
    cert = artifact.load_certificate(path)
    res = roa(cert, InvariantOptions(max_leaves=max_leaves))
    plot_region(res, cert, ROOT / "bench" / "out" / f"peers_{name}.png")
    vol_x = res.domain_volume
    out.update({"rho": cert.rho, "ellipsoid": res.ellipsoid_volume, "roa_s": round(res.seconds, 1),
                "X": vol_x, "reason": res.reason})
    if res.region is None:
        return {**out, "region": 0.0, "ratio": 0.0}
    r = res.region
    out.update({"region": r.volume, "union": res.union_volume, "share": res.union_volume / vol_x,
                "ratio": res.union_volume / peer, "frame": r.frame.name,
                "members": r.n_members, "leaves": int(r.leaves.shape[0]), "L": r.length_bound})
    t0 = time.perf_counter()
    out["rollouts"] = rollouts(cert, r)
    out["rollouts_s"] = round(time.perf_counter() - t0, 1)
    return out


def main(argv: list[str]) -> None:
    torch.set_num_threads(1)
    max_leaves = 40_000
    if "--max-leaves" in argv:
        k = argv.index("--max-leaves")
        max_leaves = int(argv[k + 1])
        argv = argv[:k] + argv[k + 2:]
    names = [r for r in ROWS if any(a in r[0] for a in argv)] if argv else [r for r in ROWS if r[0] in DEFAULT]
    rows = []
    for name, peer, source in names:
        rows.append(row(name, peer, source, max_leaves))
        r = rows[-1]
        print(f"{name}: union {r.get('union', 0):.4g} (leaves {r.get('region', 0):.4g}) vs peer {peer:.4g} (ratio {r.get('ratio', 0):.3f}), "
              f"ellipsoid {r.get('ellipsoid', 0):.4g}; rollouts {r.get('rollouts')}", flush=True)
    shown = [{"row": r["row"], "peer": f"{r['peer']:.4g}", "ellipsoid": f"{r.get('ellipsoid', 0):.4g}",
              "leaves": f"{r.get('region', 0):.4g}", "union": f"{r.get('union', 0):.4g}",
              "share of X": f"{100 * r.get('share', 0):.1f}%", "union / peer": f"{r.get('ratio', 0):.3f}", "rho": r.get("rho", ""), "train s": r["train_s"],
              "roa s": r.get("roa_s", ""),
              "rollouts": "" if "rollouts" not in r else
              f"{r['rollouts']['starts']} starts, {r['rollouts']['left_region']} left R, bound ratio "
              f"{r['rollouts']['bound_ratio_max']:.3f}"} for r in rows]
    print(table(shown, list(shown[0])))
    print(write_json("peers", {"machine": machine(), "max_leaves": max_leaves, "rows": rows}))


if __name__ == "__main__":
    main(sys.argv[1:])
