"""Rendering of the library's results with rich, for the command line (ccmcert.cli.cli): the
verdict panel, the region, verify's checks, grid-bound's table and the simulation's tables.
Nothing here computes; every function takes a result and returns or prints its rendering."""

from __future__ import annotations

import math

from rich import box
from rich.console import Console
from rich.markup import escape
from rich.panel import Panel
from rich.table import Table

from ccmcert.region.region import Region

VERDICT_STYLE = {"CERTIFIED": "bold green", "FALSIFIED": "bold red", "UNKNOWN": "bold yellow"}



def domain_text(states, domain, grown: bool = False) -> str:
    """The domain a verdict is about, one interval per state (the sub-box under certificate.region
    grow): what the user reads to see what was certified (--json gives the exact floats)."""
    sides = ", ".join(f"{s} in [{float(lo):.6g}, {float(hi):.6g}]" for s, (lo, hi) in zip(states, domain.tolist()))
    return f"{'the certified sub-box of X' if grown else 'X'}: {sides}"


def domain_json(states, domain) -> dict:
    """The domain as state -> [lo, hi], the exact floats (an unbounded side is written "inf" in --json)."""
    return {s: [float(lo), float(hi)] for s, (lo, hi) in zip(states, domain.tolist())}


def verdict_panel(report, title: str, domain: str | None = None) -> Panel:
    style = VERDICT_STYLE.get(report.verdict, "bold")
    body = f"[{style}]{report.verdict}[/]  ({report.method}, rho = {report.rho:g})\n{escape(report.reason)}"
    if domain is not None:
        body += f"\n{escape(domain)}"
    if report.counterexample is not None:
        body += f"\ncounterexample x = {report.counterexample}, lambda_max(Q(x)) = {report.counterexample_lambda:.6g}"
    return Panel(body, title=escape(title), expand=False)


def roa_table(roa: dict | None) -> Table | None:
    if not roa:
        return None
    t = Table(title="certified region of attraction", show_header=False)
    if is_global(roa):
        t.add_row("region", "[bold green]global[/]: all of R^n; from every start |x(t) - x*| <= sqrt(m+/m-) "
                  "exp(-rho t) |x(0) - x*| + offset")
    else:
        t.add_row("ball radius R around x*", f"{roa['ball_radius']:.4g}")
    ell = roa.get("ellipsoid")
    if ell and ell.get("semi_axes"):
        t.add_row("M-ellipsoid (x-x*)'M(x-x*) <= c", f"c = {ell['level']:.4g}, semi-axes {[round(a, 4) for a in ell['semi_axes']]}")
    if roa.get("input_bounds") is not None:
        _input_rows(t, roa)
    t.add_row("overshoot sqrt(m+/m-)", f"{roa['overshoot']:.4g}")
    if "equilibrium_offset" in roa:
        t.add_row("trajectories converge to an equilibrium within", f"{roa['equilibrium_offset']:.3g} of x* "
                  f"(|f(x*) + g u(x*)| <= {roa['equilibrium_residual']:.3g})")
    r_p = roa.get("equilibrium_radius_M")
    if r_p is not None and math.isfinite(r_p) and roa.get("equilibrium_residual", 0.0) > 1e-6:
        t.add_row("equilibrium ball (every parameter value)", f"d_M(x, x*) <= r_p = {r_p:.4g}")
    if roa.get("disturbance") is not None:
        _tube_rows(t, roa["disturbance"])
    t.add_row("rate rho", f"{roa['rate']:g}")
    return t


def is_global(roa: dict | None) -> bool:
    """Whether a certified region is all of R^n (a certificate on X = R^n: the ball is unbounded)."""
    return bool(roa) and math.isinf(roa.get("ball_radius", 0.0)) and roa["ball_radius"] > 0


def _tube_rows(t: Table, d: dict) -> None:
    """The certified tube under the file's disturbance bound (ccmcert.region.tube)."""
    t.add_row("disturbance |w| <= w", f"{d['bound']:.4g} (gain max |E w|_M = {d['gain']:.4g} w)")
    if d["fits"]:
        t.add_row("tube: trajectories end in", f"d_M(x, x*) <= {d['tube_radius_M']:.4g}, never leaving the region")
    else:
        t.add_row("tube", "[bold red]does not fit[/]: the disturbance may push trajectories out of the region")
    t.add_row("largest w the region tolerates", f"{d['w_max']:.4g}")


CHECK_STYLE = {"passed": "green", "failed": "bold red", "skipped": "dim"}


def _input_rows(t: Table, roa: dict) -> None:
    """The actuator limits the region holds under, and how much they cost."""
    U = ", ".join(f"[{lo:.4g}, {hi:.4g}]" for lo, hi in roa["input_bounds"])
    t.add_row("u(x) in U proven on the region", f"U = {U}")
    ell = roa.get("ellipsoid")
    if ell and ell.get("level_domain") is not None and ell["level"] < 0.999 * ell["level_domain"]:
        t.add_row("ellipsoid level limited by", f"the inputs (X alone allows c = {ell['level_domain']:.4g})")


def checks_table(res) -> Table:
    """verify's checks in order, each with what it found; the first that failed decided."""
    t = Table(title=f"checks (recorded verdict: {res.recorded_verdict})", title_justify="left")
    t.add_column("check")
    t.add_column("result")
    t.add_column("detail", overflow="fold")
    for c in res.checks:
        t.add_row(c.name, f"[{CHECK_STYLE[c.status]}]{c.status}[/]", escape(c.detail))
    return t


def against_text(checked) -> str:
    c = checked.check
    if checked.agrees:
        return (f"agrees: max |difference| {c.max_difference:.3g} on {c.points} points "
                f"(tolerance {c.tolerance:g} relative; {escape(c.evaluated_by)})")
    return "[bold red]DISAGREES[/]: " + escape("; ".join(checked.problems))




def grid_bound_table(name: str, kind: str, rep) -> Table:
    """grid-bound's c1, c2 and the grid behind them."""
    t = Table(title=escape(f"{name}: c1 and c2 over the domain (metric: {kind})"))
    t.add_column("quantity")
    t.add_column("value", justify="right")
    t.add_row("c2 (used: the smaller sound bound)", f"{rep.c2:.6g}")
    t.add_row("c2 by grid + Lipschitz (Prop. 1)", "n/a" if rep.c2_grid is None else f"{rep.c2_grid:.6g}")
    t.add_row("c2 by interval enclosure", f"{rep.c2_interval:.6g}")
    t.add_row("c1 = 2 rho sup lambda_max(M)", f"{rep.c1:.6g}  (rho = {rep.rho:g})")
    t.add_row("eta = -(c1 + c2)", f"{-(rep.c1 + rep.c2):.6g}")
    t.add_row("grid points per coordinate", str(rep.grid_shape))
    t.add_row("spacing", str([round(s, 6) for s in rep.spacing]))
    t.add_row("covering radius tau", "n/a" if rep.covering_radius is None else f"{rep.covering_radius:.6g}")
    t.add_row("Lipschitz constants L_k", str([round(v, 4) for v in rep.lipschitz]))
    t.add_row("L_h (Prop. 1)", "n/a" if rep.lipschitz_h is None else f"{rep.lipschitz_h:.6g}")
    if rep.grid_max is not None:
        t.add_row("max over grid", f"{rep.grid_max:.6g} at {[round(v, 4) for v in rep.grid_argmax]}")
    return t


def _fmt(v, spec=".3g"):
    return "-" if v is None else format(v, spec)


def _yes(v, bad_style="red"):
    return "-" if v is None else ("yes" if v else f"[{bad_style}]no[/]")


def simulation_table(res) -> Table:
    """One row per trajectory: its start, whether it converged and stayed, and the bound check."""
    t = Table(title=f"{res.system}: {len(res.trajectories)} trajectories over T = {res.t_final:.4g} s; "
                    f"starts: {res.sampled_from}", title_justify="left", box=box.SIMPLE_HEAD, pad_edge=False,
              show_edge=False)
    for col in ("#", "x0", "in X", "in R", "|x(T)-x*|", "rate", "stays", "bound"):
        t.add_column(col, justify="left" if col == "x0" else "right", no_wrap=col != "x0")
    if res.baseline:
        t.add_column(f"{res.compare}", justify="right", no_wrap=True)
    for i, tr in enumerate(res.trajectories):
        final = "[red]diverged[/]" if tr.diverged else _fmt(tr.final_distance, ".2e")
        bound = _yes(tr.bound_held, "bold red" if tr.started_in_region else "yellow")
        if tr.bound_ratio is not None:
            bound += f" {tr.bound_ratio:.2f}"
        if tr.metric_bound_held is False and tr.started_in_region:
            bound += " [bold red]M-norm broken[/]"
        row = [str(tr.index), ", ".join(f"{v:.3g}" for v in tr.x0), _yes(tr.started_in_domain, "yellow"),
               _yes(tr.started_in_region, "dim") if res.rate is not None else "-", final, _fmt(tr.decay_rate),
               _yes(tr.stayed_in_domain, "bold red" if tr.started_in_region else "yellow"), bound]
        if res.baseline:
            b = res.baseline[i]
            row.append("yes" if b.converged else "[yellow]diverged[/]" if b.diverged else "[yellow]no[/]")
        t.add_row(*row, style="bold red" if tr.violates_certificate else None)
    t.caption = ("in X / in R: the start lies in the domain / in the certified region; stays: the trajectory "
                 "never leaves X; rate: -slope of log|x-x*| over the tail; bound: the certified bound held at "
                 "every step, followed by max_t |x(t)-x*| / (sqrt(m+/m-) e^(-rho t) |x0-x*|)"
                 + (f"; {res.compare}: the baseline from the same start converged" if res.baseline else ""))
    t.caption_justify = "left"
    return t


def simulation_info(res, output, csv_path, rows, rel_tol: float) -> Table:
    """The integrator, the certified bound, the baseline and the files written."""
    info = Table(show_header=False, box=None)
    info.add_row("integrator", res.integrator)
    if res.rate is not None:
        info.add_row("certified bound", f"|x(t)-x*| <= {res.overshoot:.4g} exp(-{res.rate:g} t) |x(0)-x*| "
                     f"(tolerance {rel_tol:g} relative + integration error estimate)")
    if res.disturbance is not None:
        d = res.disturbance
        info.add_row("disturbance", f"|w| = {d['bound']:g} at every step, pushing |x - x*|_M up; certified tube "
                     f"|x(t)-x*|_M <= exp(-{res.rate:g} t) |x(0)-x*|_M + {d['tube_radius_M']:.4g}"
                     if d["fits"] else f"|w| = {d['bound']:g}: above w_max = {d['w_max']:.4g}, nothing is claimed")
    if res.baseline_gain is not None:
        info.add_row("LQR gain K", str([[round(v, 4) for v in r] for r in res.baseline_gain]))
    nn_conv = sum(tr.converged for tr in res.trajectories)
    info.add_row("neural closed loop", f"{nn_conv}/{len(res.trajectories)} converged (|x(T)-x*| <= 1% of |x0-x*|), "
                 f"max final |x-x*| = {max(tr.final_distance for tr in res.trajectories):.3g}")
    if res.baseline:
        div = [b.diverged_at for b in res.baseline if b.diverged]
        info.add_row(f"baseline {res.compare}", f"{sum(b.converged for b in res.baseline)}/{len(res.baseline)} "
                     f"converged, {len(div)} diverged" + (f" (the first at t = {min(div):.3g} s)" if div else ""))
    if output is not None:
        info.add_row("figure", str(output))
    if csv_path is not None:
        info.add_row("csv", f"{csv_path} ({rows} rows)")
    return info


def simulation(console: Console, res, output, csv_path, rows, rel_tol: float) -> None:
    """The simulation's tables, its warnings, and what it says of the certificate."""
    console.print(simulation_table(res))
    console.print(simulation_info(res, output, csv_path, rows, rel_tol))
    for w in res.warnings:
        console.print(f"[yellow]warning:[/] {w}", highlight=False)
    if res.violations:
        console.print(Panel(f"[bold red]CERTIFICATE VIOLATED[/]: {len(res.violations)} trajectory(ies) starting in "
                            f"the certified region break the certified claim: {[tr.index for tr in res.violations]}. "
                            "The certificate (or the tool) is wrong; please report it.", border_style="red",
                            expand=False))
    elif res.rate is not None:
        inside = sum(tr.started_in_region for tr in res.trajectories)
        if inside:
            console.print(f"[green]the certified bound held on all {inside} trajectories that start in the "
                          "certified region[/]")
        else:
            console.print("no trajectory starts in the certified region: nothing was checked against the certificate")
    else:
        console.print(f"[yellow]the certificate is {res.verdict}: it certifies no region, so no bound was checked[/]")


def linear_baseline(pre: dict | None, report, rounds: int) -> str:
    """What the linear part alone achieved on X, and so what the network added."""
    if not pre:
        return ""
    base = pre.get("baseline") or {}
    line = f"linear part: {pre['kind'].upper()} ({escape(pre['message'])})"
    if base.get("verdict") in (None, "none"):
        return line
    alone = f"{base['verdict']}" + (f", {100 * base['certified_fraction']:.1f}% of X" if base["verdict"] != "CERTIFIED" else
                                   f" in {base['seconds']:.2f} s, {base['leaves']} leaves")
    volume = _region_volume(report.roa) if report.certified else None
    if base["verdict"] == "CERTIFIED" and rounds == 0:
        added = "the network was not needed (its output is zero in the certificate)"
    elif base["verdict"] == "CERTIFIED" and volume is not None and base.get("region_volume") is not None:
        before = base["region_volume"]
        added = (f"the network enlarged the certified region from volume {before:.4g} to {volume:.4g} "
                 f"({volume / before:.3g}x)" if before > 0 and volume > before * (1 + 1e-9) else
                 f"the network did not enlarge its region (volume {before:.4g}): the certificate keeps the linear part")
    elif report.certified:
        added = "the network made it CERTIFIED"
    else:
        added = f"with the network: {report.verdict}"
    return f"{line}\nthe linear controller alone on X (rho = {base['rho']:g}): {alone}; {added}"


def _region_volume(roa: dict | None) -> float | None:
    return None if not roa else Region.of(roa).volume


def grow_steps(steps) -> str:
    """certificate.region grow: the verdict at each scale of X."""
    def one(st) -> str:
        notes = [f"{st['rounds']} rounds"] if st.get("rounds") else []
        notes += [st["why"]] if st.get("why") else []
        return f"{st['scale']:g}: {st['verdict']}" + (f" ({', '.join(notes)})" if notes else "")
    return f"grow (scale of X about x*: verdict): {', '.join(one(st) for st in steps)}"


def grown(scale: float, sub, domain) -> str:
    return (f"certificate.region grow: the claim is on x* + {scale:g} (X - x*) = {sub.tolist()}, "
            f"not on the file's X = {domain.tolist()}")


def tracking_panel(res, title: str) -> Panel:
    """`track`'s verdict, its reason and the tube."""
    style = "bold green" if res.certified else "bold red"
    body = f"[{style}]{res.verdict}[/]  (reference {escape(res.reference)} on [{res.t0:g}, {res.tf:g}], rho = {res.rho:g})"
    body += f"\n{escape(res.reason)}"
    return Panel(body, title=escape(title), expand=False)


def tracking_table(res) -> Table | None:
    """The tube's numbers: r0, the residual and its offset, the smallest margins and when."""
    if res.residual is None:
        return None
    t = Table(title="tube |x(t) - x_d(t)|_M <= exp(-rho s) r0 + (1 - exp(-rho s)) offset", title_justify="left")
    t.add_column("quantity")
    t.add_column("value", justify="right")
    t.add_column("where", overflow="fold")
    t.add_row("initial error r0 (M-norm)", _fmt(res.r0, ".4g"), "largest certified" if res.certified else "")
    t.add_row("residual sup |e|_M", _fmt(res.residual, ".3g"), f"{res.segments} time segments")
    if res.disturbance:
        t.add_row("disturbance sup |E w|_M", _fmt(res.disturbance, ".3g"), "")
    t.add_row("offset (residual + disturbance) / rho", _fmt(res.offset, ".3g"), "")
    for name, m in (("state margin (M-distance to X)", res.state_margin), ("input margin", res.input_margin)):
        if m is not None:
            colour = "green" if m.value >= 0 else "red"
            t.add_row(name, f"[{colour}]{m.value:.4g}[/]", escape(f"t = {m.t:.4g}, {m.what}"))
    return t


def roa_panel(res, title: str) -> Panel:
    """`roa`'s verdict: the invariant region's volume and share of X beside the ellipsoid's, its
    leaves and faces, and the convergence bound; or why there is none."""
    if res.region is None:
        return Panel(f"[bold red]NO REGION CERTIFIED[/]\n{escape(res.reason)}", title=escape(title), expand=False)
    r = res.region
    limits = " with u inside the limits, never saturating" if res.limited else ""
    gain = f"{res.gain:.3g}x the ellipsoid's" if res.ellipsoid_volume > 0 else "the certificate records no ellipsoid"
    body = (f"[bold green]REGION CERTIFIED[/]  (invariant union of leaves, {r.frame.name} frame, rho = {r.rho:g})\n"
            f"volume {r.volume:.6g} = {100 * r.share:.2f}% of X ({res.domain_volume:.6g}); ellipsoid "
            f"{res.ellipsoid_volume:.6g}: {gain}\n"
            f"their union (both are invariant): at least {res.union_volume:.6g} = "
            f"{100 * res.union_volume / res.domain_volume:.2f}% of X\n"
            f"{r.n_members} member leaves of {r.leaves.shape[0]}, {r.faces_checked} exposed faces with the flow "
            f"pointing in\nevery trajectory from it stays in it{limits}, and "
            f"|x(t) - x*(t)|_M <= exp(-{r.rho:g} t) * {r.length_bound:.4g}")
    return Panel(body, title=escape(title), expand=False)
