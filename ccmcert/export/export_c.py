"""The C format: CasADi's generated C99 code for u(x) with the entry point ccmcert_controller
(NAME.c and NAME.h), its metadata in the first comment of both."""

from __future__ import annotations

import ctypes
import json
import os
import re
import shlex
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from ccmcert.export.codegen import CASADI_NAME, casadi_at, casadi_function, parse_json, read_text
from ccmcert.errors import ExportCheckError, ExportError

ENTRY_POINT = "int ccmcert_controller(const double *x, double *u)"
COMPILERS = ("cc", "gcc", "clang")
C_FLAGS = ("-std=c99", "-O2", "-fPIC", "-shared")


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


def c_sources(w, meta: dict, header_name: str) -> tuple[str, str]:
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
    states = ", ".join(meta["states"])
    if w.tracking:
        states = f"{states}; then x_d = the same; then u_d = {', '.join(meta['inputs'])}: the tracking law"
    header = comment + C_HEADER.format(n=w.n_in, m=w.m, states=states,
                       inputs=", ".join(meta["inputs"]), stack=stack)
    return source, header


def _build_c(w, meta: dict, output: Path) -> dict:
    header = output.with_suffix(".h")
    source, head = c_sources(w, meta, header.name)
    return {output: source.encode(), header: head.encode()}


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


def _evaluate_c(path: Path, X: np.ndarray, n: int, m: int, fallback=None) -> tuple[np.ndarray, str]:
    """Compile and run the C files; without a compiler, the CasADi function they were generated
    from (`fallback`, at export time only: an existing C file cannot be checked without one)."""
    cc = find_compiler()
    if cc is None:
        if fallback is None:
            raise ExportError(str(path), "no C compiler found ($CC, cc, gcc or clang), so the C code cannot be run "
                              "and checked; install one or set CC")
        return casadi_at(casadi_function(fallback), X, m), ("no C compiler found ($CC, cc, gcc, clang): checked the CasADi function "
                                          "the C code was generated from; the C file itself was not run")
    with tempfile.TemporaryDirectory(prefix="ccmcert-cc-") as tmp:
        lib = _compile(path, cc, Path(tmp))
        U = _run_c(lib, path, X, n, m)
    return U, f"C: compiled with {' '.join(cc)} {' '.join(C_FLAGS)} and run"


def _c_metadata(path: Path) -> dict:
    text = read_text(path)
    head = text[: text.find("*/") + 2] if "*/" in text else ""
    found = re.search(r"^ \* ccmcert-metadata: (.*)$", head, re.M)
    if not found:
        raise ExportError(str(path), "has no ccmcert-metadata line in its first comment")
    return parse_json(found.group(1), path)




class CFormat:
    name, suffix = "c", ".c"

    def available(self) -> None:
        pass

    def check_name(self, output: Path) -> str | None:
        if not re.fullmatch(r"[A-Za-z0-9_.-]+", output.name):
            return "the C file's name goes into its #include of the header; use letters, digits and _ . - only"
        return None

    def main_file(self, path: Path) -> Path | None:
        name = path.name.lower()
        if name.endswith(".h"):
            return path.with_suffix(".c")
        return path if name.endswith(self.suffix) else None

    def build(self, w, meta: dict, output: Path) -> dict:
        return _build_c(w, meta, output)

    def evaluate(self, path: Path, X: np.ndarray, n: int, m: int, fallback=None) -> tuple:
        return _evaluate_c(path, X, n, m, fallback)

    def read_metadata(self, path: Path) -> tuple[dict, list]:
        meta, header = _c_metadata(path), path.with_suffix(".h")
        if not header.is_file():
            raise ExportError(str(path), f"its header {header.name} is missing")
        return meta, ([] if _c_metadata(header) == meta else [f"the header {header.name} holds other metadata "
                                                              f"than {path.name}"])
