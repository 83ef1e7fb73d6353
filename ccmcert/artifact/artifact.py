"""The certificate file: a schema-versioned `.pt` of tensors and plain data only.

Written with `torch.save`, atomically (temporary file in the same folder, fsync, rename);
read with `torch.load(weights_only=True)`, so opening a file never runs code. The record it
holds is typed and checked by ccmcert.artifact.record; here it is also checked against its embedded
system file before the controller and metric are built from it (docs/artifact.md).
"""

from __future__ import annotations

import datetime
import math
import os
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ccmcert.errors import ArtifactError, CcmcertError, shown
from ccmcert.model.metric_kinds import KINDS as METRIC_KINDS, metric_from_config
from ccmcert.model.metrics import Metric
from ccmcert.model.nets import Controller
from ccmcert.artifact.record import CertificateRecord, encode_proof, plain, versions
from ccmcert.region.region import Region
from ccmcert.model.spec import MAX_LAYERS, MAX_WIDTH, METHODS, SystemSpec, loads_system

MAX_BYTES = 1 << 30  # 1 GiB: larger files are refused before reading
DTYPE = torch.float64


def save(record: CertificateRecord | dict, path: str | Path) -> None:
    """Atomic write of a record (or of a plain dict, such as a checkpoint): a crash or Ctrl-C
    leaves either the old file or the new one."""
    if isinstance(record, CertificateRecord):
        record = record.to_plain()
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


def read_record(path: str | Path, max_bytes: int | None = None) -> CertificateRecord:
    """Read a file safely (weights_only) and check its fields (CertificateRecord.from_plain)."""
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
    return CertificateRecord.from_plain(rec, str(p))


@dataclass(frozen=True)
class Certificate:
    """A loaded certificate: the system, the trained controller and metric, the claim."""

    path: str
    record: CertificateRecord
    system: SystemSpec
    controller: Controller
    metric: Metric

    @property
    def rho(self) -> float:
        return float(self.record.rho)

    @property
    def delta(self) -> float:
        return float(self.record.delta)

    @property
    def method(self) -> str:
        return self.record.method

    @property
    def domain(self) -> torch.Tensor:
        return self.record.domain.clone()

    @property
    def x_star(self) -> torch.Tensor:
        return self.record.x_star.clone()

    @property
    def verdict(self) -> str:
        return self.record.verdict_name

    @property
    def input_bounds(self) -> torch.Tensor | None:
        """The actuator limits the certificate holds under, (m, 2) float64, or None."""
        U = self.system.input_bounds
        return None if U is None else torch.tensor(U, dtype=DTYPE)

    @property
    def parameters(self) -> dict:
        """Every parameter of the system as name -> (lo, hi), the box the claim holds for:
        (v, v) for one known exactly (an outside checker samples parameters as well as states)."""
        return dict(self.system.parameter_box)

    @property
    def disturbance(self) -> dict | None:
        """{"matrix": E (n, q) float64, "bound": w} of xdot = f + g u + E w, |w|_2 <= w, or None."""
        d = self.system.disturbance
        return None if d is None else {"matrix": torch.tensor(d["matrix"], dtype=DTYPE), "bound": float(d["bound"])}

    @property
    def region_of_attraction(self):
        """The region the file claims (ccmcert.region.region.Region: contains, volume, center, matrix,
        level), or None: the recorded ball radius and ellipsoid level about the certificate's own
        x* and metric (not the file's copies of them). `ccmcert verify` recomputes and checks
        them; an outside checker samples the set."""
        roa = self.record.roa
        if roa is None:
            return None
        M = self.metric.fixed()
        ell = roa.get("ellipsoid") if M is not None else None
        return Region(self.x_star, float(roa["ball_radius"]), None if ell is None else M.detach().clone(),
                      None if ell is None else float(ell["level"]))

    def loop(self):
        from ccmcert.model.loop import ClosedLoop
        return ClosedLoop(self.system.plant, self.controller, self.metric, self.rho)


def _tensor(rec: CertificateRecord, key: str, shape: tuple, path: str) -> torch.Tensor:
    t = getattr(rec, key)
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


def certificate_from_record(rec: CertificateRecord, path: str) -> Certificate:
    """Check a record against its embedded system, and build the system, controller and metric
    from it. `train` uses it on the record it is about to write, so that the verdict it writes
    comes from `verify`'s checks. The embedded text is always parsed afresh here, also when the
    caller holds a parse of the same text: verification reads the file as a reader would, and a
    caller's object may have been changed since its parse (a reuse was tried and refused, see
    docs/reliability.md)."""
    try:
        spec = loads_system(rec.system_yaml, f"{path}[system_yaml]")
    except CcmcertError as exc:
        raise ArtifactError(path, f"the embedded system file is invalid: {exc}") from None
    if rec.domain_scale is not None:  # a grown certificate: its claim is on the scaled sub-box of X
        if not (math.isfinite(rec.domain_scale) and 0.0 < rec.domain_scale <= 1.0):
            raise ArtifactError(path, f"field domain_scale = {shown(rec.domain_scale)} must lie in (0, 1]")
        if spec.certificate.region != "grow":
            raise ArtifactError(path, f"field domain_scale = {shown(rec.domain_scale)} but the embedded system's "
                                f"certificate.region is {spec.certificate.region!r}, not 'grow'")
        spec = spec.grown(rec.domain_scale)
    x_star = _check_against_system(rec, spec, path)
    ctrl = _controller(rec, spec, x_star, path)
    metric = _metric(rec, spec, x_star, path)
    ctrl.requires_grad_(False)
    metric.requires_grad_(False)
    return Certificate(path, rec, spec, ctrl, metric)


def _check_against_system(rec: CertificateRecord, spec: SystemSpec, path: str) -> torch.Tensor:
    n, m = spec.n, spec.m
    domain = _tensor(rec, "domain", (n, 2), path)
    if bool(torch.isnan(domain).any()) or not bool((domain[:, 0] < domain[:, 1]).all()):
        raise ArtifactError(path, f"field 'domain' is empty, inverted or NaN: {domain.tolist()}")
    x_star = _tensor(rec, "x_star", (n,), path)
    _tensor(rec, "u_star", (m,), path)
    if not np.array_equal(x_star.numpy(), spec.x_star):  # bit for bit: both come from the same parse
        raise ArtifactError(path, f"field 'x_star' {x_star.tolist()} disagrees with the embedded system's {spec.x_star.tolist()}")
    for key in ("L", "U"):
        _tensor(rec, key, (n, n), path)
    if rec.method not in METHODS:
        raise ArtifactError(path, f"field 'method' = {rec.method!r}; allowed: {', '.join(METHODS)}")
    return x_star


def _controller(rec: CertificateRecord, spec: SystemSpec, x_star: torch.Tensor, path: str) -> Controller:
    n, m = spec.n, spec.m
    cc = rec.controller.get("config")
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
    ctrl = Controller.from_config(cc, x_star, torch.tensor(spec.u_star, dtype=DTYPE))
    _load_state(ctrl, rec.controller.get("state"), "controller", path)
    if not np.allclose(ctrl.u_star.numpy(), spec.u_star, rtol=0, atol=1e-9):
        raise ArtifactError(path, "controller.state.u_star disagrees with the embedded system's equilibrium input")
    if not torch.equal(ctrl.x_star, x_star):
        raise ArtifactError(path, "controller.state.x_star disagrees with field 'x_star'")
    return ctrl


def _metric(rec: CertificateRecord, spec: SystemSpec, x_star: torch.Tensor, path: str) -> Metric:
    """The record's metric, rebuilt by its kind (ccmcert.model.metric_kinds) and checked against the
    embedded system after its state is loaded."""
    mc = rec.metric.get("config")
    if not isinstance(mc, dict) or not isinstance(mc.get("kind"), str) or mc["kind"] not in METRIC_KINDS:
        raise ArtifactError(path, f"field metric.config.kind = {mc.get('kind') if isinstance(mc, dict) else mc!r}; "
                            f"allowed: {', '.join(METRIC_KINDS)}")
    eps = mc.get("eps", 0.01)
    if not isinstance(eps, float) or not (math.isfinite(eps) and eps > 0):
        raise ArtifactError(path, f"field metric.config.eps = {eps!r} must be a positive number")
    try:
        metric = metric_from_config(mc, spec, x_star)
        _load_state(metric, rec.metric.get("state", {}), "metric", path)
        metric.check_loaded(spec, x_star)
    except ValueError as exc:
        raise ArtifactError(path, str(exc)) from None
    return metric


def verdict_record(report) -> dict:
    """The `verdict` field: a report as plain data."""
    return plain({"verdict": report.verdict, "reason": report.reason, "method": report.method,
                  "counterexample": report.counterexample, "counterexample_lambda": report.counterexample_lambda,
                  "evidence": {k: v for k, v in report.evidence.items() if k not in ("L", "U", "du_lower", "du_upper")}})


def build_record(spec: SystemSpec, loop, report, *, L, U, du_L, du_U, c1: float, c2: float, roa, falsifier,
                 seed: int, training: dict | None = None, domain_scale: float | None = None) -> CertificateRecord:
    """Everything a certificate file holds."""
    plant = loop.plant
    return CertificateRecord(
        system_yaml=spec.source, system_name=spec.name, method=spec.certificate.method, rho=float(loop.rho),
        delta=float(spec.certificate.delta), domain=plant.domain.clone(), x_star=plant.x_star.clone(),
        u_star=plant.u_star.clone(), controller=_module_record(loop.controller), metric=_module_record(loop.metric),
        L=L.detach().clone(), U=U.detach().clone(), du_L=du_L.detach().clone(), du_U=du_U.detach().clone(),
        c1=float(c1), c2=float(c2), eta=float(-(c1 + c2)), verdict=verdict_record(report),
        proof=None if report.proof is None else encode_proof(report.proof), roa=plain(roa),
        falsifier=plain(falsifier), versions=versions(), seed=int(seed),
        created=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        training=None if training is None else plain(training),
        domain_scale=None if domain_scale is None else float(domain_scale),
        parameters={k: [float(lo), float(hi)] for k, (lo, hi) in spec.uncertain.items()} or None)


def _module_record(module: torch.nn.Module) -> dict:
    return {"config": module.config(), "state": {k: v.detach().clone() for k, v in module.state_dict().items()}}
