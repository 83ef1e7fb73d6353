"""Benchmark of issue 6 item 1: tightness of the enclosures of du/dx over boxes.

For the controllers of systems/*.yaml (untrained, W_o re-drawn with gain 1 so that the
network part matters) and for random slope-restricted networks (sweeps over the width
32..512, the depth 1..4 and the input dimension n = 2..6), on boxes of half-width
0.01, 0.1 and 1.0 around sampled points, the ratio

    (width of the enclosure of an entry of du/dx) / (its range estimated by sampling)

per entry, for
  - ccmcert's per-box `controller_jacobian_box` (the default: interval propagation
    intersected with the affine form of bounds.controller_jacobian_affine),
  - the same with `affine=False`: interval propagation alone ("ccmcert interval"),
  - the paper's global `algorithm1` (one enclosure for all of R^n),
  - immrax (if installed) on exactly the same float64 weights and boxes:
      natif(J)       natural inclusion (immrax.natif) of the explicit Jacobian function
                     J(x) = -K + s W_o D_L W_L ... D_1 W_1, sigma'(v) = a + (1-a)/(1+exp(-v))
                     (the same algebra ccmcert encloses: isolates the interval engine);
      natif(jacfwd)  immrax.natif(jax.jacfwd(u)), u written with immrax's own softplus
                     form a v + (1-a) log1p(exp(v)) (pure autodiff, no hand-written sigma');
      jacM           immrax.jacM(u), i.e. natif(jax.jacrev(u)): the Jacobian enclosure
                     immrax's jacif/mjacif are built on (reverse-mode order of products);
      jacif(J)       immrax.jacif(J): the Jacobian-based (mean-value, centred) inclusion of
                     J itself, J(c) + natif(dJ/dx)(B) (B - c) (second derivatives of N);
      mjacif(J)      immrax.mjacif(J): the mixed Jacobian inclusion (coordinates released one
                     at a time from the centre, each with dJ/dx over the box of those already
                     released), tighter than jacif; the peer's (arXiv 2603.28011) route;
      linbp(J)       immrax.linbp (the linear bound propagation behind immrax.neural.crown and
                     fastlin) on J with sigma' written through lax.logistic: a CROWN-style linear
                     relaxation; one hidden layer only, since with two or more J needs
                     sigma(pre_1) = a v + (1-a) log1p(exp(v)) and linbp has no rule for exp/log1p;
      jacif & natif  the intersection of jacif(J) and natif(J) (both sound, so is their meet).

The range is sampled at 2000 points per box (all corners when 2^n <= 1024, the centre,
the rest uniform), so it is an inner estimate: the ratios are upper estimates of the true
overestimation. Every sampled Jacobian is also checked against every enclosure (a miss by
ccmcert would be a soundness bug; immrax does not round outward, so it may miss by an ulp).

    python bench/tightness.py                       # ccmcert columns only
    /tmp/benchvenv/bin/python bench/tightness.py    # with immrax (venv with immrax + jax)

Prints tables and writes bench/out/tightness.json.
"""

from __future__ import annotations

import glob
import math
import sys
import time

import numpy as np
import torch

from _common import ROOT, machine, table, write_json
from ccmcert.model.enclosures import algorithm1, controller_jacobian_box
from ccmcert.arith.interval import Interval
from ccmcert.model.nets import Controller
from ccmcert.model.spec import load_system
from ccmcert.train.train import build_loop

DTYPE = torch.float64
HALF_WIDTHS = (0.01, 0.1, 1.0)
BOXES = 8          # boxes per setting and half-width
POINTS = 2000      # samples per box
ALPHA = 0.3        # slope bound of the random networks (the systems' own alpha otherwise)

CC, CCI, ALG1 = "ccmcert box", "ccmcert interval", "algorithm1"
IMMRAX = ("immrax natif(J)", "immrax natif(jacfwd)", "immrax jacM", "immrax jacif(J)", "immrax mjacif(J)",
          "immrax linbp(J)")
LINBP_NA = "n.a. (depth>1, see doc)"
BOTH = "jacif(J) & natif(J)"  # the intersection of the two immrax enclosures (what a centred form adds)


# ------------------------------------------------------------------ immrax side


def immrax_status() -> tuple[bool, dict]:
    try:
        import jax
        jax.config.update("jax_enable_x64", True)
        import immrax  # noqa: F401
        from importlib.metadata import version
        return True, {"immrax": version("immrax"), "jax": version("jax"), "jaxlib": version("jaxlib")}
    except Exception as exc:  # ImportError, or a broken install
        return False, {"immrax": f"not installed ({type(exc).__name__})"}


def jax_functions(ctrl: Controller):
    """u(x), N(x) and the explicit du/dx(x) in jax, from the controller's float64 weights."""
    import jax
    jax.config.update("jax_enable_x64", True)  # float64, as ccmcert (before any array is made)
    import jax.numpy as jnp
    a, s = ctrl.alpha, ctrl.scale
    npf = lambda t: jnp.asarray(t.detach().cpu().numpy(), dtype=jnp.float64)  # noqa: E731
    layers = [(npf(W), npf(b)) for W, b in ctrl.layers()]
    Wo, bo, K = npf(ctrl.W_o), npf(ctrl.b_o), npf(ctrl.K)
    xs, us = npf(ctrl.x_star), npf(ctrl.u_star)
    n = ctrl.n

    def sigma(v):  # immrax.neural's softplus form; same function as ccmcert's leaky_softplus
        return a * v + (1.0 - a) * jnp.log1p(jnp.exp(v))

    def dsigma(v):  # sigma'(v) = a + (1 - a) sigmoid(v), sigmoid written with primitives natif knows
        return a + (1.0 - a) / (1.0 + jnp.exp(-v))

    def N(x):
        z = x
        for W, b in layers:
            z = sigma(W @ z + b)
        return Wo @ z + bo

    def u(x):
        lin = -(K @ (x - xs))
        if ctrl.anchor:
            return us + lin + s * (N(x) - N(xs))
        return lin + s * N(x)

    def dudx(x):  # -K + s W_o D_L W_L ... D_1 W_1, in the forward order ccmcert uses
        z, J = x, jnp.eye(n)
        for W, b in layers:
            pre = W @ z + b
            J = dsigma(pre)[:, None] * (W @ J)
            z = sigma(pre)
        return -K + s * (Wo @ J)

    def dudx_logistic(x):  # the same J with sigma' through lax.logistic, the sigmoid linbp relaxes
        z, J = x, jnp.eye(n)
        for i, (W, b) in enumerate(layers):
            pre = W @ z + b
            J = (a + (1.0 - a) * jax.nn.sigmoid(pre))[:, None] * (W @ J)
            if i + 1 < len(layers):  # the last layer's output is not needed (and not traced)
                z = sigma(pre)
        return -K + s * (Wo @ J)

    return u, dudx, dudx_logistic


def _reshaped(F, m: int, n: int):
    """An inclusion of the flattened (m n,) Jacobian as one of the (m, n) matrix."""
    import immrax as irx

    def G(box):
        r = F(box)
        return irx.interval(r.lower.reshape(m, n), r.upper.reshape(m, n))
    return G


def immrax_methods(ctrl: Controller) -> dict:
    """name -> jitted, vmapped (lo, hi) (B, n) -> (lo, hi) (B, m, n) of each immrax inclusion."""
    import jax
    import immrax as irx
    u, dudx, dudx_logistic = jax_functions(ctrl)
    incl = {
        "immrax natif(J)": irx.natif(dudx),
        "immrax natif(jacfwd)": irx.natif(jax.jacfwd(u)),
        "immrax jacM": lambda box: irx.jacM(u)(box)[0],
        "immrax jacif(J)": irx.jacif(dudx),
        # the mixed Jacobian inclusion (immrax.mjacif, the route of arXiv 2603.28011): one input
        # coordinate at a time from the centre, each step with the Jacobian enclosed over the box
        # of the coordinates already released; it takes a vector-valued function, so J flattened
        "immrax mjacif(J)": _reshaped(irx.mjacif(lambda x: dudx(x).reshape(-1)), ctrl.m, ctrl.n),
    }
    if len(ctrl.hidden) == 1:
        # immrax.linbp (the forward linear bound propagation behind immrax.neural.crown/fastlin)
        # on J itself: CROWN-style linear relaxation of the sigmoid in sigma', concretized over
        # the box. With two or more layers J needs z_1 = sigma(pre_1), i.e. exp and log1p,
        # which linbp does not support (NotImplementedError: exp not in linbp_registry).
        lin = irx.linbp_fn(dudx_logistic)

        def linbp_box(box):
            r = lin(box)
            return irx.interval(r.l, r.u)
        incl["immrax linbp(J)"] = linbp_box

    def batched(F):
        def one(lo, hi):
            r = F(irx.interval(lo, hi))
            return r.lower, r.upper
        return jax.jit(jax.vmap(one))

    return {k: batched(F) for k, F in incl.items()}


def run_immrax(fn, lo: torch.Tensor, hi: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    l, h = fn(lo.numpy(), hi.numpy())
    l.block_until_ready()
    return np.asarray(l), np.asarray(h)


# ------------------------------------------------------------------ settings


def system_settings() -> list[dict]:
    out = []
    for i, p in enumerate(sorted(glob.glob(str(ROOT / "systems" / "*.yaml")))):
        spec = load_system(p)
        loop, _ = build_loop(spec)
        ctrl = loop.controller
        gen = torch.Generator().manual_seed(100 + i)
        with torch.no_grad():  # gain 1: the network part of du/dx is O(1), not 0.1
            ctrl.W_o.copy_(torch.randn(ctrl.m, ctrl.W_o.shape[1], generator=gen, dtype=DTYPE) / math.sqrt(ctrl.W_o.shape[1]))
        dom = np.array(spec.domain, dtype=float)
        xs = ctrl.x_star.numpy()
        lo = np.where(np.isfinite(dom[:, 0]), dom[:, 0], xs - 2.0)
        hi = np.where(np.isfinite(dom[:, 1]), dom[:, 1], xs + 2.0)
        out.append({"setting": f"system {spec.name}", "ctrl": ctrl, "centre_lo": lo, "centre_hi": hi})
    return out


def random_settings() -> list[dict]:
    """One-at-a-time sweeps around (n=4, width 64, depth 2)."""
    combos = [(4, w, 2) for w in (32, 64, 128, 256, 512)] + [(4, 64, d) for d in (1, 3, 4)] + \
             [(n, 64, 2) for n in (2, 3, 5, 6)]
    out = []
    for k, (n, w, d) in enumerate(combos):
        ctrl = Controller(n, 1, (w,) * d, ALPHA, torch.zeros(n, dtype=DTYPE), torch.zeros(1, dtype=DTYPE),
                          K=None, anchor=True, seed=200 + k, out_gain=1.0)
        out.append({"setting": f"random n={n} {w}x{d}", "ctrl": ctrl, "centre_lo": -np.ones(n), "centre_hi": np.ones(n)})
    return out


def make_boxes(st: dict, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Centres for every half-width: (H*BOXES, n) lo, hi and the half-width of each box."""
    n = st["ctrl"].n
    clo, chi = torch.tensor(st["centre_lo"], dtype=DTYPE), torch.tensor(st["centre_hi"], dtype=DTYPE)
    c = clo + torch.rand(len(HALF_WIDTHS) * BOXES, n, generator=gen, dtype=DTYPE) * (chi - clo)
    h = torch.tensor(HALF_WIDTHS, dtype=DTYPE).repeat_interleave(BOXES)[:, None]
    return c - h, c + h, h[:, 0]


def sample_points(lo: torch.Tensor, hi: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """(B, POINTS, n): corners (all if 2^n <= 1024), the centre, the rest uniform."""
    B, n = lo.shape
    parts = []
    if 2**n <= 1024:
        corners = torch.tensor(np.array(np.meshgrid(*[[0.0, 1.0]] * n, indexing="ij")).reshape(n, -1).T, dtype=DTYPE)
        parts.append(corners.expand(B, -1, -1))
    parts.append(torch.full((B, 1, n), 0.5, dtype=DTYPE))
    k = POINTS - sum(p.shape[1] for p in parts)
    parts.append(torch.rand(B, k, n, generator=gen, dtype=DTYPE))
    t = torch.cat(parts, 1)
    return lo[:, None] + t * (hi - lo)[:, None]


# ------------------------------------------------------------------ measurement


def quantiles(r: np.ndarray) -> dict:
    if r.size == 0:
        return {"median": None, "p90": None, "entries": 0}
    return {"median": float(np.median(r)), "p90": float(np.quantile(r, 0.9)), "entries": int(r.size)}


def evaluate(st: dict, have_immrax: bool, gen: torch.Generator) -> list[dict]:
    ctrl = st["ctrl"]
    lo, hi, hw = make_boxes(st, gen)
    B, n, m = lo.shape[0], ctrl.n, ctrl.m
    with torch.no_grad():
        pts = sample_points(lo, hi, gen)
        Js = ctrl.jacobian(pts.reshape(-1, n)).reshape(B, -1, m, n).numpy()
        smin, smax = Js.min(1), Js.max(1)
        encl = {}
        t = time.perf_counter()
        r = controller_jacobian_box(ctrl, Interval(lo, hi))
        encl[CC] = (r.lo.numpy(), r.hi.numpy(), time.perf_counter() - t)
        t = time.perf_counter()
        r = controller_jacobian_box(ctrl, Interval(lo, hi), affine=False)
        encl[CCI] = (r.lo.numpy(), r.hi.numpy(), time.perf_counter() - t)
        a1 = algorithm1(ctrl)
        encl[ALG1] = (a1.lo.expand(B, m, n).numpy(), a1.hi.expand(B, m, n).numpy(), 0.0)
    notes = {}
    if have_immrax:
        notes["immrax linbp(J)"] = LINBP_NA
        for name, fn in immrax_methods(ctrl).items():
            t = time.perf_counter()
            try:
                l, h = run_immrax(fn, lo, hi)
                encl[name] = (l, h, time.perf_counter() - t)  # includes jit compilation
            except Exception as exc:  # e.g. out of memory for the second derivatives of wide nets
                notes[name] = f"failed: {type(exc).__name__}: {str(exc)[:120]}"
        if "immrax natif(J)" in encl and "immrax jacif(J)" in encl:
            (l1, h1, t1), (l2, h2, t2) = encl["immrax natif(J)"], encl["immrax jacif(J)"]
            encl[BOTH] = (np.maximum(l1, l2), np.minimum(h1, h2), t1 + t2)
    rows = []
    scale = 1.0 + np.abs(Js).max()
    true_w = smax - smin
    for hwv in HALF_WIDTHS:
        sel = (hw.numpy() == hwv)
        row = {"setting": st["setting"], "n": n, "m": m, "hidden": list(ctrl.hidden), "alpha": ctrl.alpha,
               "half_width": hwv, "methods": {}}
        tw = true_w[sel]
        ok_true = tw > 1e-13 * scale
        for name in (CC, CCI, ALG1) + IMMRAX + (BOTH,):
            if name not in encl:
                row["methods"][name] = {"status": notes.get(name, "not installed")}
                continue
            l, h, secs = encl[name]
            l, h = l[sel], h[sel]
            w = h - l
            bounded = np.isfinite(w)
            ratio = w[bounded & ok_true] / tw[bounded & ok_true]
            Jsel = Js[sel]
            strict = int(((Jsel < l[:, None]) | (Jsel > h[:, None])).sum())
            tol = 1e-12 * (1.0 + np.abs(Jsel))
            loose = int(((Jsel < l[:, None] - tol) | (Jsel > h[:, None] + tol)).sum())
            d = quantiles(ratio)
            d.update({"unbounded_entries": int((~bounded).sum()), "misses_strict": strict, "misses_beyond_1e-12": loose,
                      "seconds_all_boxes": secs, "status": "ok"})
            if name != CC and CC in encl:
                wc = encl[CC][1][sel] - encl[CC][0][sel]
                good = bounded & np.isfinite(wc) & (wc > 0)
                d["width_over_ccmcert_median"] = float(np.median(w[good] / wc[good])) if good.any() else None
            row["methods"][name] = d
        rows.append(row)
    return rows


def fmt(d: dict) -> str:
    if d.get("status") != "ok":
        return d.get("status", "")[:24]
    if d["median"] is None:
        return "unbounded"
    f = lambda v: f"{v:.3g}"  # noqa: E731
    s = f"{f(d['median'])} / {f(d['p90'])}"
    if d["unbounded_entries"]:
        s += f" ({d['unbounded_entries']} inf)"
    return s


def summary(rows: list[dict]) -> list[dict]:
    """Per half-width and method over all settings: median of the per-setting medians and
    the share of settings where the method is tighter (median width) than ccmcert box."""
    out = []
    for hwv in HALF_WIDTHS:
        sub = [r for r in rows if r["half_width"] == hwv]
        row = {"half-width": hwv}
        for name in (CC, CCI, ALG1) + IMMRAX + (BOTH,):
            meds = [r["methods"][name]["median"] for r in sub if r["methods"][name].get("status") == "ok"
                    and r["methods"][name]["median"] is not None]
            if not meds:
                row[name] = sub[0]["methods"][name].get("status", "")[:24] if sub else ""
                continue
            txt = f"{np.median(meds):.3g}"
            if name != CC:
                rel = [r["methods"][name].get("width_over_ccmcert_median") for r in sub
                       if r["methods"][name].get("status") == "ok"]
                rel = [v for v in rel if v is not None]
                if rel:
                    txt += f" [x{np.median(rel):.3g} cc]"
            if len(meds) < len(sub):
                txt += f" ({len(meds)}/{len(sub)} settings)"
            row[name] = txt
        out.append(row)
    return out


def main() -> None:
    torch.set_num_threads(1)  # the results do not depend on it; a shared 2-core machine runs faster so
    t0 = time.perf_counter()
    have, versions = immrax_status()
    gen = torch.Generator().manual_seed(0)
    rows = []
    for st in system_settings() + random_settings():
        t = time.perf_counter()
        rows.extend(evaluate(st, have, gen))
        print(f"  {st['setting']}: {time.perf_counter() - t:.1f} s", file=sys.stderr, flush=True)
    cols = ["setting", "hw"] + [CC, CCI, ALG1] + list(IMMRAX) + [BOTH]
    trows = [{"setting": r["setting"], "hw": r["half_width"], **{k: fmt(v) for k, v in r["methods"].items()}} for r in rows]
    print("Ratio (enclosure width) / (sampled range width) per entry of du/dx: median / 90th percentile")
    print(table(trows, cols))
    print()
    print("Summary: median over settings of the per-setting median ratio [median width relative to ccmcert box]")
    print(table(summary(rows), ["half-width", CC, CCI, ALG1] + list(IMMRAX) + [BOTH]))
    misses = [(r["setting"], r["half_width"], k, v["misses_strict"], v["misses_beyond_1e-12"])
              for r in rows for k, v in r["methods"].items() if v.get("status") == "ok" and v["misses_strict"]]
    print()
    if misses:
        print("Sampled Jacobians OUTSIDE an enclosure (setting, hw, method, strict, beyond 1e-12 rel.):")
        for mrow in misses:
            print("  ", mrow)
    else:
        print("Every sampled Jacobian lies inside every enclosure (strict test).")
    mach = machine()
    print("machine:", mach, "versions:", versions, f"total {time.perf_counter() - t0:.0f} s")
    p = write_json("tightness", {"rows": rows, "summary": summary(rows), "misses": misses, "machine": mach,
                                 "versions": versions, "boxes_per_setting_and_half_width": BOXES, "points_per_box": POINTS,
                                 "seconds": time.perf_counter() - t0})
    print("wrote", p)


if __name__ == "__main__":
    main()
