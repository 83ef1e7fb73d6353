"""The certified controller u(x) in three formats: CasADi, C (CasADi's code generator) and ONNX.

For each format: build the files (`BUILD[fmt](weights, metadata, output) -> {path: bytes}`),
read their metadata back (`read_metadata`) and evaluate them at points of X (`evaluate`).
`export.py` decides what is checked and written; this module only knows the formats.

The function is the formula of `nets.Controller.forward` (docs/theory.md, section 8), in
float64, with the same order of operations:

    u(x) = u* - K (x - x*) + s (N(x) - N(x*))      (anchor)
    u(x) =    - K (x - x*) + s N(x)               (no anchor)
    N(x) = W_o z_L + b_o,  z_l = sigma(W_l z_{l-1} + b_l),  sigma(s) = alpha s + (1 - alpha) softplus(s),
    softplus(s) = max(s, 0) + log1p(exp(-|s|))     (activation.softplus: accurate for every s).

It is written once (`_formula`) against two small backends, CasADi MX and ONNX nodes, so the
formats cannot drift apart; the C code is generated from the CasADi function.
"""

from __future__ import annotations

import ctypes
import json
import os
import re
import shlex
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ._version import __version__
from .errors import ConfigError, ExportCheckError, ExportError, shown
from .activation import leaky_softplus

DTYPE = torch.float64
EXPORT_FORMAT = "ccmcert-export"
CASADI_NAME = "ccmcert_u"
ENTRY_POINT = "int ccmcert_controller(const double *x, double *u)"
ONNX_OPSET, ONNX_IR_VERSION = 17, 8
EXTRA_HINT = "pip install 'ccmcert[export]'"
COMPILERS = ("cc", "gcc", "clang")
C_FLAGS = ("-std=c99", "-O2", "-fPIC", "-shared")
# ONNX metadata_props are strings: these fields are stored as they are, the others as JSON.
STRING_FIELDS = {"format", "export_format", "verdict", "certificate_file", "certificate_sha256", "system",
                 "ccmcert_version"}


# ------------------------------------------------------------------ the controller's numbers


@dataclass(frozen=True)
class Weights:
    """The controller's numbers as float64 arrays, read once through its public attributes."""

    layers: tuple
    W_o: np.ndarray
    b_o: np.ndarray
    K: np.ndarray
    x_star: np.ndarray
    u_star: np.ndarray
    n_star: np.ndarray      # N(x*), computed exactly as Controller.forward computes it
    scale: float
    alpha: float
    anchor: bool
    n: int
    m: int


def _array(t: torch.Tensor) -> np.ndarray:
    return t.detach().to(DTYPE).cpu().numpy().copy()


def controller_weights(ctrl) -> Weights:
    """Read a `nets.Controller` through its public attributes only (layers(), W_o, b_o, K, x_star,
    u_star, scale, anchor, alpha, n, m)."""
    with torch.no_grad():
        z = ctrl.x_star[None].to(DTYPE)
        for W, b in ctrl.layers():
            z = leaky_softplus(z @ W.T + b, ctrl.alpha)
        n_star = (z @ ctrl.W_o.T + ctrl.b_o)[0]
    return Weights(tuple((_array(W), _array(b)) for W, b in ctrl.layers()), _array(ctrl.W_o), _array(ctrl.b_o),
                   _array(ctrl.K), _array(ctrl.x_star), _array(ctrl.u_star), _array(n_star), float(ctrl.scale),
                   float(ctrl.alpha), bool(ctrl.anchor), int(ctrl.n), int(ctrl.m))


def _formula(ops, w: Weights, x):
    """Controller.forward, step for step; `ops` is a backend (CasADi MX or ONNX nodes)."""
    z = x
    for W, b in w.layers:
        s = ops.add(ops.affine(W, z), b)
        z = ops.add(ops.mul(s, w.alpha), ops.mul(ops.softplus(s), 1.0 - w.alpha))
    net = ops.add(ops.affine(w.W_o, z), w.b_o)
    lin = ops.affine(w.K, ops.neg(ops.sub(x, w.x_star)))
    if w.anchor:
        return ops.add(ops.add(w.u_star, lin), ops.mul(ops.sub(net, w.n_star), w.scale))
    return ops.add(lin, ops.mul(net, w.scale))


class _CasadiOps:
    """The formula on CasADi MX column vectors; constants become DM."""

    def __init__(self, ca):
        self.ca = ca

    def _c(self, v):
        return self.ca.DM(v) if isinstance(v, np.ndarray) else v

    def affine(self, W, z):
        return self.ca.mtimes(self.ca.DM(W), z)

    def add(self, a, b):
        return self._c(a) + self._c(b)

    def sub(self, a, b):
        return self._c(a) - self._c(b)

    def mul(self, a, c: float):
        return a * c

    def neg(self, a):
        return -a

    def softplus(self, s):
        ca = self.ca
        return ca.fmax(s, 0.0) + ca.log1p(ca.exp(-ca.fabs(s)))


class _OnnxOps:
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


# ------------------------------------------------------------------ builders: format -> {path: bytes}


def casadi_function(w: Weights):
    """u(x) as a CasADi Function of x (n) -> u (m), float64 MX."""
    import casadi as ca

    x = ca.MX.sym("x", w.n)
    return ca.Function(CASADI_NAME, [x], [ca.densify(_formula(_CasadiOps(ca), w, x))], ["x"], ["u"])


def _sidecar(path: Path) -> Path:
    return path.with_name(path.name + ".json")


def _build_casadi(w: Weights, meta: dict, output: Path) -> dict:
    with tempfile.TemporaryDirectory(prefix="ccmcert-casadi-") as tmp:
        saved = Path(tmp) / "f.casadi"
        casadi_function(w).save(str(saved))
        data = saved.read_bytes()
    return {output: data, _sidecar(output): (json.dumps(meta, indent=2, sort_keys=True) + "\n").encode()}


def _comment(meta: dict) -> str:
    """The metadata as a C comment: a few readable lines, then the whole as one JSON line."""
    def safe(s) -> str:
        return str(s).replace("*/", "* /").replace("\n", " ")
    lines = [f"ccmcert {meta['ccmcert_version']}: the controller u(x) of system {meta['system']!r}, exported from "
             f"{meta['certificate_file']}",
             f"certificate sha256 {meta['certificate_sha256']}",
             f"certified: {'true' if meta['certified'] else 'FALSE'} (recorded verdict {meta['verdict']}, "
             f"rho = {meta['rho']!r})",
             f"x = ({', '.join(meta['states'])}) in the box {meta['domain']}",
             f"u = ({', '.join(meta['inputs'])}), input bounds: {json.dumps(meta['input_bounds'])}",
             f"entry point: {ENTRY_POINT}, returns 0 on success (see the header)"]
    body = "".join(f" * {safe(ln)}\n" for ln in lines)
    js = json.dumps(meta, sort_keys=True).replace("*/", "*\\/")   # "\/" is JSON for "/"
    return f"/*\n{body} *\n * ccmcert-metadata: {js}\n */\n"


C_GUARD = """#if !defined(__STDC_VERSION__) || __STDC_VERSION__ < 199901L
#error "compile as C99 or later (-std=c99): without it CasADi's code replaces log1p(t) by log(1 + t), which is inaccurate"
#endif
"""

C_ENTRY = """
/* ccmcert entry point: u = u(x), the certified controller. */
#include "{header}"

int ccmcert_controller(const double *x, double *u) {{
  const casadi_real *arg[{sz_arg}];
  casadi_real *res[{sz_res}];
  casadi_int iw[{sz_iw}];
  casadi_real w[{sz_w}];
  arg[0] = x;
  res[0] = u;
  return {name}(arg, res, iw, w, 0);
}}
"""

C_HEADER = """#ifndef CCMCERT_CONTROLLER_H
#define CCMCERT_CONTROLLER_H

#ifdef __cplusplus
extern "C" {{
#endif

#define CCMCERT_N_STATES {n}   /* x = ({states}) */
#define CCMCERT_N_INPUTS {m}   /* u = ({inputs}) */

/* u = u(x), the certified controller: reads x[0..CCMCERT_N_STATES-1], writes u[0..CCMCERT_N_INPUTS-1]
   and returns 0 on success. Re-entrant: no allocation, no global state, about {stack} bytes of stack. */
int ccmcert_controller(const double *x, double *u);

#ifdef __cplusplus
}}
#endif

#endif
"""


def _work_sizes(code: str, f) -> dict:
    """The work arrays the generated code asks for in its `ccmcert_u_work` (smaller than the
    Function's own sz_w, which also holds the constants the generated code reads in place);
    the Function's sizes, an upper bound, if that cannot be read."""
    sizes = {"sz_arg": f.sz_arg(), "sz_res": f.sz_res(), "sz_iw": f.sz_iw(), "sz_w": f.sz_w()}
    body = re.search(r"int %s_work\(.*?\)\s*\{(.*?)\n\}" % CASADI_NAME, code, re.S)
    found = dict(re.findall(r"if \((sz_\w+)\) \*\1 = (\d+);", body.group(1))) if body else {}
    if set(found) == set(sizes):
        sizes = {k: int(v) for k, v in found.items()}
    return {k: max(1, int(v)) for k, v in sizes.items()}


def c_sources(w: Weights, meta: dict, header_name: str) -> tuple[str, str]:
    """(the .c, the .h): CasADi's generated code for u(x) plus the entry point ccmcert_controller."""
    import casadi as ca

    f = casadi_function(w)
    cg = ca.CodeGenerator("ccmcert_controller", {"with_header": False, "with_export": False})
    cg.add(f)
    code = cg.dump()
    sizes = _work_sizes(code, f)
    stack = 8 * (sizes["sz_arg"] + sizes["sz_res"] + sizes["sz_iw"] + sizes["sz_w"])
    comment = _comment(meta)
    source = comment + C_GUARD + code + C_ENTRY.format(header=header_name, name=CASADI_NAME, **sizes)
    header = comment + C_HEADER.format(n=w.n, m=w.m, states=", ".join(meta["states"]),
                                       inputs=", ".join(meta["inputs"]), stack=stack)
    return source, header


def _build_c(w: Weights, meta: dict, output: Path) -> dict:
    header = output.with_suffix(".h")
    source, head = c_sources(w, meta, header.name)
    return {output: source.encode(), header: head.encode()}


def require_onnx():
    try:
        import onnx
        import onnxruntime
    except ImportError as exc:
        raise ConfigError(f"the onnx format needs the optional packages onnx and onnxruntime ({exc.name} is not "
                          f"installed): {EXTRA_HINT}") from None
    return onnx, onnxruntime


def onnx_model(w: Weights, meta: dict):
    """u(x) as an ONNX model: input "x" [N, n] -> output "u" [N, m], tensor(double)."""
    onnx, _ = require_onnx()
    h = onnx.helper
    ops = _OnnxOps(onnx)
    u = _formula(ops, w, "x")
    ops.nodes.append(h.make_node("Identity", [u], ["u"]))
    graph = h.make_graph(ops.nodes, "ccmcert_controller",
                         [h.make_tensor_value_info("x", onnx.TensorProto.DOUBLE, ["N", w.n])],
                         [h.make_tensor_value_info("u", onnx.TensorProto.DOUBLE, ["N", w.m])], ops.inits)
    model = h.make_model(graph, opset_imports=[h.make_opsetid("", ONNX_OPSET)], producer_name="ccmcert",
                         producer_version=__version__, doc_string=f"the certified controller u(x) of {meta['system']}")
    model.ir_version = ONNX_IR_VERSION
    h.set_model_props(model, {k: v if isinstance(v, str) else json.dumps(v) for k, v in meta.items()})
    onnx.checker.check_model(model)
    return model


def _build_onnx(w: Weights, meta: dict, output: Path) -> dict:
    return {output: onnx_model(w, meta).SerializeToString()}


BUILD = {"casadi": _build_casadi, "c": _build_c, "onnx": _build_onnx}


# ------------------------------------------------------------------ evaluators: files -> u at points


def _first_line(exc: BaseException) -> str:
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    return lines[-1][:300] if lines else type(exc).__name__


def _casadi_at(f, X: np.ndarray, m: int) -> np.ndarray:
    import casadi as ca

    U = np.array(f.map(X.shape[0], "serial")(ca.DM(X.T)), dtype=np.float64).T
    return U.reshape(X.shape[0], m)


def _evaluate_casadi(path: Path, X: np.ndarray, n: int, m: int) -> tuple[np.ndarray, str]:
    import casadi as ca

    try:
        f = ca.Function.load(str(path))
    except RuntimeError as exc:
        raise ExportError(str(path), f"not a readable CasADi function ({_first_line(exc)})") from None
    if f.n_in() != 1 or f.n_out() != 1 or tuple(f.size_in(0)) != (n, 1) or tuple(f.size_out(0)) != (m, 1):
        raise ExportCheckError(str(path), f"is not a function of x ({n}) -> u ({m}): it has {f.n_in()} input(s) "
                               f"and {f.n_out()} output(s), of sizes {[tuple(f.size_in(i)) for i in range(f.n_in())]} "
                               f"-> {[tuple(f.size_out(i)) for i in range(f.n_out())]}")
    return _casadi_at(f, X, m), f"casadi {ca.__version__} (Function.load of the file)"


def find_compiler() -> list[str] | None:
    """$CC if set, else the first of cc, gcc, clang on PATH (as an argument list), else None."""
    if os.environ.get("CC"):
        cmd = shlex.split(os.environ["CC"])
        found = shutil.which(cmd[0]) if cmd else None
        return [found, *cmd[1:]] if found else None
    for name in COMPILERS:
        found = shutil.which(name)
        if found:
            return [found]
    return None


CHECK_DRIVER = """#include "{header}"
int ccmcert_check_n(void) {{ return CCMCERT_N_STATES; }}
int ccmcert_check_m(void) {{ return CCMCERT_N_INPUTS; }}
int ccmcert_check_batch(long count, const double *x, double *u) {{
  long i;
  int rc;
  for (i = 0; i < count; ++i) {{
    rc = ccmcert_controller(x + i * CCMCERT_N_STATES, u + i * CCMCERT_N_INPUTS);
    if (rc != 0) return rc;
  }}
  return 0;
}}
"""
def _compile(source: Path, cc: list[str], workdir: Path) -> ctypes.CDLL:
    """The C export and a small driver that loops over points, as a shared library."""
    header = source.with_suffix(".h")
    if not header.is_file():
        raise ExportError(str(source), f"its header {header.name} is missing")
    driver = workdir / "ccmcert_check_driver.c"
    driver.write_text(CHECK_DRIVER.format(header=header.name))
    lib = workdir / "ccmcert_check.so"
    cmd = [*cc, *C_FLAGS, "-I", str(source.parent), str(source), str(driver), "-o", str(lib), "-lm"]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise ExportError(str(source), f"cannot run the C compiler {cc[0]}: {exc}") from None
    if proc.returncode != 0:
        msg = next((ln for ln in proc.stderr.splitlines() if "error" in ln), proc.stderr.strip()[-300:])
        raise ExportError(str(source), f"{' '.join(cc)} cannot compile it: {msg}")
    return ctypes.CDLL(str(lib))


def _run_c(lib: ctypes.CDLL, source: Path, X: np.ndarray, n: int, m: int) -> np.ndarray:
    n_c, m_c = lib.ccmcert_check_n(), lib.ccmcert_check_m()
    if (n_c, m_c) != (n, m):
        raise ExportCheckError(str(source), f"is a controller of {n_c} states and {m_c} inputs, the certificate's "
                               f"has {n} and {m}")
    dbl = ctypes.POINTER(ctypes.c_double)
    lib.ccmcert_check_batch.argtypes = [ctypes.c_long, dbl, dbl]
    X = np.ascontiguousarray(X, dtype=np.float64)
    U = np.zeros((X.shape[0], m), dtype=np.float64)
    rc = lib.ccmcert_check_batch(X.shape[0], X.ctypes.data_as(dbl), U.ctypes.data_as(dbl))
    if rc != 0:
        raise ExportCheckError(str(source), f"ccmcert_controller returned {rc}, not 0")
    return U


def _evaluate_c(path: Path, X: np.ndarray, n: int, m: int, fallback: Weights | None = None) -> tuple[np.ndarray, str]:
    """Compile and run the C files; without a compiler, the CasADi function they were generated
    from (`fallback`, at export time only: an existing C file cannot be checked without one)."""
    cc = find_compiler()
    if cc is None:
        if fallback is None:
            raise ExportError(str(path), "no C compiler found ($CC, cc, gcc or clang), so the C code cannot be run "
                              "and checked; install one or set CC")
        return _casadi_at(casadi_function(fallback), X, m), ("no C compiler found ($CC, cc, gcc, clang): checked the CasADi function "
                                          "the C code was generated from; the C file itself was not run")
    with tempfile.TemporaryDirectory(prefix="ccmcert-cc-") as tmp:
        lib = _compile(path, cc, Path(tmp))
        U = _run_c(lib, path, X, n, m)
    return U, f"C: compiled with {' '.join(cc)} {' '.join(C_FLAGS)} and run"


def _evaluate_onnx(path: Path, X: np.ndarray, n: int, m: int) -> tuple[np.ndarray, str]:
    _, ort = require_onnx()
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = opts.inter_op_num_threads = 1
    try:
        sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    except Exception as exc:  # noqa: BLE001 - onnxruntime raises its own exception types
        raise ExportError(str(path), f"onnxruntime cannot load it ({_first_line(exc)})") from None
    ins = [(i.name, i.type) for i in sess.get_inputs()]
    outs = [(o.name, o.type) for o in sess.get_outputs()]
    if ins != [("x", "tensor(double)")] or outs != [("u", "tensor(double)")]:
        raise ExportCheckError(str(path), f"has inputs {ins} and outputs {outs}; expected one input x and one "
                               "output u, both tensor(double)")
    try:
        U = sess.run(["u"], {"x": np.ascontiguousarray(X, dtype=np.float64)})[0]
    except Exception as exc:  # noqa: BLE001
        raise ExportCheckError(str(path), f"onnxruntime cannot evaluate it on x of shape [N, {n}] "
                               f"({_first_line(exc)})") from None
    if U.shape != (X.shape[0], m):
        raise ExportCheckError(str(path), f"gives u of shape {list(U.shape)}, expected [N, {m}]")
    return U, f"onnxruntime {ort.__version__} (CPUExecutionProvider, 1 thread)"


def evaluate(fmt: str, path: Path, X: np.ndarray, n: int, m: int, fallback: Weights | None = None):
    if fmt == "casadi":
        return _evaluate_casadi(path, X, n, m)
    if fmt == "c":
        return _evaluate_c(path, X, n, m, fallback)
    return _evaluate_onnx(path, X, n, m)


# ------------------------------------------------------------------ metadata, read back


def _read_text(path: Path, limit: int = 1 << 31) -> str:
    try:
        if path.stat().st_size > limit:
            raise ExportError(str(path), f"is over {limit} bytes")
        return path.read_text(encoding="utf-8", errors="replace")
    except FileNotFoundError:
        raise ExportError(str(path), "no such file") from None
    except OSError as exc:
        raise ExportError(str(path), f"cannot read: {exc.strerror or exc}") from None


def _parse_json(text: str, where: Path) -> dict:
    try:
        meta = json.loads(text)
    except ValueError as exc:
        raise ExportError(str(where), f"its metadata is not valid JSON ({exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != EXPORT_FORMAT:
        raise ExportError(str(where), f"holds no ccmcert export metadata (format is "
                          f"{shown(meta.get('format') if isinstance(meta, dict) else meta)})")
    return meta


def _c_metadata(path: Path) -> dict:
    text = _read_text(path)
    head = text[: text.find("*/") + 2] if "*/" in text else ""
    found = re.search(r"^ \* ccmcert-metadata: (.*)$", head, re.M)
    if not found:
        raise ExportError(str(path), "has no ccmcert-metadata line in its first comment")
    return _parse_json(found.group(1), path)


def read_metadata(fmt: str, path: Path) -> tuple[dict, list]:
    """The metadata an export embeds, and any problem with where it sits (a C header that disagrees)."""
    if fmt == "casadi":
        return _parse_json(_read_text(_sidecar(path)), _sidecar(path)), []
    if fmt == "c":
        meta, header = _c_metadata(path), path.with_suffix(".h")
        if not header.is_file():
            raise ExportError(str(path), f"its header {header.name} is missing")
        return meta, ([] if _c_metadata(header) == meta else [f"the header {header.name} holds other metadata "
                                                              f"than {path.name}"])
    onnx, _ = require_onnx()
    try:
        model = onnx.load(str(path), load_external_data=False)
    except Exception as exc:  # noqa: BLE001 - protobuf and onnx raise several types
        raise ExportError(str(path), f"not a readable ONNX model ({_first_line(exc)})") from None
    props = {p.key: p.value for p in model.metadata_props}
    try:
        meta = {k: v if k in STRING_FIELDS else json.loads(v) for k, v in props.items()}
    except ValueError as exc:
        raise ExportError(str(path), f"its metadata_props are not ccmcert's ({exc})") from None
    if meta.get("format") != EXPORT_FORMAT:
        raise ExportError(str(path), "holds no ccmcert export metadata in its metadata_props")
    return meta, []

