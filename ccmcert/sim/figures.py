"""Figures of closed-loop rollouts (matplotlib, no pyplot state): states against time
with x* dashed, the distance against the certified envelope, the baseline beside the
NN controller, and for n = 2 a phase portrait with the vector field, the domain and the
certified region."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from ccmcert.errors import ConfigError
from ccmcert.sim.simulate import DTYPE, FIGURE_SUFFIXES, SimulationResult


# ------------------------------------------------------------------- figure


def _region_outline(region: dict, x_star: np.ndarray, k: int = 200) -> list:
    th = np.linspace(0, 2 * np.pi, k)
    circle = np.stack([np.cos(th), np.sin(th)], 1)
    out = []
    ell = region.get("ellipsoid")
    if ell is not None and math.isfinite(ell["level"]):
        L = np.linalg.cholesky(np.asarray(ell["M"]))
        out.append(("certified M-ellipsoid", x_star + math.sqrt(ell["level"]) * circle @ np.linalg.inv(L)))
    if math.isfinite(region["ball_radius"]):
        out.append(("certified ball", x_star + region["ball_radius"] * circle))
    return out


def plot(cert, result: SimulationResult, path: str | Path) -> None:
    """States against time (one row per state, x* dashed), the normalised distance against
    the certified envelope, the baseline in a second column, and for n = 2 a phase portrait
    with the closed-loop vector field, the domain, the certified region and the trajectories."""
    import matplotlib
    from matplotlib.figure import Figure

    path = Path(path)
    if path.suffix.lower() not in FIGURE_SUFFIXES:
        raise ConfigError(f"-o {path}: the figure format comes from the suffix; allowed: {', '.join(FIGURE_SUFFIXES)}")
    n = len(result.states)
    cols = [("neural controller" + (" (certified)" if result.rate is not None else ""), result.trajectories)]
    if result.baseline:
        cols.append((f"baseline: {result.compare}" + (" (unshifted LQR, same starts)" if result.compare == "lqr"
                                                      else " u = u* (same starts)"), result.baseline))
    phase = n == 2
    ncol = len(cols) + (1 if phase else 0)
    fig = Figure(figsize=(5.2 * ncol, 2.0 * (n + 1) + 0.9), layout="constrained")
    gs = fig.add_gridspec(n + 1, ncol)
    N = len(result.trajectories)
    cmap = matplotlib.colormaps["viridis"]
    colour = [cmap(0.9 * i / max(1, N - 1)) for i in range(N)]
    _title(fig, cert, result)
    axes0: list = []
    for c, (title, trajs) in enumerate(cols):
        _state_panels(fig, gs, c, title, trajs, result, colour, axes0)
        ax = fig.add_subplot(gs[n, c], sharex=axes0[0], sharey=None)
        if result.disturbance is not None and result.region and result.region.get("ellipsoid"):
            _tube_panel(ax, trajs, result, colour)
        else:
            _distance_panel(ax, trajs, result, colour, c == 0)
    if phase:
        _phase_portrait(fig.add_subplot(gs[:, len(cols)]), cert, result, colour)
    _legend(fig, result)
    fig.savefig(path, dpi=130)


def _title(fig, cert, result: SimulationResult) -> None:
    verdict = result.verdict if result.rate is not None else f"{result.verdict}: no certified region"
    fig.suptitle(f"{result.system}: closed-loop simulation ({verdict}; rho = {cert.rho:g})\n{result.integrator}",
                 fontsize=9)
    if result.violations:
        fig.text(0.01, 0.99, f"CERTIFICATE VIOLATED from {len(result.violations)} certified start(s): "
                 f"{[tr.index for tr in result.violations]}", color="red", fontsize=10, weight="bold",
                 ha="left", va="top")


def _state_panels(fig, gs, c: int, title: str, trajs: list, result: SimulationResult, colour: list,
                  axes0: list) -> None:
    """One panel per state over time: the trajectories, x* dashed, the domain's sides dotted."""
    xs, dom = np.asarray(result.x_star), np.asarray(result.domain)
    for i in range(len(result.states)):
        ax = fig.add_subplot(gs[i, c], sharex=axes0[0] if axes0 else None)
        if c == 0:
            axes0.append(ax)
        for tr in trajs:
            ax.plot(tr.t, tr.x[:, i], color=colour[tr.index], lw=1.1,
                    ls="-" if tr.started_in_region or result.rate is None else (0, (4, 1.5)))
            if tr.diverged:
                last = np.nonzero(np.isfinite(tr.x[:, i]))[0]
                if last.size:
                    ax.plot(tr.t[last[-1]], tr.x[last[-1], i], "rx", ms=8, mew=2)
        ax.axhline(xs[i], color="k", ls="--", lw=1)
        for v in dom[i]:
            if math.isfinite(v):
                ax.axhline(v, color="0.6", ls=":", lw=0.8)
        ax.set_ylabel(result.states[i])
        if i == 0:
            n_div = sum(tr.diverged for tr in trajs)
            n_conv = sum(tr.converged for tr in trajs)
            ax.set_title(f"{title}\n{n_conv}/{len(trajs)} converged" + (f", {n_div} DIVERGED (red x)" if n_div else ""),
                         fontsize=9, color="red" if n_div else "black")


def _distance_panel(ax, trajs: list, result: SimulationResult, colour: list, with_bound: bool) -> None:
    """|x - x*| / |x0 - x*| against the certified envelope sqrt(m+/m-) e^(-rho t)."""
    xs = np.asarray(result.x_star)
    lowest = 1.0
    for tr in trajs:
        if tr.initial_distance <= 0:
            continue
        r = np.linalg.norm(tr.x - xs, axis=1) / tr.initial_distance
        ok = np.isfinite(r) & (r > 0)
        if ok.any():
            lowest = min(lowest, float(r[ok].min()))
        style = "-" if tr.started_in_region else (0, (4, 1.5))
        ax.semilogy(tr.t[ok], r[ok], color=colour[tr.index], lw=1.1, ls=style)
        if tr.diverged and ok.any():
            ax.semilogy(tr.t[ok][-1], r[ok][-1], "rx", ms=8, mew=2)
        if tr.controller == "nn" and tr.bound_violated_at is not None and tr.started_in_region:
            ax.axvline(tr.bound_violated_at, color="red", lw=1.5)
    if result.rate is not None and with_bound:
        t = trajs[0].t
        ax.semilogy(t, result.overshoot * np.exp(-result.rate * t), "k--", lw=1.2,
                    label=r"certified bound $\sqrt{m^+/m^-}\,e^{-\rho t}$")
        ax.legend(fontsize=7, loc="lower left")
    ax.set_ylim(bottom=max(lowest * 0.5, 1e-12))
    ax.set_ylabel(r"$|x - x^*| \,/\, |x_0 - x^*|$")
    ax.set_xlabel("t [s]")


def _tube_panel(ax, trajs: list, result: SimulationResult, colour: list) -> None:
    """Under a disturbance: |x - x*|_M against the certified tube and the region's level."""
    ell, tube = result.region["ellipsoid"], result.disturbance
    M, xs = np.asarray(ell["M"]), np.asarray(result.x_star)
    for tr in trajs:
        d = tr.x - xs
        v = np.sqrt(np.maximum(np.einsum("ti,ij,tj->t", d, M, d), 0.0))
        ax.plot(tr.t, v, color=colour[tr.index], lw=1.1, ls="-" if tr.started_in_region else (0, (4, 1.5)))
    ax.axhline(tube["tube_radius_M"], color="k", ls="--", lw=1.2,
               label=rf"tube $r_p + \sigma \bar w / \rho$ = {tube['tube_radius_M']:.3g}")
    ax.axhline(np.sqrt(ell["level"]), color="tab:blue", ls=":", lw=1.2, label=r"region $\sqrt{c}$")
    ax.legend(fontsize=7, loc="upper right")
    ax.set_ylabel(rf"$|x - x^*|_M$, $|w| \leq {tube['bound']:.3g}$")
    ax.set_xlabel("t [s]")


def _legend(fig, result: SimulationResult) -> None:
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], color="k", ls="--", label="x*"),
               Line2D([], [], color="0.3", ls="-", label="start in certified region"),
               Line2D([], [], color="0.3", ls=(0, (4, 1.5)), label="start outside it"),
               Line2D([], [], color="r", ls="", marker="x", label="diverged (stopped)")]
    if result.violations:
        handles.append(Line2D([], [], color="red", lw=1.5, label="certified bound first broken"))
    fig.legend(handles=handles, loc="outside lower center", ncol=len(handles), fontsize=8, frameon=False)


def _phase_portrait(ax, cert, result: SimulationResult, colour: list) -> None:
    from matplotlib.patches import Rectangle

    xs = np.asarray(result.x_star)
    dom = np.asarray(result.domain)
    pts = [tr.x[np.isfinite(tr.x).all(1)] for tr in result.trajectories + result.baseline]
    pts = np.concatenate([p for p in pts if p.size] + [xs[None]])
    lo, hi = pts.min(0), pts.max(0)
    if np.isfinite(dom).all():
        span = dom[:, 1] - dom[:, 0]
        lo = np.maximum(np.minimum(lo, dom[:, 0]), dom[:, 0] - 1.0 * span)
        hi = np.minimum(np.maximum(hi, dom[:, 1]), dom[:, 1] + 1.0 * span)
    pad = 0.06 * np.maximum(hi - lo, 1e-6)
    lo, hi = lo - pad, hi + pad
    g0, g1 = np.meshgrid(np.linspace(lo[0], hi[0], 31), np.linspace(lo[1], hi[1], 31))
    grid = torch.tensor(np.stack([g0.ravel(), g1.ravel()], 1), dtype=DTYPE)
    dyn = cert.system.plant
    with torch.no_grad():
        v = dyn.closed_loop(grid, cert.controller(grid)).numpy()
    ax.streamplot(g0, g1, v[:, 0].reshape(g0.shape), v[:, 1].reshape(g0.shape), color="0.75", density=1.1,
                  linewidth=0.6, arrowsize=0.7)
    if np.isfinite(dom).all():
        ax.add_patch(Rectangle(dom[:, 0], *(dom[:, 1] - dom[:, 0]), fill=False, ec="0.3", lw=1.2, label="domain X"))
    if result.region is not None:
        for (name, curve), style in zip(_region_outline(result.region, xs), ("-", ":")):
            ax.plot(curve[:, 0], curve[:, 1], color="tab:green", lw=1.6, ls=style, label=name)
    for tr in result.trajectories:
        ax.plot(tr.x[:, 0], tr.x[:, 1], color=colour[tr.index], lw=1.2,
                ls="-" if tr.started_in_region or result.rate is None else (0, (4, 1.5)))
        ax.plot(*tr.x0, "o", color=colour[tr.index], ms=4, mfc=colour[tr.index] if tr.started_in_region else "white")
    for tr in result.baseline:
        ax.plot(tr.x[:, 0], tr.x[:, 1], color="tab:orange", lw=0.9, ls="--", alpha=0.8)
    for tr in result.trajectories + result.baseline:
        if tr.diverged:
            ok = np.nonzero(np.isfinite(tr.x).all(1))[0]
            if ok.size:
                ax.plot(*tr.x[ok[-1]], "rx", ms=8, mew=2)
    ax.plot(*xs, "k*", ms=12, label="x*")
    if result.baseline:
        ax.plot([], [], color="tab:orange", ls="--", label=f"baseline ({result.compare})")
    ax.plot([], [], color="0.3", label="neural closed loop")
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    outside = sum(bool(((tr.x[np.isfinite(tr.x).all(1)] < lo) | (tr.x[np.isfinite(tr.x).all(1)] > hi)).any())
                  for tr in result.trajectories + result.baseline)
    if outside:
        ax.text(0.01, 0.01, f"{outside} trajectory(ies) leave this view: see the time plots", transform=ax.transAxes,
                fontsize=7, color="red", ha="left", va="bottom")
    ax.set_xlabel(result.states[0])
    ax.set_ylabel(result.states[1])
    ax.set_title("phase portrait: neural closed-loop vector field (grey)", fontsize=9)
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.09), ncol=3, frameon=False)


# ------------------------------------------------------------ tracking figure


def plot_tracking(cert, run, tube, path: str | Path) -> None:
    """A tracked reference: each state against x_d(t) (X's sides dotted), each input against its
    limits, the tracking error |x - x_d|_M of every start against the certified bound r(t), and
    the path in space where the reference names position states (`path:`)."""
    import matplotlib
    from matplotlib.figure import Figure

    path = Path(path)
    if path.suffix.lower() not in FIGURE_SUFFIXES:
        raise ConfigError(f"-o {path}: the figure format comes from the suffix; allowed: {', '.join(FIGURE_SUFFIXES)}")
    n, m = run.x.shape[2], run.u.shape[2]
    rows = max(n, m + 2)
    extra = 1 if run.path_states else 0
    fig = Figure(figsize=(4.6 * (2 + extra), 1.5 * rows + 1.0), layout="constrained")
    gs = fig.add_gridspec(rows, 2 + extra)
    colour = [matplotlib.colormaps["viridis"](0.9 * i / max(1, run.x.shape[0] - 1)) for i in range(run.x.shape[0])]
    verdict = "all within the bound" if run.ok else f"BOUND BROKEN by {len(run.broke_bound)}, limits by {len(run.broke_limits)}"
    fig.suptitle(f"{cert.system.name}: tracking {tube.reference} ({tube.verdict}, r0 = {tube.r0:.3g}, rho = {cert.rho:g}); "
                 f"{run.x.shape[0]} starts in the tube, {verdict}", fontsize=9, color="black" if run.ok else "red")
    dom = cert.domain.numpy()
    for i in range(n):
        ax = fig.add_subplot(gs[i * rows // n:(i + 1) * rows // n, 0])
        _against(ax, run.t, run.x[:, :, i], run.x_d[:, i], colour, dom[i], run.states[i])
    for j in range(m):
        ax = fig.add_subplot(gs[j, 1])
        _against(ax, run.t, run.u[:, :, j], run.u_d[:, j], colour, None if run.limits is None else run.limits[j],
                 run.inputs[j])
    _error_panel(fig.add_subplot(gs[m:, 1]), run, colour)
    if run.path_states:
        _path_panel(fig, gs[:, 2], run, colour)
    fig.savefig(path, dpi=130)


def _against(ax, t, values, reference, colour, sides, label: str) -> None:
    for k in range(values.shape[0]):
        ax.plot(t, values[k], color=colour[k], lw=0.8)
    ax.plot(t, reference, color="k", ls="--", lw=1.2)
    for v in ([] if sides is None else sides):
        if math.isfinite(v):
            ax.axhline(v, color="r", ls=":", lw=0.9)
    ax.set_ylabel(label, fontsize=8)
    ax.tick_params(labelsize=7)


def _error_panel(ax, run, colour) -> None:
    for k in range(run.error.shape[0]):
        ax.plot(run.t, np.maximum(run.error[k], 1e-300), color=colour[k], lw=0.8)
    ax.plot(run.t, run.bound, color="r", lw=1.6, label="certified bound r(t)")
    ax.set_yscale("log")
    ax.set_xlabel("t", fontsize=8)
    ax.set_ylabel("|x - x_d|_M", fontsize=8)
    ax.legend(fontsize=7)


def _path_panel(fig, spec, run, colour) -> None:
    idx = [run.states.index(s) for s in run.path_states]
    three = len(idx) == 3
    ax = fig.add_subplot(spec, projection="3d" if three else None)
    for k in range(run.x.shape[0]):
        ax.plot(*[run.x[k, :, i] for i in idx], color=colour[k], lw=0.7)
    ax.plot(*[run.x_d[:, i] for i in idx], color="k", ls="--", lw=1.4, label="reference")
    ax.set_xlabel(run.path_states[0])
    ax.set_ylabel(run.path_states[1])
    if three:
        ax.set_zlabel(run.path_states[2])
    ax.legend(fontsize=7)


def plot_region(result, cert, path: str | Path, resolution: int = 400) -> None:
    """An invariant region (ccmcert.artifact.roa.RoaResult) against the certificate's ellipsoid:
    for two states the plane of X, for more the planes through x* of states (1, 2), (3, 4), ...
    (at most three), each rasterised from `contains` at resolution^2 points, with X's sides."""
    from matplotlib.colors import ListedColormap
    from matplotlib.figure import Figure

    path = Path(path)
    if path.suffix.lower() not in FIGURE_SUFFIXES:
        raise ConfigError(f"--figure {path}: the figure format comes from the suffix; allowed: {', '.join(FIGURE_SUFFIXES)}")
    region, ell = result.region, cert.region_of_attraction
    dom = torch.as_tensor(cert.system.domain, dtype=DTYPE)
    n, names = dom.shape[0], cert.system.states
    pairs = [(i, i + 1) for i in range(0, n - 1, 2)][:3] if n > 2 else [(0, 1)]
    fig = Figure(figsize=(4.8 * len(pairs), 4.6), layout="constrained")
    share = "none" if region is None else f"{region.volume:.4g} ({100 * region.share:.1f}% of X, {region.frame.name} frame)"
    fig.suptitle(f"{cert.system.name}: invariant region {share}\nellipsoid {result.ellipsoid_volume:.4g}, union "
                 f">= {result.union_volume:.4g} (rho = {cert.rho:g})", fontsize=9)
    for k, (i, j) in enumerate(pairs):
        ax = fig.add_subplot(1, len(pairs), k + 1)
        a = torch.linspace(float(dom[i, 0]), float(dom[i, 1]), resolution, dtype=DTYPE)
        b = torch.linspace(float(dom[j, 0]), float(dom[j, 1]), resolution, dtype=DTYPE)
        A, B = torch.meshgrid(a, b, indexing="xy")
        x = cert.x_star.expand(A.numel(), n).clone()
        x[:, i], x[:, j] = A.flatten(), B.flatten()
        img = np.zeros(A.numel())
        if ell is not None:
            img[ell.contains(x).numpy()] = 1
        if region is not None:
            img[region.contains(x).numpy()] += 2
        cmap = ListedColormap(["white", "#9ecae1", "#a1d99b", "#31a354"])
        ax.imshow(img.reshape(A.shape), origin="lower", extent=(float(a[0]), float(a[-1]), float(b[0]), float(b[-1])),
                  cmap=cmap, vmin=0, vmax=3, aspect="auto", interpolation="nearest")
        ax.plot(*cert.x_star[[i, j]].tolist(), "k+", ms=8)
        ax.set_xlabel(names[i])
        ax.set_ylabel(names[j])
        ax.set_title("X" if n == 2 else f"slice through x* ({names[i]}, {names[j]})", fontsize=8)
    fig.text(0.01, 0.01, "blue: ellipsoid only; light green: invariant region only; dark green: both", fontsize=7)
    fig.savefig(path, dpi=130)
