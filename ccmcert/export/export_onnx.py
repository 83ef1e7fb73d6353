"""The ONNX format: a model x [N, n] -> u [N, m] in tensor(double) (NAME.onnx), its metadata in
the model's metadata_props. Needs the optional packages onnx and onnxruntime (the export extra)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ccmcert._version import __version__
from ccmcert.export.codegen import EXPORT_FORMAT, EXTRA_HINT, first_line, controller_formula
from ccmcert.errors import ConfigError, ExportCheckError, ExportError

ONNX_OPSET, ONNX_IR_VERSION = 17, 8
# ONNX metadata_props are strings: these fields are stored as they are, the others as JSON.
STRING_FIELDS = {"format", "export_format", "verdict", "certificate_file", "certificate_sha256", "system",
                 "ccmcert_version"}


class OnnxOps:
    """The formula as ONNX nodes on a batch x of shape [N, n]; constants become initializers."""

    def __init__(self, onnx):
        self.helper, self.numpy_helper = onnx.helper, onnx.numpy_helper
        self.nodes, self.inits, self._scalars = [], [], {}

    def _const(self, v) -> str:
        v = np.ascontiguousarray(np.asarray(v, dtype=np.float64))
        key = float(v) if v.ndim == 0 else None
        if key is not None and key in self._scalars:
            return self._scalars[key]
        name = f"c{len(self.inits)}"
        self.inits.append(self.numpy_helper.from_array(v, name))
        if key is not None:
            self._scalars[key] = name
        return name

    def op(self, kind: str, *inputs) -> str:
        out = f"t{len(self.nodes)}"
        names = [i if isinstance(i, str) else self._const(i) for i in inputs]
        self.nodes.append(self.helper.make_node(kind, names, [out]))
        return out

    def affine(self, W, z):
        return self.op("MatMul", z, W.T)

    def add(self, a, b):
        return self.op("Add", a, b)

    def sub(self, a, b):
        return self.op("Sub", a, b)

    def mul(self, a, c: float):
        return self.op("Mul", a, np.float64(c))

    def neg(self, a):
        return self.op("Neg", a)

    def softplus(self, s):
        """max(s, 0) + log1p(t), t = exp(-|s|). ONNX has no Log1p: log1p(t) = t log(v) / (v - 1),
        v = 1 + t, and t where v == 1 (Goldberg 1991, Theorem 4: a few ulps relative for every t),
        where Log(1 + t) would lose all relative accuracy once t < 1e-16."""
        t = self.op("Exp", self.op("Neg", self.op("Abs", s)))
        v = self.op("Add", t, np.float64(1.0))
        d = self.op("Sub", v, np.float64(1.0))
        kahan = self.op("Mul", t, self.op("Div", self.op("Log", v), d))
        log1p = self.op("Where", self.op("Equal", d, np.float64(0.0)), t, kahan)
        return self.op("Add", self.op("Relu", s), log1p)


def require_onnx():
    try:
        import onnx
        import onnxruntime
    except ImportError as exc:
        raise ConfigError(f"the onnx format needs the optional packages onnx and onnxruntime ({exc.name} is not "
                          f"installed): {EXTRA_HINT}") from None
    return onnx, onnxruntime


def onnx_model(w, meta: dict):
    """u(x) as an ONNX model: input "x" [N, n] -> output "u" [N, m], tensor(double)."""
    onnx, _ = require_onnx()
    h = onnx.helper
    ops = OnnxOps(onnx)
    u = controller_formula(ops, w, "x")
    ops.nodes.append(h.make_node("Identity", [u], ["u"]))
    graph = h.make_graph(ops.nodes, "ccmcert_controller",
                         [h.make_tensor_value_info("x", onnx.TensorProto.DOUBLE, ["N", w.n_in])],
                         [h.make_tensor_value_info("u", onnx.TensorProto.DOUBLE, ["N", w.m])], ops.inits)
    model = h.make_model(graph, opset_imports=[h.make_opsetid("", ONNX_OPSET)], producer_name="ccmcert",
                         producer_version=__version__, doc_string=f"the certified controller u(x) of {meta['system']}")
    model.ir_version = ONNX_IR_VERSION
    h.set_model_props(model, {k: v if isinstance(v, str) else json.dumps(v) for k, v in meta.items()})
    onnx.checker.check_model(model)
    return model


def _build_onnx(w, meta: dict, output: Path) -> dict:
    return {output: onnx_model(w, meta).SerializeToString()}


def _evaluate_onnx(path: Path, X: np.ndarray, n: int, m: int) -> tuple[np.ndarray, str]:
    _, ort = require_onnx()
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = opts.inter_op_num_threads = 1
    try:
        sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    except Exception as exc:  # noqa: BLE001 - onnxruntime raises its own exception types
        raise ExportError(str(path), f"onnxruntime cannot load it ({first_line(exc)})") from None
    ins = [(i.name, i.type) for i in sess.get_inputs()]
    outs = [(o.name, o.type) for o in sess.get_outputs()]
    if ins != [("x", "tensor(double)")] or outs != [("u", "tensor(double)")]:
        raise ExportCheckError(str(path), f"has inputs {ins} and outputs {outs}; expected one input x and one "
                               "output u, both tensor(double)")
    try:
        U = sess.run(["u"], {"x": np.ascontiguousarray(X, dtype=np.float64)})[0]
    except Exception as exc:  # noqa: BLE001
        raise ExportCheckError(str(path), f"onnxruntime cannot evaluate it on x of shape [N, {n}] "
                               f"({first_line(exc)})") from None
    if U.shape != (X.shape[0], m):
        raise ExportCheckError(str(path), f"gives u of shape {list(U.shape)}, expected [N, {m}]")
    return U, f"onnxruntime {ort.__version__} (CPUExecutionProvider, 1 thread)"




def _read_metadata(path: Path) -> tuple[dict, list]:
    onnx, _ = require_onnx()
    try:
        model = onnx.load(str(path), load_external_data=False)
    except Exception as exc:  # noqa: BLE001 - protobuf and onnx raise several types
        raise ExportError(str(path), f"not a readable ONNX model ({first_line(exc)})") from None
    props = {p.key: p.value for p in model.metadata_props}
    try:
        meta = {k: v if k in STRING_FIELDS else json.loads(v) for k, v in props.items()}
    except ValueError as exc:
        raise ExportError(str(path), f"its metadata_props are not ccmcert's ({exc})") from None
    if meta.get("format") != EXPORT_FORMAT:
        raise ExportError(str(path), "holds no ccmcert export metadata in its metadata_props")
    return meta, []


class OnnxFormat:
    name, suffix = "onnx", ".onnx"

    def available(self) -> None:
        require_onnx()

    def check_name(self, output: Path) -> str | None:
        return None

    def main_file(self, path: Path) -> Path | None:
        return path if path.name.lower().endswith(self.suffix) else None

    def build(self, w, meta: dict, output: Path) -> dict:
        return _build_onnx(w, meta, output)

    def evaluate(self, path: Path, X: np.ndarray, n: int, m: int, fallback=None) -> tuple:
        return _evaluate_onnx(path, X, n, m)

    def read_metadata(self, path: Path) -> tuple[dict, list]:
        return _read_metadata(path)
