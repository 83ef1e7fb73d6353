"""The CasADi format: a serialized CasADi Function x -> u (NAME.casadi), its metadata in the sidecar
NAME.casadi.json."""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import numpy as np

from ccmcert.export.codegen import casadi_at, casadi_function, first_line, parse_json, read_text
from ccmcert.errors import ExportCheckError, ExportError


def _sidecar(path: Path) -> Path:
    return path.with_name(path.name + ".json")


def _build_casadi(w, meta: dict, output: Path) -> dict:
    with tempfile.TemporaryDirectory(prefix="ccmcert-casadi-") as tmp:
        saved = Path(tmp) / "f.casadi"
        casadi_function(w).save(str(saved))
        data = saved.read_bytes()
    return {output: data, _sidecar(output): (json.dumps(meta, indent=2, sort_keys=True) + "\n").encode()}


def _evaluate_casadi(path: Path, X: np.ndarray, n: int, m: int) -> tuple[np.ndarray, str]:
    import casadi as ca

    try:
        f = ca.Function.load(str(path))
    except RuntimeError as exc:
        raise ExportError(str(path), f"not a readable CasADi function ({first_line(exc)})") from None
    if f.n_in() != 1 or f.n_out() != 1 or tuple(f.size_in(0)) != (n, 1) or tuple(f.size_out(0)) != (m, 1):
        raise ExportCheckError(str(path), f"is not a function of x ({n}) -> u ({m}): it has {f.n_in()} input(s) "
                               f"and {f.n_out()} output(s), of sizes {[tuple(f.size_in(i)) for i in range(f.n_in())]} "
                               f"-> {[tuple(f.size_out(i)) for i in range(f.n_out())]}")
    return casadi_at(f, X, m), f"casadi {ca.__version__} (Function.load of the file)"




class CasadiFormat:
    name, suffix = "casadi", ".casadi"

    def available(self) -> None:
        pass

    def check_name(self, output: Path) -> str | None:
        return None

    def main_file(self, path: Path) -> Path | None:
        name = path.name.lower()
        if name.endswith(".casadi.json"):
            return path.with_name(path.name[: -len(".json")])
        return path if name.endswith(self.suffix) else None

    def build(self, w, meta: dict, output: Path) -> dict:
        return _build_casadi(w, meta, output)

    def evaluate(self, path: Path, X: np.ndarray, n: int, m: int, fallback=None) -> tuple:
        return _evaluate_casadi(path, X, n, m)

    def read_metadata(self, path: Path) -> tuple[dict, list]:
        return parse_json(read_text(_sidecar(path)), _sidecar(path)), []
