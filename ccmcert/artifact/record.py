"""The certificate record: one typed, versioned owner of what a certificate file holds.

`CertificateRecord` is what `artifact` writes and reads and what `verify`, `simulate` and
`export` use; its plain form (`to_plain`) is a dict of tensors and plain data, safe to load
with weights_only. `from_plain` checks the format, the schema version, every field's presence
and type, and that every tensor is dense, before anything is built from it (docs/artifact.md).

Schema 2 (ccmcert 0.3): the proof is a forest keyed by root boxes (ccmcert.claims.proof), with
per-obligation leaf margins. Schema 1 (ccmcert 0.2) files are refused with how to certify
afresh.
"""

from __future__ import annotations

import dataclasses
import math
import platform
from dataclasses import dataclass

import numpy as np
import torch

from ccmcert.errors import ArtifactError, shown
from ccmcert.claims.proof import Proof, Tree

FORMAT = "ccmcert-certificate"
SCHEMA_VERSION = 2
Tensor = torch.Tensor

_TYPES = {  # field: (type or types, required)
    "system_yaml": (str, True), "method": (str, True), "rho": (float, True), "delta": (float, True),
    "domain": (Tensor, True), "x_star": (Tensor, True), "u_star": (Tensor, True), "controller": (dict, True),
    "metric": (dict, True), "L": (Tensor, True), "U": (Tensor, True), "c1": (float, True), "c2": (float, True),
    "eta": (float, True), "verdict": (dict, True), "proof": ((dict, type(None)), True),
    "roa": ((dict, type(None)), True), "versions": (dict, True), "seed": (int, True),
    "du_L": (Tensor, False), "du_U": (Tensor, False), "falsifier": ((dict, type(None)), False),
    "training": (dict, False), "created": (str, False), "system_name": (str, False),
    "domain_scale": (float, False), "parameters": (dict, False),
}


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
        return str(obj)  # str subclasses (e.g. TorchVersion, Verdict) are not plain data
    return obj


def versions() -> dict:
    import casadi

    from ccmcert._version import __version__
    return {"ccmcert": str(__version__), "torch": str(torch.__version__), "casadi": str(casadi.__version__),
            "numpy": str(np.__version__), "python": str(platform.python_version())}


# ------------------------------------------------------------------ the proof


def pack_bits(bits: np.ndarray) -> dict:
    return {"bits": torch.from_numpy(np.packbits(bits.astype(np.uint8))), "n_bits": int(bits.shape[0])}


def unpack_bits(packed: Tensor, n_bits: int) -> np.ndarray:
    return np.unpackbits(packed.numpy().astype(np.uint8))[:n_bits]


def _tree_plain(tree: Tree, with_margins: bool = True) -> dict:
    d = {**pack_bits(tree.bits), "dims": torch.from_numpy(tree.dims.astype(np.uint8))}
    if with_margins:
        d["margins"] = {k: torch.from_numpy(np.asarray(v, dtype=np.float64)) for k, v in tree.margins.items()}
    return d


def encode_proof(proof: Proof) -> dict:
    return {"top": _tree_plain(proof.top, with_margins=False), "trees": [_tree_plain(t) for t in proof.trees]}


def _tree(d, what: str, with_margins: bool = True) -> Tree:
    if not isinstance(d, dict):
        raise ValueError(f"{what} is not a mapping")
    keys = ("bits", "n_bits", "dims") + (("margins",) if with_margins else ())
    for key in keys:
        if key not in d:
            raise ValueError(f"{what} has no {key!r} entry")
    for key in d:
        if key not in keys:
            raise ValueError(f"{what} has an unknown entry {shown(key)}")
    if not isinstance(d["bits"], Tensor) or not isinstance(d["dims"], Tensor):
        raise ValueError(f"{what}.bits and {what}.dims must be tensors")
    n_bits = d["n_bits"]
    if not isinstance(n_bits, int) or isinstance(n_bits, bool) or not 0 <= n_bits <= 8 * d["bits"].numel():
        raise ValueError(f"{what}.n_bits = {shown(n_bits)} does not fit its bits")
    margins = {}
    if with_margins:
        if not isinstance(d["margins"], dict) or not all(isinstance(v, Tensor) for v in d["margins"].values()):
            raise ValueError(f"{what}.margins must map obligation names to tensors")
        margins = {str(k): v.numpy().astype(np.float64) for k, v in d["margins"].items()}
    return Tree(unpack_bits(d["bits"], n_bits), d["dims"].numpy().astype(np.uint8), margins)


def decode_proof(d: dict) -> Proof:
    """The forest of a record's `proof` field; ValueError where it is malformed."""
    try:
        for key in d:
            if key not in ("top", "trees"):
                raise ValueError(f"proof has an unknown entry {shown(key)}")
        trees = d["trees"]
        if not isinstance(trees, list):
            raise ValueError("proof.trees is not a list")
        return Proof(_tree(d["top"], "proof.top", with_margins=False),
                     tuple(_tree(t, f"proof.trees[{i}]") for i, t in enumerate(trees)))
    except KeyError as exc:
        raise ValueError(f"it has no {exc} entry") from None
    except (TypeError, AttributeError) as exc:
        raise ValueError(str(exc)) from None


# ------------------------------------------------------------------ the record


@dataclass(frozen=True, eq=False)
class CertificateRecord:
    system_yaml: str
    method: str
    rho: float
    delta: float
    domain: Tensor
    x_star: Tensor
    u_star: Tensor
    controller: dict
    metric: dict
    L: Tensor
    U: Tensor
    c1: float
    c2: float
    eta: float
    verdict: dict
    proof: dict | None
    roa: dict | None
    versions: dict
    seed: int
    du_L: Tensor | None = None
    du_U: Tensor | None = None
    falsifier: dict | None = None
    training: dict | None = None
    created: str | None = None
    system_name: str | None = None
    domain_scale: float | None = None  # certificate.region grow: the claim is on x* + s (X - x*)
    parameters: dict | None = None     # the uncertain parameters' box the proof covers: name -> [lo, hi]

    @property
    def verdict_name(self) -> str:
        return str(self.verdict.get("verdict"))

    def proof_forest(self) -> Proof | None:
        """The stored proof as a forest (None without one); ValueError where it is malformed."""
        return None if self.proof is None else decode_proof(self.proof)

    def replace(self, **changes) -> "CertificateRecord":
        return dataclasses.replace(self, **changes)

    def to_plain(self) -> dict:
        d = {"format": FORMAT, "schema_version": SCHEMA_VERSION}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if v is None and not _TYPES[f.name][1]:
                continue  # optional and absent
            d[f.name] = v
        return d

    @classmethod
    def from_plain(cls, rec, path: str) -> "CertificateRecord":
        """Check a loaded dict (module docstring) and type it."""
        _check_format(rec, path)
        values = {}
        for key, (typ, required) in _TYPES.items():
            if key not in rec:
                if required:
                    raise ArtifactError(path, f"missing field {key!r}")
                continue
            v = rec[key]
            if typ is float and isinstance(v, int) and not isinstance(v, bool):
                v = float(v)
            if not isinstance(v, typ) or isinstance(v, bool):
                raise ArtifactError(path, f"field {key!r} has type {type(v).__name__}, expected "
                                    f"{getattr(typ, '__name__', typ)}")
            values[key] = v
        for key in rec:
            if key not in _TYPES and key not in ("format", "schema_version"):
                raise ArtifactError(path, f"unknown field {shown(key)}")
        _check_tensors(rec, path, "")
        _check_numbers(values, path)
        return cls(**values)


def _check_format(rec, path: str) -> None:
    if not isinstance(rec, dict) or rec.get("format") != FORMAT:
        what = rec.get("format") if isinstance(rec, dict) else type(rec).__name__
        raise ArtifactError(path, f"not a ccmcert certificate (format field is {what!r})")
    v = rec.get("schema_version")
    if v == 1:
        raise ArtifactError(path, "schema_version 1 was written by ccmcert 0.2; this ccmcert reads version "
                            f"{SCHEMA_VERSION} (a proof forest, sound equilibrium and region bounds): certify afresh "
                            "with `ccmcert train` on the system file (the file's field system_yaml holds its text)")
    if v != SCHEMA_VERSION:
        raise ArtifactError(path, f"schema_version {v!r} is not supported (this ccmcert reads version {SCHEMA_VERSION})")


def _check_numbers(values: dict, path: str) -> None:
    roa = values.get("roa")
    if roa is not None:
        for k in ("ball_radius", "overshoot", "m_lower", "m_upper", "rate"):
            v = roa.get(k)
            if not isinstance(v, (int, float)) or isinstance(v, bool):
                raise ArtifactError(path, f"field roa.{k} = {shown(v)} is not a number")
    for key in ("rho", "delta"):
        if not (math.isfinite(values[key]) and values[key] > 0):
            raise ArtifactError(path, f"field {key!r} = {values[key]!r} must be a positive finite number")


def _check_tensors(obj, path: str, where: str) -> None:
    """Every tensor in the record is dense (sparse or other layouts are refused)."""
    if isinstance(obj, Tensor):
        if obj.layout != torch.strided:
            raise ArtifactError(path, f"tensor {where or '(top)'} has layout {obj.layout}; only dense tensors are allowed")
    elif isinstance(obj, dict):
        for k, v in obj.items():
            _check_tensors(v, path, f"{where}.{k}" if where else str(k))
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            _check_tensors(v, path, f"{where}[{i}]")
