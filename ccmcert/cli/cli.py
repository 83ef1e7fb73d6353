"""The `ccmcert` command line. Each command parses options, calls one library function,
renders the returned dataclass with rich (or `--json`), and maps the verdict to the exit
code: 0 certified, 1 not certified, 2 bad input or unreadable file."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import re
import signal
import sys
import threading
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from ccmcert.artifact import artifact
from ccmcert.cli import render
from ccmcert.run import Run
from ccmcert.errors import CcmcertError

app = typer.Typer(
    add_completion=False, no_args_is_help=True, rich_markup_mode=None,
    help="Certified neural control: train a slope-restricted NN controller and a contraction metric for a "
         "control-affine system xdot = f(x) + g u, and certify that the closed loop contracts (so x* is "
         "exponentially stable). Exit codes: 0 certified, 1 not certified, 2 bad input or unreadable file.",
)
out = Console()
err = Console(stderr=True)
EXIT_OK, EXIT_NOT_CERTIFIED, EXIT_BAD_INPUT = 0, 1, 2
_state = {"debug": False}

@app.callback()
def _main(debug: bool = typer.Option(False, "--debug", help="Show tracebacks for errors."),
          threads: int = typer.Option(1, "--threads", help="Torch intra-op threads. The work is many small "
                                      "batched operations: on a busy machine several threads each can be tens "
                                      "of times slower than one, so one is the default.")) -> None:
    _state["debug"] = debug
    if threads < 1:
        err.print(f"error: --threads {threads}: must be at least 1")
        raise typer.Exit(EXIT_BAD_INPUT)
    import torch
    torch.set_num_threads(threads)


def _fail(exc: Exception) -> None:
    if _state["debug"]:
        raise exc
    err.print(f"error: {exc}", markup=False, highlight=False, soft_wrap=True)
    raise typer.Exit(EXIT_BAD_INPUT)


class RichProgress:
    """Adapter from the library's progress protocol to a rich progress bar. Where the console is
    not a terminal (a log file, CI), the bar is not drawn, so each training round is a line
    (`round_lines`; off for --json, whose stdout is for machines and whose stderr stays quiet)."""

    def __init__(self, console: Console, enabled: bool = True, round_lines: bool = True):
        self.console, self.enabled, self.round_lines = console, enabled, round_lines
        self._p: Progress | None = None
        self._task = None
        self._last_round = None
        self._description = "training"

    def start(self, total=None, description: str = "") -> None:
        self._description, self._last_round = description or "training", None
        if not self.enabled:
            return
        self._p = Progress(TextColumn("[bold]{task.description}"), BarColumn(), TextColumn("{task.percentage:>5.1f}%"),
                           TimeElapsedColumn(), TextColumn("{task.fields[info]}"), console=self.console, transient=True)
        self._p.start()
        self._task = self._p.add_task(description, total=total, info="")

    def update(self, completed=None, **fields) -> None:
        if self._p is None:
            return
        shown = {k: f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in fields.items()
                 if k in ("round", "loss", "sampled_max", "certified_fraction", "boxes", "depth", "pending",
                          "rows_ok", "rows_max")}
        self._p.update(self._task, completed=completed, info="  ".join(shown.values()))
        if self.round_lines and not self.console.is_terminal and fields.get("round", self._last_round) != self._last_round:
            self._last_round = fields["round"]
            rest = "  ".join(v for k, v in shown.items() if k != "round")
            took = f" ({fields['elapsed']:.1f} s)" if isinstance(fields.get("elapsed"), float) else ""
            self.console.print(f"{self._description} round {fields['round']}{took}: {rest}", soft_wrap=True, markup=False)

    def stop(self) -> None:
        if self._p is not None:
            self._p.stop()
            self._p = None


def _json_default(o):
    if hasattr(o, "tolist"):
        return o.tolist()
    if dataclasses.is_dataclass(o):
        return dataclasses.asdict(o)
    return str(o)


def _print_json(data) -> None:
    def clean(v):
        if isinstance(v, float) and not math.isfinite(v):
            return str(v)
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        return v
    sys.stdout.write(json.dumps(clean(json.loads(json.dumps(data, default=_json_default))), indent=2) + "\n")


def _load_spec(path: Path, method: Optional[str], rho: Optional[str]):
    """The system file, with --method and --rho written into its certificate section (the
    certificate embeds the text it certifies); --rho as typed, so that its decimal is read
    exactly like the file's own numbers (ccmcert.system.stated)."""
    from ccmcert.model.spec import METHODS, loads_system, read_system_text

    text = read_system_text(path)
    changes = {}
    if method is not None:
        if method not in METHODS:
            raise CcmcertError(f"--method {method!r}: allowed: {', '.join(METHODS)}")
        changes["method"] = method
    if rho is not None:
        try:
            ok = math.isfinite(float(rho)) and float(rho) > 0
        except ValueError:
            ok = False
        if not ok:
            raise CcmcertError(f"--rho {rho!r}: must be a positive number")
        changes["rho"] = rho.strip()
    if changes:  # written into the text before the one parse
        from ccmcert.system.stated import dump_yaml, load_yaml
        data = _yaml_mapping(text, path, load_yaml)
        data["certificate"] = {**(data.get("certificate") or {}), **changes}
        flags = " ".join(f"--{k} {v}" for k, v in changes.items())
        text = f"# {path}, with {flags} from the command line\n" + dump_yaml(data)
    return loads_system(text, str(path))


def _yaml_mapping(text: str, path: Path, load_yaml) -> dict:
    """The file's top-level mapping, for --method / --rho to be written into; a file that is not
    one is left to the parser, whose error names it."""
    from ccmcert.model.spec import loads_system

    try:
        data = load_yaml(text)
    except Exception:  # noqa: BLE001  (the parser below names the error)
        data = None
    if not isinstance(data, dict) or not isinstance(data.get("certificate") or {}, dict):
        loads_system(text, str(path))  # raises the named SpecError
        raise CcmcertError(f"{path}: --method and --rho need a certificate section that is a mapping")
    return data


def _mib(value: int) -> int:
    if value <= 0:
        raise CcmcertError(f"--max-memory {value}: must be a positive number of MiB")
    return int(value) << 20


WORKERS_HELP = ("Processes the verifier spreads its batches over, on this machine [default: the cores this process "
                "may use]; the results are the same on any number. --max-memory holds for all of them together.")
SCHEDULER_HELP = ("Address of a running Dask scheduler (tcp://HOST:8786) whose workers compute the verifier's "
                  "batches instead (docs/cluster.md; needs pip install 'ccmcert[cluster]').")


def _workers(count: Optional[int], scheduler: Optional[str]):
    """The run's workers: --workers (default: the usable cores) or --scheduler, with --threads each."""
    import torch

    from ccmcert.parallel.parallel import Workers, available_cores
    return Workers(available_cores() if count is None else count, scheduler, torch.get_num_threads(),
                   lambda text: err.print(f"note: {text}", markup=False, highlight=False, soft_wrap=True))


@contextlib.contextmanager
def _stop_on_signals():
    """Ctrl-C and SIGTERM set a flag (the library stops after its current step) instead of
    raising; the previous handlers come back afterwards."""
    stop = threading.Event()
    old = {s: signal.signal(s, lambda signum, frame: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield stop
    finally:
        for s, h in old.items():
            signal.signal(s, h)


@app.command()
def train(
    system: Path = typer.Argument(..., help="The system file (YAML), see docs/systems.md."),
    output: Optional[Path] = typer.Option(None, "-o", "--output", help="Certificate file to write [default: NAME.pt]."),
    method: Optional[str] = typer.Option(None, "--method", help="box (branch-and-bound region certificate, the default) "
                                         "or thm2 (the paper's Theorem 2, corrected). Overrides certificate.method."),
    rho: Optional[str] = typer.Option(None, "--rho", help="Contraction rate; overrides certificate.rho (its decimal "
                                      "read exactly, rounded up)."),
    seed: int = typer.Option(0, "--seed", help="Random seed (weights, samples)."),
    time_limit: Optional[float] = typer.Option(None, "--time-limit", help="Seconds for the run; training stops "
                                               "where the final verification's reserve begins (twice the longest "
                                               "verifier run so far, 10-50% of the limit) [default: train.time_limit]."),
    resume: bool = typer.Option(False, "--resume", help="Continue from the checkpoint OUTPUT.ckpt.pt."),
    max_memory: int = typer.Option(4096, "--max-memory", help="MiB the verifier may use; it works in batches that "
                                   "fit, or refuses up front."),
    workers: Optional[int] = typer.Option(None, "--workers", help=WORKERS_HELP),
    scheduler: Optional[str] = typer.Option(None, "--scheduler", help=SCHEDULER_HELP),
    as_json: bool = typer.Option(False, "--json", help="Print the result as JSON."),
) -> None:
    """Co-train controller and metric, verify, and write the certificate file.

    Progress shows round, loss and the certified fraction of X. Ctrl-C (or SIGTERM)
    stops after the current step, keeps any existing certificate file untouched, and
    leaves a resumable checkpoint (use --resume). Exits 0 only if CERTIFIED."""
    from ccmcert.train.pipeline import certify

    try:
        if time_limit is not None and not (math.isfinite(time_limit) and time_limit > 0):
            raise CcmcertError(f"--time-limit {time_limit}: must be a positive number of seconds")
        spec = _load_spec(system, method, rho)
        output = output or Path(re.sub(r"[^A-Za-z0-9_.-]", "_", spec.name).lstrip(".") + ".pt")
        spread = _workers(workers, scheduler)
        memory = _mib(max_memory)
    except CcmcertError as exc:
        _fail(exc)
    console = err if as_json else out
    with _stop_on_signals() as stop:
        try:
            run = Run(time_limit, memory, spread, RichProgress(console, round_lines=not as_json), stop.is_set, seed)
            done = certify(spec, run, output, resume=resume)
        except CcmcertError as exc:
            _fail(exc)
    if done.grown is not None:
        console.print(render.grow_steps(done.grown.steps))
    if done.interrupted:
        console.print(_interrupted_text(system, output, done.checkpoint, done.checkpoints_written, done.grown,
                                        done.result))
        raise typer.Exit(EXIT_NOT_CERTIFIED)
    _report_trained(done, as_json)
    raise typer.Exit(EXIT_OK if done.certified else EXIT_NOT_CERTIFIED)


def _report_trained(done, as_json: bool) -> None:
    """train's result (a ccmcert.train.pipeline.Certified), as JSON or for a person (the whole grown
    run's effort in the header)."""
    spec, trained, scale, grown, rec, final, output = (done.spec, done.claim, done.scale, done.grown, done.record,
                                                       done.verified, done.output)
    report, effort = final.report, _effort(done.result, grown, rec)
    if as_json:
        _print_json({"output": str(output), "verdict": report.verdict, "report": report.to_dict(),
                     "domain": render.domain_json(spec.states, trained.domain),
                     "checks": [dataclasses.asdict(c) for c in final.checks],
                     "c1": rec.c1, "c2": rec.c2, "eta": rec.eta, **effort,
                     "grow": None if grown is None else {"scale": scale, "steps": list(grown.steps)}})
        return
    header = (f"{spec.name}: grown in {effort['seconds']:.1f} s, {effort['rounds']} rounds over "
              f"{len(grown.steps)} scales") if grown is not None else \
        f"{spec.name}: trained in {effort['seconds']:.1f} s, {effort['rounds']} rounds"
    _print_trained(spec, effort, header, report, scale, trained, output, (rec.training or {}).get("rounds", 0))


def _effort(result, grown, rec) -> dict:
    """What the run spent and found: the whole grown run's time and rounds (not its last scale's),
    and the training figures of the certificate's own run (from its record where that scale was
    certified before a resume)."""
    training = rec.training or {}
    search = training.get("search") or None
    out = {"seconds": training.get("seconds", 0.0), "rounds": training.get("rounds", 0), "falsifier": rec.falsifier,
           "history": training.get("history", []), "prestabilization": training.get("prestabilization"),
           "training_report": None if search is None else dict(search)}
    if result is not None:
        out.update(seconds=result.seconds, rounds=result.rounds, falsifier=result.falsifier, history=result.history,
                   training_report=result.report.to_dict() if result.report is not None else None)
    if grown is not None:
        out.update(seconds=grown.seconds, rounds=grown.rounds)
    return out


def _interrupted_text(system: Path, output: Path, ckpt: Path, written: int, grown, result) -> str:
    """What an interrupted run left: the checkpoint, if one was written, and how to resume."""
    where = f"at scale {grown.at:g}" if grown is not None else f"after round {result.rounds}"
    if not written:
        return f"interrupted {where}, before a checkpoint was written: nothing to resume; {output} was not touched"
    return (f"interrupted {where}: checkpoint written to {ckpt}; {output} was not touched. "
            f"Resume with: ccmcert train {system} -o {output} --resume")


def _print_trained(spec, effort: dict, header: str, report, scale, trained, output: Path, rounds: int) -> None:
    """train's human-readable result: the verdict, the linear baseline (and whether the `rounds`
    of the certificate's own training made the difference), why training stopped where no constant
    metric can, the grown sub-box, the region, the file written."""
    out.print(render.verdict_panel(report, header, render.domain_text(spec.states, trained.domain,
                                                                      grown=scale is not None)))
    out.print(render.linear_baseline(effort["prestabilization"], report, rounds))
    tr = effort["training_report"]
    if tr is not None and "obstruction" in (tr.get("evidence") or {}):
        out.print(f"training: {escape(tr.get('reason', ''))}")
    if scale is not None:
        out.print(render.grown(scale, trained.domain, spec.domain))
    t = render.roa_table(report.roa)
    if t is not None:
        out.print(t)
    out.print(f"wrote {output}")


@app.command()
def verify(
    certificate: Path = typer.Argument(..., help="A certificate file written by `ccmcert train`."),
    search: bool = typer.Option(False, "--search", help="Search the domain again from scratch instead of "
                                "re-checking the stored leaf boxes."),
    falsify: int = typer.Option(0, "--falsify", help="Also sample N points and run gradient ascent on "
                                "lambda_max(Q(x)); a positive value is a counterexample (FALSIFIED)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the falsifier."),
    max_memory: int = typer.Option(4096, "--max-memory", help="MiB the verifier may use; it works in batches that "
                                   "fit, or refuses up front."),
    against: Optional[Path] = typer.Option(None, "--against", help="Also re-check an export written by `ccmcert "
                                           "export` (.casadi, .c or .onnx): its metadata must name this file's "
                                           "sha256 and its function must agree with the controller; exit 1 if not."),
    workers: Optional[int] = typer.Option(None, "--workers", help=WORKERS_HELP),
    scheduler: Optional[str] = typer.Option(None, "--scheduler", help=SCHEDULER_HELP),
    as_json: bool = typer.Option(False, "--json", help="Print the result as JSON."),
) -> None:
    """Re-check a certificate offline from its weights alone.

    Recomputes L, U, c1, c2, eta, the verdict and the region of attraction, never
    trusting the recorded numbers, and names every recorded field that disagrees.
    Exit 0 only if CERTIFIED: suitable as a CI gate."""
    from ccmcert.artifact.verify import Options, verify_certificate

    checked = None
    try:
        cert = artifact.load_certificate(certificate)
        run = Run(max_memory=_mib(max_memory), workers=_workers(workers, scheduler),
                  progress=RichProgress(err if as_json else out), seed=seed)
        res = verify_certificate(cert, Options(search=search, falsify_n=falsify), run)
        if against is not None:
            from ccmcert.export.export import check_against
            checked = check_against(cert, against)
    except CcmcertError as exc:
        _fail(exc)
    rep = res.report
    agrees = checked is None or checked.agrees
    if as_json:
        _print_json({"file": str(certificate), "system": cert.system.name,
                     "domain": render.domain_json(cert.system.states, cert.domain), **res.to_dict(),
                     "against": checked.to_dict() if checked is not None else None})
    else:
        out.print(render.verdict_panel(rep, f"{certificate} ({cert.system.name}), checked in {res.seconds:.2f} s",
                                       render.domain_text(cert.system.states, cert.domain,
                                                          grown=cert.record.domain_scale is not None)))
        out.print(render.checks_table(res))
        if checked is not None:
            out.print(escape(f"export {against}: ") + render.against_text(checked))
        rt = render.roa_table(rep.roa)
        if rt is not None:
            out.print(rt)
    raise typer.Exit(EXIT_OK if rep.certified and agrees else EXIT_NOT_CERTIFIED)


@app.command("export")
def export_cmd(
    certificate: Path = typer.Argument(..., help="A certificate file written by `ccmcert train`."),
    fmt: str = typer.Option(..., "--format", help="casadi (a CasADi Function, OUT.casadi + OUT.casadi.json), c "
                            "(C99 source OUT.c + header OUT.h, entry point ccmcert_controller) or onnx (OUT.onnx, "
                            "float64; needs the extra: pip install 'ccmcert[export]')."),
    output: Path = typer.Option(..., "-o", "--output", help="The file to write; its suffix must be the format's "
                                "(.casadi, .c, .onnx)."),
    force: bool = typer.Option(False, "--force", help="Export a certificate whose verdict is not CERTIFIED; the "
                               "export is marked certified: false."),
    tracking: bool = typer.Option(False, "--tracking", help="Export the tracking law u_d + u(x) - u(x_d) of the "
                                  "input (x, x_d, u_d), of length 2n + m (docs/tracking.md); refused where `track` "
                                  "would refuse the certificate (g(x), a state-dependent metric)."),
    as_json: bool = typer.Option(False, "--json", help="Print the result as JSON."),
) -> None:
    """Export the certified controller u(x) as a CasADi function, C code or an ONNX model.

    The export is checked before it is written: evaluated from the staged files, it must agree
    with the certificate's controller on the proof's leaf centres, x*, the corners of X and
    10,000 random points of X to 1e-12 (1 + |u|). Exit 0 written, 1 nothing written (the
    certificate is not CERTIFIED, or the check failed), 2 bad input."""
    from ccmcert.errors import ExportCheckError, NotCertifiedError
    from ccmcert.export.export import export_controller

    try:
        cert = artifact.load_certificate(certificate)
        res = export_controller(cert, fmt, output, force=force, tracking=tracking)
    except (NotCertifiedError, ExportCheckError) as exc:
        err.print(f"error: {exc}", markup=False, highlight=False, soft_wrap=True)
        if as_json:
            _print_json({"file": str(certificate), "format": fmt, "files": [], "error": str(exc)})
        raise typer.Exit(EXIT_NOT_CERTIFIED)
    except CcmcertError as exc:
        _fail(exc)
    if as_json:
        _print_json({"file": str(certificate), **res.to_dict()})
        raise typer.Exit(EXIT_OK)
    c = res.check
    t = Table(show_header=False, title=escape(f"{certificate} ({cert.system.name}): exported in {res.seconds:.2f} s"))
    t.add_row("format", res.format)
    t.add_row("files written", escape(", ".join(res.files)))
    t.add_row("max difference", f"{c.max_difference:.3g} (max relative {c.max_relative:.3g}, tolerance {c.tolerance:g})")
    t.add_row("points checked", f"{c.points} ({c.leaf_centres} leaf centres); {escape(c.evaluated_by)}")
    t.add_row("certified", "yes" if res.certified else f"[bold red]no[/] (verdict {res.verdict}, exported with --force)")
    out.print(t)
    raise typer.Exit(EXIT_OK)


@app.command("grid-bound")
def grid_bound_cmd(
    source: Path = typer.Argument(..., help="A system file (uses M = I) or a certificate file (uses its metric)."),
    resolution: int = typer.Option(201, "--resolution", help="Grid points (and cells) per coordinate that df/dx depends on."),
    rho: Optional[float] = typer.Option(None, "--rho", help="Rate for c1 [default: the file's certificate.rho]."),
    workers: Optional[int] = typer.Option(None, "--workers", help="Processes the grid's batches are spread over "
                                          "[default: the cores this process may use]; the same bounds on any number."),
    scheduler: Optional[str] = typer.Option(None, "--scheduler", help=SCHEDULER_HELP),
    as_json: bool = typer.Option(False, "--json", help="Print the result as JSON."),
) -> None:
    """c1 >= 2 rho sup lambda_max(M) and c2 >= sup lambda_max(Sym[M df/dx]) over the domain.

    Two sound bounds: gridding with Lipschitz constants (Proposition 1) and interval
    enclosure over cells; prints both, the grid, the covering radius and the constants."""
    from ccmcert.claims.gridbound import grid_bound
    from ccmcert.model.metric_identity import IdentityMetric
    from ccmcert.parallel.parallel import Backend

    try:
        if resolution < 2:
            raise CcmcertError(f"--resolution {resolution}: must be at least 2")
        if rho is not None and not (math.isfinite(rho) and rho > 0):
            raise CcmcertError(f"--rho {rho}: must be a positive number")
        if source.suffix == ".pt":
            cert = artifact.load_certificate(source)
            spec, metric, domain, r = cert.system, cert.metric, cert.domain, cert.rho
        else:
            spec = _load_spec(source, None, None)
            metric, domain, r = IdentityMetric(spec.n), spec.plant.domain, spec.certificate.rho
        r = rho if rho is not None else r
        with Backend(_workers(workers, scheduler)) as backend:
            rep = grid_bound(spec.plant, metric, r, domain, resolution, spread=backend.grid_spread(spec.plant, metric))
    except CcmcertError as exc:
        _fail(exc)
    if as_json:
        _print_json({"source": str(source), "metric": getattr(metric, "kind", "identity"), **rep.to_dict()})
        raise typer.Exit(EXIT_OK)
    out.print(render.grid_bound_table(spec.name, getattr(metric, 'kind', 'identity'), rep))
    raise typer.Exit(EXIT_OK)


@app.command()
def simulate(
    certificate: Path = typer.Argument(..., help="A certificate file written by `ccmcert train`."),
    x0: Optional[list[str]] = typer.Option(None, "--x0", metavar="A,B,...", help="An initial state, one number per "
                                           "state, comma-separated; repeatable."),
    n: Optional[int] = typer.Option(None, "--n", help="Initial states to sample [default: 20, or 0 when --x0 is given]."),
    source: str = typer.Option("roa", "--from", help="Sample from roa (the certified region: ellipsoid if any, else "
                               "ball; the domain if the file is not certified) or domain (the box X)."),
    t_final: Optional[float] = typer.Option(None, "--t-final", help="Simulated seconds [default: ln(100 "
                                            "sqrt(m+/m-)) / rho, the time by which the certified bound guarantees a "
                                            "100-fold decrease (10 / rho without a region), rounded up to two "
                                            "digits, within 1..200]."),
    dt: Optional[float] = typer.Option(None, "--dt", help="RK4 step [default: 0.1 / the largest |eigenvalue| of "
                                       "the closed loops linearized at x*, as 1, 2 or 5 x 10^k, at most 0.01]."),
    compare: str = typer.Option("none", "--compare", help="Baseline from the same starts: lqr (plain LQR at x*, "
                                "Q, R from controller.lqr or identity), open-loop (u = u*) or none."),
    output: Optional[Path] = typer.Option(None, "-o", "--output", help="Figure to write (.png, .svg or .pdf)."),
    csv_path: Optional[Path] = typer.Option(None, "--csv", help="Write the trajectories as CSV: traj, controller, "
                                            "t, x_1..x_n, u_1..u_m."),
    seed: int = typer.Option(0, "--seed", help="Seed of the sampled initial states."),
    disturbance: bool = typer.Option(False, "--disturbance", help="Add the system file's disturbance E w at its "
                                     "bound, pushing |x - x*|_M up as fast as it can, and check the certified tube."),
    parameters: str = typer.Option("nominal", "--parameters", help="nominal, or sampled: each start at its own "
                                   "value of the uncertain parameters (the box's corners first)."),
    reference: Optional[Path] = typer.Option(None, "--reference", help="Fly a reference (YAML or CSV, as `track` "
                                            "takes) with the tracking law u_d + pi(x) - pi(x_d): --n starts "
                                            "[default 50] in its certified tube, each checked against the tube's bound "
                                            "and the input limits at every step."),
    as_json: bool = typer.Option(False, "--json", help="Print the result as JSON."),
) -> None:
    """Simulate the certified closed loop and check the certified bound along each trajectory.

    Integrates xdot = f(x) + g u(x) (fixed-step RK4, error estimated by step doubling) and
    checks |x(t) - x*| <= sqrt(m+/m-) exp(-rho t) |x(0) - x*| at every step for starts in the
    certified region. Exit 1 if such a start breaks the bound (a wrong certificate), else 0."""
    from ccmcert.sim import figures
    from ccmcert.sim import simulate as sim

    try:
        if output is not None and output.suffix.lower() not in sim.FIGURE_SUFFIXES:
            raise CcmcertError(f"-o {output}: the figure format comes from the suffix; allowed: "
                               f"{', '.join(sim.FIGURE_SUFFIXES)}")
        cert = artifact.load_certificate(certificate)
        if reference is not None:
            _simulate_reference(cert, certificate, reference, 50 if n is None else n, seed, dt, output, as_json)
        points = [sim.parse_point(p, cert.system.n) for p in (x0 or [])]
        res = sim.simulate(cert, x0=points, n=n, source=source, t_final=t_final, compare=compare, seed=seed,
                           dt=dt, progress=RichProgress(err if as_json else out), disturbance=disturbance,
                           parameters=parameters)
        if output is not None:
            figures.plot(cert, res, output)
        rows = sim.write_csv(res, csv_path) if csv_path is not None else None
    except CcmcertError as exc:
        _fail(exc)
    except OSError as exc:
        _fail(CcmcertError(f"cannot write: {exc}"))
    code = EXIT_OK if res.ok else EXIT_NOT_CERTIFIED
    if as_json:
        _print_json({"file": str(certificate), "figure": None if output is None else str(output),
                     "csv": None if csv_path is None else str(csv_path), **res.to_dict()})
        raise typer.Exit(code)

    render.simulation(out, res, output, csv_path, rows, sim.REL_TOL)
    raise typer.Exit(code)


@app.command()
def track(
    certificate: Path = typer.Argument(..., help="A certificate file written by `ccmcert train`."),
    reference: Path = typer.Argument(..., help="A reference: YAML (x_d(t), u_d(t) as expressions of t) or CSV "
                                     "samples t, states, inputs (docs/tracking.md)."),
    r0: Optional[float] = typer.Option(None, "--r0", help="The initial M-distance |x(t0) - x_d(t0)|_M to certify "
                                       "[default: the largest the margins allow, which must be > 0]."),
    segments: int = typer.Option(512, "--segments", help="Time segments to start from; the residual's are halved "
                                 "where it is largest."),
    max_segments: int = typer.Option(1 << 15, "--max-segments", help="The most time segments to refine to."),
    max_memory: int = typer.Option(4096, "--max-memory", help="MiB the certificate's verification may use."),
    as_json: bool = typer.Option(False, "--json", help="Print the result as JSON."),
) -> None:
    """Certify that the certificate's controller tracks a reference.

    The tracking law u = u_d(t) + pi(x) - pi(x_d(t)) keeps |x(t) - x_d(t)|_M within
    exp(-rho s) r0 + (1 - exp(-rho s)) sup|e|_M / rho for every start within r0 of x_d(t0),
    where e is the reference's residual, as long as the tube stays in X and the inputs within
    their limits, which are checked. Verifies the certificate first. Needs a g that does not
    depend on the state and a constant metric. Exit 0 TRACKING CERTIFIED, 1 NOT CERTIFIED,
    2 bad input."""
    from ccmcert.track.tracking import TrackOptions, load_reference, track as track_reference

    try:
        if r0 is not None and not (math.isfinite(r0) and r0 >= 0):
            raise CcmcertError(f"--r0 {r0}: must be a finite number >= 0")
        if not 1 <= segments <= max_segments:
            raise CcmcertError(f"--segments {segments}, --max-segments {max_segments}: need 1 <= segments <= max")
        cert = artifact.load_certificate(certificate)
        ref = load_reference(reference, cert.system)
        run = Run(max_memory=_mib(max_memory), progress=RichProgress(err if as_json else out))
        res = track_reference(cert, ref, TrackOptions(r0=r0, segments=segments, max_segments=max_segments), run)
    except CcmcertError as exc:
        _fail(exc)
    code = EXIT_OK if res.certified else EXIT_NOT_CERTIFIED
    if as_json:
        _print_json({"file": str(certificate), "reference_file": str(reference), "system": cert.system.name,
                     **res.to_dict()})
        raise typer.Exit(code)
    out.print(render.tracking_panel(res, f"{reference} on {certificate} ({cert.system.name}), {res.seconds:.2f} s"))
    table = render.tracking_table(res)
    if table is not None:
        out.print(table)
    raise typer.Exit(code)


@app.command("roa")
def roa_cmd(
    certificate: Path = typer.Argument(..., help="A certificate file written by `ccmcert train`."),
    max_leaves: int = typer.Option(40_000, "--max-leaves", help="Leaves of the partition searched, per frame."),
    rounds: int = typer.Option(30, "--rounds", help="The most refinement rounds: each splits the frontier of the "
                               "last region (it ends earlier after 4 rounds running that grow it by under 0.5%)."),
    frame: str = typer.Option("auto", "--frame", help="The frame the leaves are boxes in: modal (the closed loop's "
                              "eigenvectors at x*), state (x itself) or auto (both, the larger region; the state frame "
                              "is left out for a plant with a kinematic row such as theta' = omega)."),
    time_limit: Optional[float] = typer.Option(None, "--time-limit", help="Seconds for the search (the best region "
                                               "found by then is checked and reported)."),
    figure: Optional[Path] = typer.Option(None, "--figure", help="Draw the region and the ellipsoid (PNG, PDF or SVG)."),
    as_json: bool = typer.Option(False, "--json", help="Print the result as JSON."),
) -> None:
    """Certify a region of attraction that is a union of boxes, not an ellipsoid.

    Searches X for boxes (in a linear frame) on which the certificate's loop contracts and the
    controller stays inside the input limits, keeps those joined to x*, and peels the ones
    through whose outer faces the flow may leave, until the union is forward invariant
    (docs/theory.md, section 12). Every trajectory from it stays in it without saturating and
    converges, at the certificate's rate, to the trajectory from x*. Verifies the certificate first. Exit 0 REGION
    CERTIFIED, 1 none found (or the certificate does not verify), 2 bad input."""
    from ccmcert.artifact.roa import roa
    from ccmcert.region.invariant import InvariantOptions

    frames = {"auto": ("modal", "state"), "modal": ("modal",), "state": ("state",)}
    try:
        if frame not in frames:
            raise CcmcertError(f"--frame {frame!r}: use modal, state or auto")
        if max_leaves < 1 or rounds < 0:
            raise CcmcertError(f"--max-leaves {max_leaves}, --rounds {rounds}: need at least 1 leaf and 0 rounds")
        if time_limit is not None and not (math.isfinite(time_limit) and time_limit > 0):
            raise CcmcertError(f"--time-limit {time_limit}: must be a positive number of seconds")
        cert = artifact.load_certificate(certificate)
        run = Run(progress=RichProgress(err if as_json else out, enabled=not as_json))
        res = roa(cert, InvariantOptions(max_leaves=max_leaves, rounds=rounds, time_limit=time_limit,
                                         frames=frames[frame]), run)
        if figure is not None:
            from ccmcert.sim.figures import plot_region
            plot_region(res, cert, figure)
    except CcmcertError as exc:
        _fail(exc)
    code = EXIT_OK if res.certified else EXIT_NOT_CERTIFIED
    if as_json:
        _print_json({"file": str(certificate), **res.to_dict()})
        raise typer.Exit(code)
    out.print(render.roa_panel(res, f"{certificate} ({cert.system.name}), {res.seconds:.1f} s"))
    raise typer.Exit(code)


def _simulate_reference(cert, certificate: Path, reference: Path, n: int, seed: int, dt: Optional[float],
                        output: Optional[Path], as_json: bool) -> None:
    """`simulate --reference`: the tube from `track`, rollouts from starts in it, the figure."""
    from ccmcert.sim import figures
    from ccmcert.sim.tracked import simulate_tracking
    from ccmcert.track.tracking import load_reference, track as track_reference

    ref = load_reference(reference, cert.system)
    tube = track_reference(cert, ref, run=Run(progress=RichProgress(err if as_json else out)))
    if not tube.certified:
        if as_json:
            _print_json({"file": str(certificate), "reference_file": str(reference), "tube": tube.to_dict(), "run": None})
        else:
            out.print(render.tracking_panel(tube, f"{reference}: no certified tube, nothing to check"))
        raise typer.Exit(EXIT_NOT_CERTIFIED)
    run = simulate_tracking(cert, ref, tube, n=n, seed=seed, dt=dt, progress=RichProgress(err if as_json else out))
    if output is not None:
        figures.plot_tracking(cert, run, tube, output)
    if as_json:
        _print_json({"file": str(certificate), "reference_file": str(reference), "figure": None if output is None
                     else str(output), "tube": tube.to_dict(), "run": run.to_dict()})
    else:
        out.print(render.tracking_panel(tube, f"{reference} on {certificate} ({cert.system.name})"))
        ok = "[green]every start stayed within the certified bound and the limits[/]" if run.ok else \
            f"[red]CERTIFICATE VIOLATED: bound broken by {len(run.broke_bound)}, limits by {len(run.broke_limits)}[/]"
        out.print(f"{n} starts in the tube, RK4 step {run.dt:.3g}: {ok}; largest |x - x_d|_M / r(t) = "
                  f"{run.worst_ratio:.4f}" + ("" if output is None else f"; figure {escape(str(output))}"))
    raise typer.Exit(EXIT_OK if run.ok else EXIT_NOT_CERTIFIED)


EXIT_ABORTED = 130  # click's exit for a KeyboardInterrupt inside a command (its Abort)


def main() -> None:
    """The command line; Ctrl-C (or SIGTERM, ccmcert.__main__) outside `train`'s stop flag ends it
    with "interrupted" and exit 1, wherever it lands."""
    from ccmcert._interrupt import exit_interrupted

    try:
        app()
    except KeyboardInterrupt:
        exit_interrupted("interrupted")
    except SystemExit as exc:
        if exc.code == EXIT_ABORTED:
            exit_interrupted("interrupted")
        raise


if __name__ == "__main__":
    main()
