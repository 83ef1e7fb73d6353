"""The certificate file: a schema-versioned `.pt` of tensors and plain data only.

Written with `torch.save`, atomically (temporary file in the same folder, fsync, rename);
read with `torch.load(weights_only=True)`, so opening a file never runs code. A loaded
file is validated field by field before anything is built from it (docs/artifact.md).
"""

from __future__ import annotations

import datetime
import math
import os
import platform
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .errors import ArtifactError, CcmcertError, shown
from .metrics import make_metric
from .nets import Controller
from .spec import MAX_LAYERS, MAX_WIDTH, SystemSpec, loads_system

FORMAT = "ccmcert-certificate"
SCHEMA_VERSION = 1
MAX_BYTES = 1 << 30  # 1 GiB: larger files are refused before reading
DTYPE = torch.float64

REQUIRED = {
    "format": str, "schema_version": int, "system_yaml": str, "method": str, "rho": float, "delta": float,
    "domain": torch.Tensor, "x_star": torch.Tensor, "u_star": torch.Tensor, "controller": dict, "metric": dict,
    "L": torch.Tensor, "U": torch.Tensor, "c1": float, "c2": float, "eta": float, "verdict": dict,
    "proof": (dict, type(None)), "roa": (dict, type(None)), "versions": dict, "seed": int,
}
OPTIONAL = {"du_L": torch.Tensor, "du_U": torch.Tensor, "falsifier": (dict, type(None)), "training": dict,
            "created": str, "system_name": str}


def versions() -> dict:
    import casadi

    from . import __version__
    return {"ccmcert": str(__version__), "torch": str(torch.__version__), "casadi": str(casadi.__version__),
            "numpy": str(np.__version__), "python": str(platform.python_version())}


def plain(obj):
    """Convert numpy scalars/arrays and tuples to plain Python data (weights_only-safe)."""
    if isinstance(obj, dict):
        return {str(k): plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [plain(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, str):
        return str(obj)  # str subclasses (e.g. TorchVersion) are not plain data
    return obj


def pack_bits(bits: np.ndarray) -> dict:
    return {"bits": torch.from_numpy(np.packbits(bits.astype(np.uint8))), "n_bits": int(bits.shape[0])}


def unpack_bits(packed: torch.Tensor, n_bits: int) -> np.ndarray:
    return np.unpackbits(packed.numpy().astype(np.uint8))[:n_bits]


def save(record: dict, path: str | Path) -> None:
    """Atomic write: a crash or Ctrl-C leaves either the old file or the new one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            torch.save(record, fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
        try:  # make the rename itself durable
            dfd = os.open(path.parent, os.O_RDONLY)
            try:
                os.fsync(dfd)
            finally:
                os.close(dfd)
        except OSError:
            pass
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def read_record(path: str | Path, max_bytes: int | None = None) -> dict:
    """Read a file safely (weights_only) and check its fields (`check_record`)."""
    max_bytes = MAX_BYTES if max_bytes is None else max_bytes
    p = Path(path)
    try:
        size = p.stat().st_size
    except FileNotFoundError:
        raise ArtifactError(str(p), "no such file") from None
    except OSError as exc:
        raise ArtifactError(str(p), f"cannot read: {exc}") from None
    if size > max_bytes:
        raise ArtifactError(str(p), f"file is {size} bytes, over the limit of {max_bytes}; refusing to read it")
    if p.is_dir():
        raise ArtifactError(str(p), "is a directory, not a certificate file")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            rec = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any failure to unpickle safely is the same error to the user
        lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
        detail = next((ln for ln in lines if ln.startswith("WeightsUnpickler error")), None)
        detail = detail or (f"{type(exc).__name__}" if len(lines) != 1 else lines[0][:200])
        raise ArtifactError(str(p), "not a readable certificate file: truncated, corrupt, or holding objects other "
                            f"than tensors and plain data, which are refused unopened and never run ({detail})") from None
    return check_record(rec, str(p))


def check_record(rec, p: str) -> dict:
    """A record's format, schema version, fields and their types (before anything is built)."""
    if not isinstance(rec, dict) or rec.get("format") != FORMAT:
        raise ArtifactError(str(p), f"not a ccmcert certificate (format field is {rec.get('format') if isinstance(rec, dict) else type(rec).__name__!r})")
    if rec.get("schema_version") != SCHEMA_VERSION:
        raise ArtifactError(str(p), f"schema_version {rec.get('schema_version')!r} is not supported "
                            f"(this ccmcert reads version {SCHEMA_VERSION})")
    for key, typ in REQUIRED.items():
        if key not in rec:
            raise ArtifactError(str(p), f"missing field {key!r}")
        v = rec[key]
        if typ is float and isinstance(v, int) and not isinstance(v, bool):
            rec[key] = v = float(v)
        if not isinstance(v, typ) or isinstance(v, bool):
            raise ArtifactError(str(p), f"field {key!r} has type {type(v).__name__}, expected "
                                f"{getattr(typ, '__name__', typ)}")
    for key in rec:
        if key not in REQUIRED and key not in OPTIONAL:
            raise ArtifactError(str(p), f"unknown field {shown(key)}")
        if key in OPTIONAL and not isinstance(rec[key], OPTIONAL[key]):
            raise ArtifactError(str(p), f"field {key!r} has type {type(rec[key]).__name__}")
    _check_tensors(rec, str(p), "")
    if rec["roa"] is not None:
        for k in ("ball_radius", "overshoot", "m_lower", "m_upper", "rate"):
            v = rec["roa"].get(k)
            if not isinstance(v, (int, float)) or isinstance(v, bool):
                raise ArtifactError(str(p), f"field roa.{k} = {shown(v)} is not a number")
    for key in ("rho", "delta"):
        if not (math.isfinite(rec[key]) and rec[key] > 0):
            raise ArtifactError(str(p), f"field {key!r} = {rec[key]!r} must be a positive finite number")
    return rec


def _check_tensors(obj, path: str, where: str) -> None:
    """Every tensor in the record is dense (sparse or other layouts are refused)."""
    if isinstance(obj, torch.Tensor):
        if obj.layout != torch.strided:
            raise ArtifactError(path, f"tensor {where or '(top)'} has layout {obj.layout}; only dense tensors are allowed")
    elif isinstance(obj, dict):
        for k, v in obj.items():
            _check_tensors(v, path, f"{where}.{k}" if where else str(k))
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            _check_tensors(v, path, f"{where}[{i}]")


@dataclass
class Certificate:
    """A loaded certificate: the system, the trained controller and metric, the claim."""

    path: str
    record: dict
    system: SystemSpec
    controller: Controller
    metric: torch.nn.Module

    @property
    def rho(self) -> float:
        return float(self.record["rho"])

    @property
    def delta(self) -> float:
        return float(self.record["delta"])

    @property
    def method(self) -> str:
        return self.record["method"]

    @property
    def domain(self) -> torch.Tensor:
        return self.record["domain"].clone()

    @property
    def x_star(self) -> torch.Tensor:
        return self.record["x_star"].clone()

    @property
    def verdict(self) -> str:
        return str(self.record["verdict"].get("verdict"))

    def loop(self):
        from .loop import ClosedLoop
        return ClosedLoop(self.system.plant, self.controller, self.metric, self.rho)


def _tensor(rec: dict, key: str, shape: tuple, path: str) -> torch.Tensor:
    t = rec[key]
    if t.dtype != DTYPE:
        raise ArtifactError(path, f"field {key!r} has dtype {t.dtype}, expected float64")
    if tuple(t.shape) != shape:
        raise ArtifactError(path, f"field {key!r} has shape {tuple(t.shape)}, expected {shape}")
    return t


def _load_state(module: torch.nn.Module, state, what: str, path: str) -> None:
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ArtifactError(path, f"field {what}.state must map names to tensors")
    own = module.state_dict()
    for k, v in state.items():
        if k not in own:
            raise ArtifactError(path, f"field {what}.state has unknown tensor {k!r}")
        if v.dtype != DTYPE:
            raise ArtifactError(path, f"tensor {what}.state.{k} has dtype {v.dtype}, expected float64")
        if tuple(v.shape) != tuple(own[k].shape):
            raise ArtifactError(path, f"tensor {what}.state.{k} has shape {tuple(v.shape)}, expected {tuple(own[k].shape)}")
        if not bool(torch.isfinite(v).all()):
            raise ArtifactError(path, f"tensor {what}.state.{k} holds NaN or infinite values")
    missing = set(own) - set(state)
    if missing:
        raise ArtifactError(path, f"field {what}.state is missing tensors {sorted(missing)}")
    module.load_state_dict(state, strict=True)


def _int(cfg: dict, key: str, what: str, path: str) -> int:
    v = cfg.get(key)
    if not isinstance(v, int) or isinstance(v, bool) or v <= 0:
        raise ArtifactError(path, f"field {what}.config.{key} = {v!r} must be a positive integer")
    return v


def load_certificate(path: str | Path) -> Certificate:
    """Open and validate a certificate file; build its system, controller and metric."""
    return certificate_from_record(read_record(path), str(path))


def certificate_from_record(rec: dict, path: str) -> Certificate:
    """Validate a checked record (`check_record`) against its embedded system, and build the
    system, controller and metric from it. `train` uses it on the record it is about to write,
    so that the verdict it writes comes from `verify`'s checks."""
    try:
        spec = loads_system(rec["system_yaml"], f"{path}[system_yaml]")
    except CcmcertError as exc:
        raise ArtifactError(path, f"the embedded system file is invalid: {exc}") from None
    n, m = spec.n, spec.m
    domain = _tensor(rec, "domain", (n, 2), path)
    if bool(torch.isnan(domain).any()) or not bool((domain[:, 0] < domain[:, 1]).all()):
        raise ArtifactError(path, f"field 'domain' is empty, inverted or NaN: {domain.tolist()}")
    x_star = _tensor(rec, "x_star", (n,), path)
    _tensor(rec, "u_star", (m,), path)
    if not np.allclose(x_star.numpy(), spec.x_star, rtol=0, atol=1e-12):
        raise ArtifactError(path, f"field 'x_star' {x_star.tolist()} disagrees with the embedded system's {spec.x_star.tolist()}")
    for key in ("L", "U"):
        _tensor(rec, key, (n, n), path)
    if rec["method"] not in ("box", "thm2"):
        raise ArtifactError(path, f"field 'method' = {rec['method']!r}; allowed: box, thm2")

    cc = rec["controller"].get("config")
    if not isinstance(cc, dict):
        raise ArtifactError(path, "field controller.config is missing")
    hidden = cc.get("hidden")
    if (not isinstance(hidden, list) or not hidden or len(hidden) > MAX_LAYERS
            or not all(isinstance(h, int) and not isinstance(h, bool) and 0 < h <= MAX_WIDTH for h in hidden)):
        raise ArtifactError(path, f"field controller.config.hidden = {shown(hidden)} must be a list of at most "
                            f"{MAX_LAYERS} layer widths, each at most {MAX_WIDTH}")
    if not isinstance(cc.get("anchor", True), bool):
        raise ArtifactError(path, f"field controller.config.anchor = {shown(cc.get('anchor'))} must be true or false")
    if _int(cc, "n", "controller", path) != n or _int(cc, "m", "controller", path) != m:
        raise ArtifactError(path, f"controller dimensions ({cc.get('n')}, {cc.get('m')}) do not match the system ({n}, {m})")
    alpha, scale = cc.get("alpha"), cc.get("scale")
    if not isinstance(alpha, float) or not 0 < alpha < 1:
        raise ArtifactError(path, f"field controller.config.alpha = {alpha!r} must lie in (0, 1)")
    if not isinstance(scale, float) or not math.isfinite(scale):
        raise ArtifactError(path, f"field controller.config.scale = {scale!r} must be a finite number")
    ctrl = Controller(n, m, tuple(hidden), alpha, x_star, torch.tensor(spec.u_star, dtype=DTYPE),
                      None, scale, bool(cc.get("anchor", True)))
    _load_state(ctrl, rec["controller"].get("state"), "controller", path)
    if not np.allclose(ctrl.u_star.numpy(), spec.u_star, rtol=0, atol=1e-9):
        raise ArtifactError(path, "controller.state.u_star disagrees with the embedded system's equilibrium input")
    if not torch.equal(ctrl.x_star, x_star):
        raise ArtifactError(path, "controller.state.x_star disagrees with field 'x_star'")

    mc = rec["metric"].get("config")
    if not isinstance(mc, dict) or mc.get("kind") not in ("identity", "constant", "neural"):
        raise ArtifactError(path, f"field metric.config.kind = {mc.get('kind') if isinstance(mc, dict) else mc!r}; "
                            "allowed: identity, constant, neural")
    eps = mc.get("eps", 0.01)
    if not isinstance(eps, float) or not (math.isfinite(eps) and eps > 0):
        raise ArtifactError(path, f"field metric.config.eps = {eps!r} must be a positive number")
    hid = mc.get("hidden", 16) if mc["kind"] == "neural" else 16
    if mc["kind"] == "neural":
        hid = _int(mc, "hidden", "metric", path)
        if hid > MAX_WIDTH:
            raise ArtifactError(path, f"field metric.config.hidden = {hid} is over the limit {MAX_WIDTH}")
    metric = make_metric(mc["kind"], n, eps, torch.tensor(spec.kernel, dtype=DTYPE), x_star, None, hidden=hid)
    _load_state(metric, rec["metric"].get("state", {}), "metric", path)
    if mc["kind"] == "neural":
        kernel = torch.tensor(spec.kernel, dtype=DTYPE)
        if not torch.allclose(metric.kernel, kernel, atol=1e-12):
            raise ArtifactError(path, "metric.state.kernel is not the basis of Ker(g^T) of the embedded system")
        # The claim is about M(V^T (x - x*)) with the system's own V, whose V^T g is zero to
        # round-off; the file's copy is only checked, never used.
        with torch.no_grad():
            metric.kernel.copy_(kernel)
        if not torch.equal(metric.x_star, x_star):
            raise ArtifactError(path, "metric.state.x_star disagrees with field 'x_star'")
    ctrl.requires_grad_(False)
    metric.requires_grad_(False)
    return Certificate(path, rec, spec, ctrl, metric)


def verdict_record(report) -> dict:
    """The `verdict` field: a report as plain data."""
    return plain({"verdict": report.verdict, "reason": report.reason, "method": report.method,
                  "counterexample": report.counterexample, "counterexample_lambda": report.counterexample_lambda,
                  "evidence": {k: v for k, v in report.evidence.items() if k not in ("L", "U", "du_lower", "du_upper")}})


def build_record(spec: SystemSpec, loop, report, *, L, U, du_L, du_U, c1: float, c2: float, roa, falsifier,
                 seed: int, training: dict | None = None) -> dict:
    """Everything a certificate file holds, as tensors and plain data."""
    proof = None
    if report.proof is not None:
        proof = {**pack_bits(report.proof.bits), "margins": torch.from_numpy(report.proof.margins.astype(np.float64)),
                 "dims": torch.from_numpy(report.proof.dims.astype(np.uint8))}
    verdict = verdict_record(report)
    rec = {
        "format": FORMAT, "schema_version": SCHEMA_VERSION, "system_yaml": spec.source, "system_name": spec.name,
        "method": spec.certificate.method, "rho": float(loop.rho), "delta": float(spec.certificate.delta),
        "domain": loop.plant.domain.clone(), "x_star": loop.plant.x_star.clone(),
        "u_star": loop.plant.u_star.clone(),
        "controller": {"config": loop.controller.config(),
                       "state": {k: v.detach().clone() for k, v in loop.controller.state_dict().items()}},
        "metric": {"config": loop.metric.config(),
                   "state": {k: v.detach().clone() for k, v in loop.metric.state_dict().items()}},
        "L": L.detach().clone(), "U": U.detach().clone(), "du_L": du_L.detach().clone(), "du_U": du_U.detach().clone(),
        "c1": float(c1), "c2": float(c2), "eta": float(-(c1 + c2)),
        "verdict": verdict, "proof": proof, "roa": plain(roa), "falsifier": plain(falsifier),
        "versions": versions(), "seed": int(seed),
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }
    if training is not None:
        rec["training"] = plain(training)
    return rec
