"""`export`: write the certified controller u(x) as a CasADi Function, C source or an ONNX
model, checked before it is written; `check_against`: re-check an existing export.

Every export is staged in a temporary folder, evaluated from those very files (CasADi: loaded
back; C: compiled and run; ONNX: onnxruntime), compared with the certificate's controller
(`Controller.forward`) on the proof's leaf centres, x*, the corners of X and seeded random
points of X, and only then moved into place. The formats themselves are one module each,
listed in export_formats.py (docs/export.md).
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import itertools
import os
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from ccmcert._version import __version__
from ccmcert.artifact.artifact import Certificate
from ccmcert.claims.falsify import sample_domain
from ccmcert.arith.interval import inside_point
from ccmcert.claims.proof import leaves
from ccmcert.claims.report import CERTIFIED
from ccmcert.claims.search import MAX_NODES
from ccmcert.export.codegen import EXPORT_FORMAT, Weights, controller_weights
from ccmcert.export.export_formats import FORMATS
from ccmcert.track.tracking import why_not_applicable
from ccmcert.errors import ArtifactError, ConfigError, ExportCheckError, ExportError, NotCertifiedError, shown

DTYPE = torch.float64
EXPORT_VERSION = 1
TOLERANCE = 1e-12         # |exported - certified| <= TOLERANCE (1 + |certified|), per component
RANDOM_POINTS = 10_000
MAX_CORNER_DIM = 12       # the 2^n corners of X are checked up to this many states
FAR_CORNER = 1e6          # where an unbounded side's corners are taken, from x* (the falsifier's clip)
CHUNK = 1 << 16
# Metadata fields that must equal what a fresh export of the same certificate file would hold.
CHECKED_FIELDS = ("format", "version", "export_format", "certified", "verdict", "certificate_sha256", "system",
                  "states", "inputs", "rho", "domain", "input_bounds")
TRACKING_FIELDS = ("tracking", "input")  # checked too in an export of the tracking law


# ------------------------------------------------------------------ results


@dataclass(frozen=True)
class Comparison:
    """The exported function against the certificate's controller on `points` points of X."""

    points: int
    leaf_centres: int
    max_difference: float     # max |exported - certified| over points and components
    max_relative: float       # max |exported - certified| / (1 + |certified|)
    worst_x: list
    tolerance: float
    evaluated_by: str

    @property
    def agrees(self) -> bool:
        return bool(np.isfinite(self.max_relative) and self.max_relative <= self.tolerance)

    def to_dict(self) -> dict:
        return {**asdict(self), "agrees": self.agrees}


@dataclass(frozen=True)
class ExportResult:
    format: str
    files: list
    certified: bool
    verdict: str
    certificate_sha256: str
    check: Comparison
    seconds: float
    metadata: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"format": self.format, "files": self.files, "certified": self.certified, "verdict": self.verdict,
                "certificate_sha256": self.certificate_sha256, "check": self.check.to_dict(),
                "seconds": self.seconds, "metadata": self.metadata}


@dataclass(frozen=True)
class CheckResult:
    """`check_against`: does an existing export still compute the certificate's controller?"""

    path: str
    format: str
    agrees: bool
    problems: list
    check: Comparison
    metadata: dict
    seconds: float

    def to_dict(self) -> dict:
        return {"path": self.path, "format": self.format, "agrees": self.agrees, "problems": self.problems,
                "check": self.check.to_dict(), "metadata": self.metadata, "seconds": self.seconds}


# ------------------------------------------------------------------ the check


def leaf_centres(cert: Certificate) -> np.ndarray:
    """The centres of the proof's leaf boxes, (L, n) float64 (a finite point of an unbounded
    leaf, interval.inside_point); (0, n) when the file holds no proof."""
    n = cert.system.n
    try:
        proof = cert.record.proof_forest()
        if proof is None:
            return np.zeros((0, n))
        levels = [boxes for _, boxes in leaves(proof, cert.domain, MAX_NODES)]
    except ValueError as exc:
        raise ArtifactError(cert.path, f"field proof is malformed: {exc}") from None
    boxes = torch.cat(levels) if levels else torch.zeros(0, n, 2, dtype=DTYPE)
    return inside_point(boxes[..., 0], boxes[..., 1]).numpy()  # finite, on half-lines too


def check_points(cert: Certificate, n_random: int = RANDOM_POINTS, seed: int = 0) -> tuple[np.ndarray, int]:
    """The points of X the export is checked on: the leaf centres, x*, the corners of X (up to
    MAX_CORNER_DIM states; an unbounded side's corner at x* +- FAR_CORNER) and `n_random` seeded
    points of the falsifier's sampler (uniform in a bounded X, far out along unbounded sides); and
    the number of leaf centres. Every point is finite."""
    dom, xs = cert.domain, cert.x_star
    centres = leaf_centres(cert)
    lo = torch.where(torch.isfinite(dom[:, 0]), dom[:, 0], xs - FAR_CORNER)
    hi = torch.where(torch.isfinite(dom[:, 1]), dom[:, 1], xs + FAR_CORNER)
    corners = np.array(list(itertools.product(*torch.stack([lo, hi], 1).tolist())), dtype=np.float64) \
        if dom.shape[0] <= MAX_CORNER_DIM else np.zeros((0, dom.shape[0]))
    rnd = sample_domain(dom, xs, int(n_random), torch.Generator().manual_seed(int(seed))).numpy()
    return np.concatenate([centres, xs.numpy()[None], corners, rnd]), centres.shape[0]


def tracking_points(cert: Certificate, X: np.ndarray, seed: int = 0) -> np.ndarray:
    """Inputs (x, x_d, u_d) of the tracking law to check it on: x the check points, x_d the
    same points in another order, u_d the controller at a third order of them."""
    rng = np.random.default_rng(seed + 1)
    Xd = X[rng.permutation(X.shape[0])]
    Ud = certified_u(cert.controller, X[rng.permutation(X.shape[0])])
    return np.concatenate([X, Xd, Ud], 1)


def tracking_u(ctrl, Z: np.ndarray) -> np.ndarray:
    """The tracking law u_d + u(x) - u(x_d) at the points Z = (x, x_d, u_d)."""
    n = ctrl.n
    return Z[:, 2 * n:] + (certified_u(ctrl, Z[:, :n]) - certified_u(ctrl, Z[:, n:2 * n]))


def _checked_points(cert: Certificate, tracking: bool, n_random: int, seed: int) -> tuple[np.ndarray, np.ndarray, int]:
    """The points an export is checked on, the certified values there, and the leaf count."""
    X, leaves = check_points(cert, n_random, seed)
    if not tracking:
        return X, certified_u(cert.controller, X), leaves
    Z = tracking_points(cert, X, seed)
    return Z, tracking_u(cert.controller, Z), leaves


def certified_u(ctrl, X: np.ndarray) -> np.ndarray:
    """The certificate's controller itself (Controller.forward) at the points X."""
    with torch.no_grad():
        return torch.cat([ctrl(torch.from_numpy(X[i:i + CHUNK])) for i in range(0, X.shape[0], CHUNK)]).numpy()


def compare(got: np.ndarray, want: np.ndarray, X: np.ndarray, leaves: int, how: str,
            tolerance: float = TOLERANCE) -> Comparison:
    """|got - want| <= tolerance (1 + |want|) componentwise; a NaN or infinity counts as infinitely far."""
    if got.shape != want.shape:
        return Comparison(X.shape[0], leaves, float("inf"), float("inf"), [], tolerance, how)
    with np.errstate(invalid="ignore", over="ignore"):
        diff = np.abs(got - want)
    diff = np.where(np.isfinite(diff), diff, np.inf)
    rel = diff / (1.0 + np.abs(want))
    worst = np.unravel_index(int(np.argmax(rel)), rel.shape)[0] if rel.size else 0
    return Comparison(X.shape[0], leaves, float(diff.max(initial=0.0)), float(rel.max(initial=0.0)),
                      X[worst].tolist() if rel.size else [], tolerance, how)


def _not_evaluated(X: np.ndarray, leaves: int, why: str) -> Comparison:
    return Comparison(X.shape[0], leaves, float("inf"), float("inf"), [], TOLERANCE, f"not evaluated: {why}")


def disagreement(check: Comparison) -> str:
    if not check.worst_x:
        return f"the exported function could not be compared with the certificate's controller ({check.evaluated_by})"
    return (f"the exported function disagrees with the certificate's controller: max |difference| = "
            f"{check.max_difference:.3g} ({check.max_relative:.3g} relative, tolerance {check.tolerance:g}) "
            f"at x = {check.worst_x}")


# ------------------------------------------------------------------ metadata


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    try:
        with open(path, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    except OSError as exc:
        raise ArtifactError(str(path), f"cannot read it to hash it: {exc.strerror or exc}") from None
    return h.hexdigest()


def export_metadata(cert: Certificate, fmt: str, tracking: bool = False) -> dict:
    """What every export embeds (docs/export.md, Metadata)."""
    layout = {"tracking": True, "input": ["x", "x_d", "u_d"]} if tracking else {}  # the input: x, x_d, u_d in turn
    return {**layout, "format": EXPORT_FORMAT, "version": EXPORT_VERSION, "export_format": fmt,
            "certified": cert.verdict == CERTIFIED, "verdict": cert.verdict,
            "certificate_file": Path(cert.path).name, "certificate_sha256": sha256_file(cert.path),
            "system": cert.system.name, "states": list(cert.system.states), "inputs": list(cert.system.inputs),
            "rho": cert.rho, "domain": cert.domain.tolist(),
            "input_bounds": None if cert.input_bounds is None else cert.input_bounds.tolist(),
            "ccmcert_version": __version__}


def metadata_problems(meta: dict, expected: dict, cert_path: str) -> list:
    problems = []
    for key in CHECKED_FIELDS + (TRACKING_FIELDS if expected.get("tracking") else ()):
        if key not in meta:
            problems.append(f"the metadata has no {key!r} field")
        elif key == "certificate_sha256" and meta[key] != expected[key]:
            problems.append(f"the metadata's certificate_sha256 {shown(meta[key])} is not the sha256 of {cert_path} "
                            f"({expected[key]}): the export was made from another file, or altered")
        elif meta[key] != expected[key]:
            problems.append(f"the metadata's {key} = {shown(meta[key])}, but the certificate gives {shown(expected[key])}")
    return problems


# ------------------------------------------------------------------ the two operations


def output_paths(fmt: str, output: str | Path) -> Path:
    """Validate the format and the output file name (its suffix must be the format's)."""
    if fmt not in FORMATS:
        raise ConfigError(f"format {shown(fmt)}: allowed: {', '.join(FORMATS)}")
    output, suffix = Path(output), FORMATS[fmt].suffix
    if output.suffix.lower() != suffix:
        raise ConfigError(f"{output}: the {fmt} format is written to a file ending in {suffix}, "
                          f"e.g. {output.with_suffix(suffix)}")
    why = FORMATS[fmt].check_name(output)
    if why is not None:
        raise ConfigError(f"{output}: {why}")
    if output.is_dir():
        raise ConfigError(f"{output}: is a directory")
    return output


def format_of(path: str | Path) -> tuple[str, Path]:
    """The format of an existing export from its file name, and its main file (.casadi, .c, .onnx)."""
    path = Path(path)
    for fmt in FORMATS.values():
        main = fmt.main_file(path)
        if main is not None:
            return fmt.name, main
    raise ExportError(str(path), "cannot tell the export's format from its name: expected a file ending in "
                      f"{', '.join(f.suffix for f in FORMATS.values())} (or a file that belongs to one)")


def _write_atomic(path: Path, data: bytes) -> None:
    """A temporary file in the same folder, fsync, rename: the target is the old file or the new one."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def _stage_and_check(cert: Certificate, fmt: str, files: dict, w: Weights, n_random: int, seed: int) -> Comparison:
    """Write the files into a temporary folder under their own names and evaluate them from there."""
    X, want, leaves = _checked_points(cert, w.tracking, n_random, seed)
    with tempfile.TemporaryDirectory(prefix="ccmcert-export-") as tmp:
        for p, data in files.items():
            (Path(tmp) / p.name).write_bytes(data)
        main = Path(tmp) / next(iter(files)).name
        got, how = FORMATS[fmt].evaluate(main, X, w.n_in, w.m, fallback=w)
    return compare(got, want, X, leaves, how)


def export_controller(cert: Certificate, fmt: str, output: str | Path, *, force: bool = False,
                      n_random: int = RANDOM_POINTS, seed: int = 0, tracking: bool = False) -> ExportResult:
    """Export the certificate's controller u(x) as `fmt` (casadi, c, onnx) to `output`; with
    `tracking`, the tracking law u(x, x_d, u_d) = u_d + u(x) - u(x_d) of the input (x, x_d, u_d).

    Refuses (NotCertifiedError) a certificate whose recorded verdict is not CERTIFIED unless
    `force`, which marks the export `certified: false`, and the tracking law of a certificate it
    does not apply to (ccmcert.track.tracking.why_not_applicable). Writes nothing unless the
    staged files agree with the controller to TOLERANCE (else ExportCheckError)."""
    t0 = time.perf_counter()
    output = output_paths(fmt, output)
    if cert.verdict != CERTIFIED and not force:
        raise NotCertifiedError(f"{cert.path}: the recorded verdict is {cert.verdict}, not CERTIFIED; refusing to "
                                "export its controller (force=True, --force on the command line, exports it marked "
                                "certified: false)")
    why = why_not_applicable(cert) if tracking else None
    if why is not None:
        raise NotCertifiedError(f"{cert.path}: no tracking law is certified for it: {why}")
    FORMATS[fmt].available()
    meta = export_metadata(cert, fmt, tracking)
    w = dataclasses.replace(controller_weights(cert.controller), tracking=tracking)
    files = FORMATS[fmt].build(w, meta, output)
    check = _stage_and_check(cert, fmt, files, w, n_random, seed)
    if not check.agrees:
        raise ExportCheckError(str(output), f"{disagreement(check)}; nothing was written")
    for p, data in files.items():
        try:
            _write_atomic(p, data)
        except OSError as exc:
            raise ExportError(str(p), f"cannot write: {exc.strerror or exc}") from None
    return ExportResult(fmt, [str(p) for p in files], meta["certified"], cert.verdict, meta["certificate_sha256"],
                        check, time.perf_counter() - t0, meta)


def check_against(cert: Certificate, export_path: str | Path, n_random: int = RANDOM_POINTS,
                  seed: int = 0) -> CheckResult:
    """Re-check an existing export: its metadata must be what an export of this very
    certificate file holds (sha256 included), and its function must agree with the controller
    on the same points as at export time. Unreadable files raise ExportError."""
    t0 = time.perf_counter()
    fmt, path = format_of(export_path)
    if not path.is_file():
        raise ExportError(str(path), "no such file")
    meta, problems = FORMATS[fmt].read_metadata(path)
    tracking = meta.get("tracking") is True
    problems += metadata_problems(meta, export_metadata(cert, fmt, tracking), cert.path)
    X, want, leaves = _checked_points(cert, tracking, n_random, seed)
    try:
        got, how = FORMATS[fmt].evaluate(path, X, X.shape[1], cert.system.m)
        check = compare(got, want, X, leaves, how)
    except ExportCheckError as exc:
        check = _not_evaluated(X, leaves, str(exc))
    if not check.agrees:
        problems.append(disagreement(check))
    return CheckResult(str(path), fmt, not problems, problems, check, meta, time.perf_counter() - t0)
