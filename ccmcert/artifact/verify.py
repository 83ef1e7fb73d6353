"""`verify`: re-check a certificate from its weights, never trusting its numbers.

Verification is an ordered list of checks (in the manner of sigstore-python's verifier); the
first that does not pass decides the verdict, and every check says what it found:

0. consistency: the record's domain and rho are its embedded system file's (every later check
   uses them);
1. counterexample: a counterexample the file records is re-checked (a sound lower bound of
   lambda_max(Q(x)) > 0 at a point of X): FALSIFIED;
2. falsifier (with `falsify_n`): sampling and gradient ascent, confirmed the same way: FALSIFIED;
3. equilibrium: a sound bound r of |f(x*) + g u(x*)| must be negligible (ccmcert.system.equilibrium);
4. recorded numbers: Algorithm 1's bounds, L, U, c1, c2, eta recomputed, the domain and rho the
   embedded system's, within `tolerance`;
5. proof: the stored leaves re-checked (or a fresh search, or Theorem 2);
6. region: the region of attraction recomputed (with the equilibrium offset r gives) and compared.

`train` runs the same checks on the record it is about to write, so the verdict it prints and
writes is this module's.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch

from ccmcert.system import equilibrium
from ccmcert._version import __version__
from ccmcert.artifact.artifact import Certificate
from ccmcert.claims.falsify import confirmed_lower, falsify, parameters_named
from ccmcert.claims.globality import constant_metric_obstruction
from ccmcert.claims.required import obligations_for, region_search
from ccmcert.parallel.parallel import Backend, Workers
from ccmcert.region.region import disagreements, region_of_attraction
from ccmcert.claims.report import FALSIFIED, UNKNOWN, Obstruction, Report
from ccmcert.run import Run
from ccmcert.claims.search import recheck
from ccmcert.claims.theorem2 import record_grid_points, theorem2, theorem2_numbers

DTYPE = torch.float64
PASSED, FAILED, SKIPPED = "passed", "failed", "skipped"


@dataclass(frozen=True)
class Options:
    """How to verify: re-check the stored proof (default) or search afresh, falsifier samples.
    Where and how long it computes is the `Run`'s (ccmcert.run: memory cap, workers, progress,
    the falsifier's seed)."""

    search: bool = False
    falsify_n: int = 0
    tolerance: float = 1e-9
    max_boxes: int | None = None


@dataclass(frozen=True)
class Check:
    name: str
    status: str  # passed | failed | skipped
    detail: str


@dataclass(frozen=True)
class VerifyResult:
    report: Report
    recorded_verdict: str
    checks: tuple = ()
    disagreements: tuple = ()
    numbers: dict = field(default_factory=dict)
    falsifier: dict | None = None
    equilibrium_residual: float = 0.0
    seconds: float = 0.0

    def to_dict(self) -> dict:
        return {"verdict": self.report.verdict, "report": self.report.to_dict(),
                "recorded_verdict": self.recorded_verdict, "checks": [dataclasses.asdict(c) for c in self.checks],
                "disagreements": list(self.disagreements), "numbers": self.numbers, "falsifier": self.falsifier,
                "equilibrium_residual": self.equilibrium_residual, "seconds": self.seconds}


@dataclass
class _State:
    """What the checks have found so far (private to one verification)."""

    cert: Certificate
    options: Options
    run: Run
    loop: object
    residual: float = math.nan
    numbers: dict = field(default_factory=dict)
    disagreements: list = field(default_factory=list)
    falsifier: dict | None = None
    proof_report: Report | None = None
    roa: dict | None = None
    backend: Backend | None = None


# A check returns (status, detail, deciding report or None).
CheckFn = Callable[[_State], tuple]


def _close(a, b, tol: float) -> bool:
    try:
        a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    except (TypeError, ValueError):
        return False
    if a.shape != b.shape:
        return False
    both_inf = np.isinf(a) & np.isinf(b) & (np.sign(a) == np.sign(b))
    with np.errstate(invalid="ignore"):
        ok = both_inf | (np.abs(a - b) <= tol * (1.0 + np.abs(a)))
    return bool(ok.all())


def _falsified(st: _State, x: list, lam: float, low: float, source: str, p: list | None = None) -> Report:
    at, named = parameters_named(st.loop.plant, p)
    evidence = {"lambda_lower": low, **named}
    return Report(FALSIFIED, st.cert.method, st.cert.rho,
                  f"{source}: lambda_max(Q(x)) >= {low:.6g} > 0 (a sound lower bound; float value {lam:.6g}) at "
                  f"x = {x}{at}: the closed loop does not contract at rate {st.cert.rho} there",
                  counterexample=x, counterexample_lambda=lam, evidence=evidence)


def _recorded_parameters(st: _State) -> torch.Tensor | None:
    """The parameters a recorded counterexample names, (1, P), if they lie in the box; else None
    (the counterexample is then confirmed over the whole box, which is stricter)."""
    plant = st.loop.plant
    given = (st.cert.record.verdict.get("evidence") or {}).get("counterexample_parameters")
    if not plant.uncertain or not isinstance(given, dict):
        return None
    try:
        p = torch.tensor([[float(given[k]) for k in plant.parameters]], dtype=DTYPE)
    except (KeyError, TypeError, ValueError):
        return None
    inside = bool(((p >= plant.p_box[:, 0]) & (p <= plant.p_box[:, 1])).all())
    return p if inside else None


def _check_consistency(st: _State) -> tuple:
    """The record's domain and rate are the embedded system file's: everything after this uses them."""
    cert, spec = st.cert, st.cert.system
    if not np.array_equal(cert.domain.numpy(), spec.domain):
        st.disagreements.append("domain (differs from the embedded system file's domain)")
    if cert.method != spec.certificate.method:
        st.disagreements.append("method (differs from the embedded system file's certificate.method)")
    elif cert.rho != spec.certificate.rho:
        st.disagreements.append("rho (differs from the embedded system file's certificate.rho)")
    claimed = {k: [float(lo), float(hi)] for k, (lo, hi) in spec.uncertain.items()}
    if (cert.record.parameters or {}) != claimed:
        st.disagreements.append(f"parameters (the proof covers {cert.record.parameters}, the embedded system file "
                                f"claims {claimed or 'no uncertain parameter'})")
    if st.disagreements:
        return FAILED, f"disagree: {', '.join(st.disagreements)}", _altered(st)
    s = cert.record.domain_scale
    if s is not None:
        return PASSED, (f"the domain is x* + {s:g} (X - x*) of the embedded system file's X (certificate.region: "
                        "grow), the method and rho are the file's"), None
    return PASSED, "the domain, method and rho are the embedded system file's", None


def _check_counterexample(st: _State) -> tuple:
    x = st.cert.record.verdict.get("counterexample")
    if x is None:
        return SKIPPED, "the file records no counterexample", None
    try:
        xt = torch.tensor([x], dtype=DTYPE)
    except (TypeError, ValueError):
        st.disagreements.append("verdict.counterexample (not a point)")
        return FAILED, "the recorded counterexample is not a point", None
    dom = st.cert.domain
    if xt.shape != (1, dom.shape[0]) or not bool(((xt >= dom[:, 0]) & (xt <= dom[:, 1])).all()):
        st.disagreements.append("verdict.counterexample (not a point of X)")
        return FAILED, f"the recorded counterexample {x} is not a point of X", None
    p = _recorded_parameters(st)
    low = float(confirmed_lower(st.loop, xt, p)[0])
    if low > 0:
        lam = float(st.loop.lambda_max(xt, p)[0])
        return FAILED, f"confirmed: lambda_max(Q(x)) >= {low:.4g}", _falsified(
            st, x, lam, low, "the counterexample", None if p is None else p[0].tolist())
    st.disagreements.append("verdict.counterexample (not confirmed)")
    return PASSED, f"the recorded counterexample is not confirmed (lower bound {low:.4g})", None


def _check_falsifier(st: _State) -> tuple:
    o = st.options
    if o.falsify_n <= 0:
        return SKIPPED, "no falsifier samples asked for (--falsify N)", None
    fals = falsify(st.loop, st.cert.domain, st.loop.plant.x_star, o.falsify_n, seed=st.run.seed)
    st.falsifier = fals
    if fals["counterexample"]:
        return (FAILED, f"{fals['samples']} samples: counterexample confirmed",
                _falsified(st, fals["worst_x"], fals["worst_lambda"], fals["lambda_lower"], "the falsifier",
                           fals.get("worst_p")))
    return PASSED, (f"{fals['samples']} samples, worst lambda_max(Q) = {fals['worst_lambda']:.4g} at "
                    f"{[round(v, 4) for v in fals['worst_x']]}"), None


def _check_equilibrium(st: _State) -> tuple:
    st.residual = st.loop.residual()  # over the parameter box: the region allows for its offset
    r = st.loop.nominal_residual() if st.loop.plant.uncertain else st.residual
    if equilibrium.negligible(r):
        if st.loop.plant.uncertain:
            return PASSED, (f"|f(x*) + g u(x*)| <= {r:.3g} at the nominal parameters, <= {st.residual:.3g} "
                            "over the parameter box"), None
        return PASSED, f"|f(x*) + g u(x*)| <= {r:.3g}", None
    scale = float(st.loop.plant.f(st.loop.plant.x_star[None]).abs().max())
    why = equilibrium.not_an_equilibrium(r, scale, "|f(x*) + g u(x*)| for the certificate's controller")
    return FAILED, why, Report(UNKNOWN, st.cert.method, st.cert.rho,
                               f"the controller does not hold the equilibrium: {why}; contraction gives at best "
                               "convergence to another equilibrium near x*, not to x* (train with "
                               "controller.anchor: true, which holds x* exactly)")


def _check_numbers(st: _State) -> tuple:
    cert, rec, spec = st.cert, st.cert.record, st.cert.system
    recorded = {"L": rec.L, "U": rec.U, "du_L": rec.du_L, "du_U": rec.du_U, "c1": rec.c1, "c2": rec.c2, "eta": rec.eta}
    tol = st.options.tolerance
    nums = theorem2_numbers(st.loop, cert.domain, max_points=record_grid_points(cert.method, spec.n))
    st.numbers = {"c1": nums["c1"], "c2": nums["c2"], "eta": -(nums["c1"] + nums["c2"]),
                  "L": nums["L"].tolist(), "U": nums["U"].tolist(), "du_L": nums["du_L"].tolist(),
                  "du_U": nums["du_U"].tolist(), "_theorem2": nums}
    for key, value in recorded.items():
        if value is not None and not _close(st.numbers[key], value.tolist() if torch.is_tensor(value) else value, tol):
            st.disagreements.append(key)
    if st.disagreements:
        return FAILED, f"disagree: {', '.join(st.disagreements)}", _altered(st)
    return PASSED, f"c1 = {nums['c1']:.4g}, c2 = {nums['c2']:.4g} and the bounds agree", None


def _altered(st: _State) -> Report:
    return Report(UNKNOWN, st.cert.method, st.cert.rho,
                  f"recorded fields disagree with the recomputation: {', '.join(st.disagreements)}; the file was "
                  "altered or made by another build, so it is not certified as it stands")


def _stored_proof(st: _State) -> Report:
    cert, rec = st.cert, st.cert.record
    if rec.proof is None:
        made = (rec.training or {}).get("search") or {}
        last = f" (training's last search: {made.get('verdict')}: {made.get('reason')})" if made.get("reason") else ""
        return Report(UNKNOWN, "box", cert.rho, f"the file holds no proof (no certified partition of X){last}; "
                      "`ccmcert verify --search` searches for one")
    try:
        proof = rec.proof_forest()
    except ValueError as exc:
        return Report(UNKNOWN, "box", cert.rho, f"field proof is malformed: {exc}")
    o = st.options
    obs = obligations_for(cert.system, st.loop, cert.delta)
    report = recheck(obs, cert.domain, proof, cert.rho, tolerance=o.tolerance, progress=st.run.progress,
                     evaluator=st.backend.evaluator(obs, cert.domain.shape[0], proof.n_nodes, st.run.max_memory))
    ev = report.evidence or {}
    made_by = str(rec.versions.get("ccmcert", "?"))
    if not report.certified and ev.get("failed_leaves") == 0 and ev.get("max_margin_disagreement", 0) > 0 \
            and made_by != __version__:
        report = dataclasses.replace(report, reason=report.reason + (
            f" (the file was written by ccmcert {made_by}, this is ccmcert {__version__}, whose bounds differ; every "
            "stored leaf still passes: `ccmcert verify --search` certifies afresh, or train again)"))
    return report


def _check_proof(st: _State) -> tuple:
    cert, o = st.cert, st.options
    if cert.method == "thm2":
        report = theorem2(st.loop, cert.domain, numbers=st.numbers["_theorem2"])
    elif o.search:
        spec = cert.system
        max_boxes = o.max_boxes or spec.certificate.max_boxes
        report = region_search(st.loop, cert.domain, cert.delta, max_boxes, spec.certificate.max_depth,
                               progress=st.run.progress, max_memory=st.run.max_memory, backend=st.backend)
    else:
        report = _stored_proof(st)
    st.proof_report = report
    return (PASSED if report.certified else FAILED), report.reason, (None if report.certified else report)


def _check_region(st: _State) -> tuple:
    cert = st.cert
    roa = region_of_attraction(st.loop, cert.domain, st.loop.plant.x_star, st.residual)
    st.roa = roa
    if roa is None:
        return FAILED, "no region fits", Report(
            UNKNOWN, cert.method, cert.rho, "Q < 0 holds on X, but no region of attraction fits in X: the "
            f"closed loop's equilibrium may lie up to {equilibrium.offset_bound(st.residual, 1.0, 1.0, cert.rho):.3g} "
            "(times the metric's overshoot) from x*, beyond the distance to X's boundary")
    bad = disagreements(roa, cert.record.roa, cert.rho)
    if bad:
        st.disagreements.append(f"roa ({', '.join(bad)})")
        return FAILED, f"the recorded region disagrees: {', '.join(bad)}", _altered(st)
    ell = roa.get("ellipsoid")
    shown = f"ball radius {roa['ball_radius']:.4g}" + (f", ellipsoid level {ell['level']:.4g}" if ell else "")
    if roa.get("input_bounds") is not None:
        shown += " (u in U proven on it)"
    return PASSED, f"{shown}, offset {roa['equilibrium_offset']:.3g}", None


CHECKS: tuple[tuple[str, CheckFn], ...] = (
    ("consistency", _check_consistency),
    ("counterexample", _check_counterexample),
    ("falsifier", _check_falsifier),
    ("equilibrium", _check_equilibrium),
    ("recorded numbers", _check_numbers),
    ("proof", _check_proof),
    ("region of attraction", _check_region),
)


def _claim_scope(cert: Certificate) -> str:
    """For a grown certificate, which box the claim is on (the reason then speaks of that X)."""
    s = cert.record.domain_scale
    return "" if s is None else f"on the sub-box x* + {s:g} (X - x*) = {cert.domain.tolist()} of the file's X: "


def _with_obstruction(st: _State, report: Report) -> Report:
    """On an unbounded domain, a verdict other than CERTIFIED says so where no constant metric and
    no controller of the class can contract on X (ccmcert.claims.globality)."""
    if bool(torch.isfinite(st.cert.domain).all()) or report.obstruction is not None:
        return report
    why = constant_metric_obstruction(st.loop)
    if why is None:
        return report
    return dataclasses.replace(report, reason=f"{report.reason}. Moreover {why}", obstruction=Obstruction(why),
                               evidence={**(report.evidence or {}), "obstruction": why})


def verify_certificate(cert: Certificate, options: Options | None = None, run: Run | None = None) -> VerifyResult:
    """Run the checks in order; the first that does not pass decides (module docstring)."""
    options, run = options or Options(), run or Run()
    t0 = time.time()
    st = _State(cert, options, run, cert.loop())
    checks, decided = [], None
    with Backend(run.workers or Workers()) as st.backend:
        for name, fn in CHECKS:
            if decided is not None:
                checks.append(Check(name, SKIPPED, "not reached: an earlier check decided"))
                continue
            status, detail, decided = fn(st)
            checks.append(Check(name, status, detail))
    if decided is None:
        decided = dataclasses.replace(st.proof_report, roa=st.roa, reason=_claim_scope(cert) + st.proof_report.reason)
    elif not decided.certified:
        decided = _with_obstruction(st, decided)
    numbers = {k: v for k, v in st.numbers.items() if not k.startswith("_")}
    return VerifyResult(decided, cert.record.verdict_name, tuple(checks),
                        tuple(st.disagreements), numbers, st.falsifier, st.residual, time.time() - t0)
