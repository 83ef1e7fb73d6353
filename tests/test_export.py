"""ccmcert.export.export and ccmcert.export.codegen: the certified controller as CasADi, C and ONNX.

Every format is evaluated here by code of the test's own (a CasADi loop, a C program built by
the test, a plain onnxruntime session) against the certificate's controller, for anchor on and
off, one and two hidden layers and pre-activations up to |s| ~ 50 and ~ 1000; tampered exports
(a weight, the certificate's hash, the certified flag) must be caught by check_against and by
`ccmcert verify --against`; an uncertified certificate is refused unless forced.

One real pendulum certificate is trained per module (~9 s); the variants are the same file
with other controller weights (export does not re-verify: it reads the recorded verdict).
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import inspect
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from ccmcert.export import codegen, export_c, export_formats
from ccmcert.artifact.artifact import load_certificate
from ccmcert.cli.cli import app
from ccmcert.errors import ExportCheckError, ExportError, NotCertifiedError
from ccmcert.export.export import (RANDOM_POINTS, TOLERANCE, check_against, check_points, export_controller,
                            leaf_centres)
from ccmcert.model.activation import leaky_softplus
from ccmcert.model.nets import Controller
from ccmcert.model.spec import load_system

ROOT = Path(__file__).resolve().parents[1]
F64 = torch.float64
FORMATS = tuple(export_formats.FORMATS)  # every registered format goes through every test below
SUFFIX = {name: f.suffix for name, f in export_formats.FORMATS.items()}
assert {"casadi": ".casadi", "c": ".c", "onnx": ".onnx"}.items() <= SUFFIX.items()
runner = CliRunner(mix_stderr=False) if "mix_stderr" in inspect.signature(CliRunner.__init__).parameters \
    else CliRunner()
CC = shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")

pytestmark = pytest.mark.usefixtures("one_thread")


def needs(fmt: str) -> None:
    if fmt == "onnx":
        pytest.importorskip("onnx", reason="the onnx format needs the export extra: pip install 'ccmcert[export]'")
        pytest.importorskip("onnxruntime", reason="the onnx format needs the export extra: pip install 'ccmcert[export]'")
    if fmt == "c" and CC is None:
        pytest.skip("no C compiler (cc, gcc, clang) on PATH: the C export cannot be compiled here")


# ------------------------------------------------------------------ fixtures


@pytest.fixture(scope="module")
def pendulum(tmp_path_factory):
    """(path, record) of a CERTIFIED certificate of the shipped pendulum system."""
    d = tmp_path_factory.mktemp("pendulum")
    out, system = d / "pendulum.pt", d / "pendulum.yaml"
    # a trained network to export (the linear part alone certifies the shipped domain)
    system.write_text((ROOT / "systems" / "pendulum.yaml").read_text() + "train: {linear_first: false}\n")
    r = runner.invoke(app, ["train", str(system), "-o", str(out), "--json"])
    assert r.exit_code == 0, r.output[-3000:]
    rec = torch.load(out, map_location="cpu", weights_only=True)
    assert rec["verdict"]["verdict"] == "CERTIFIED" and rec["proof"] is not None
    return out, rec


def scaled_to(ctrl: Controller, X: torch.Tensor, target: float) -> None:
    """Rescale each hidden layer so that its largest |pre-activation| over X is `target`."""
    with torch.no_grad():
        z = X
        for W, b in ctrl.layers():
            s = z @ W.T + b
            k = target / float(s.abs().max())
            W.mul_(k)
            b.mul_(k)
            z = leaky_softplus(z @ W.T + b, ctrl.alpha)


def variant(pendulum, tmp_path, hidden, anchor, target=None, verdict=None, seed=7, name=None):
    """The pendulum certificate with another controller (or another recorded verdict)."""
    path, rec = pendulum
    c0 = load_certificate(path).controller
    ctrl = Controller(c0.n, c0.m, hidden, c0.alpha, c0.x_star, c0.u_star, c0.K, c0.scale, anchor, seed=seed,
                      out_gain=1.0)
    if target is not None:
        X, _ = check_points(load_certificate(path))
        scaled_to(ctrl, torch.from_numpy(X), target)
    rec = copy.deepcopy(rec)
    rec["controller"] = {"config": ctrl.config(), "state": {k: v.detach().clone() for k, v in ctrl.state_dict().items()}}
    if verdict is not None:
        rec["verdict"]["verdict"] = verdict
    out = tmp_path / (name or f"variant_{'_'.join(map(str, hidden))}_{anchor}_{target}.pt")
    torch.save(rec, out)
    return load_certificate(out)


def out_path(tmp_path, fmt, stem="ctrl") -> Path:
    return tmp_path / f"{stem}{SUFFIX[fmt]}"


# ------------------------------------------------------------------ independent evaluation

C_MAIN = """#include <stdio.h>
#include "{header}"
int main(void) {{
  double x[CCMCERT_N_STATES], u[CCMCERT_N_INPUTS];
  while (fread(x, sizeof(double), CCMCERT_N_STATES, stdin) == CCMCERT_N_STATES) {{
    if (ccmcert_controller(x, u) != 0) return 3;
    fwrite(u, sizeof(double), CCMCERT_N_INPUTS, stdout);
  }}
  return 0;
}}
"""


def run_independently(fmt: str, path: Path, X: np.ndarray, m: int) -> np.ndarray:
    """u at X from the written files, without ccmcert's evaluators."""
    if fmt == "casadi":
        import casadi as ca
        f = ca.Function.load(str(path))
        return np.array([np.array(f(x)).ravel() for x in X])
    if fmt == "onnx":
        import onnxruntime as ort
        sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        return sess.run(None, {"x": X})[0]
    main = path.parent / "main_test.c"
    main.write_text(C_MAIN.format(header=path.with_suffix(".h").name))
    exe = path.parent / "main_test"
    subprocess.run([CC, "-std=c99", "-O0", "-Wall", str(path), str(main), "-o", str(exe), "-lm"], check=True,
                   capture_output=True)
    proc = subprocess.run([str(exe)], input=np.ascontiguousarray(X).tobytes(), capture_output=True, check=True)
    return np.frombuffer(proc.stdout, dtype=np.float64).reshape(-1, m)


def controller_at(cert, X: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        return cert.controller(torch.from_numpy(X)).numpy()


def assert_agrees(cert, fmt, path, n=2000, seed=11):
    dom = cert.domain.numpy()
    X = np.random.default_rng(seed).uniform(dom[:, 0], dom[:, 1], size=(n, dom.shape[0]))
    X = np.concatenate([X, cert.x_star.numpy()[None]])
    got, want = run_independently(fmt, path, X, cert.system.m), controller_at(cert, X)
    rel = np.abs(got - want) / (1 + np.abs(want))
    assert rel.max() <= TOLERANCE, (fmt, rel.max())
    return got, want


# ------------------------------------------------------------------ the pendulum, all formats


@pytest.mark.parametrize("fmt", FORMATS)
def test_every_format_computes_the_certified_controller(pendulum, tmp_path, fmt):
    needs(fmt)
    cert = load_certificate(pendulum[0])
    res = export_controller(cert, fmt, out_path(tmp_path, fmt))
    assert res.certified and res.verdict == "CERTIFIED"
    assert all(Path(f).is_file() for f in res.files)
    assert len(res.files) == (1 if fmt == "onnx" else 2)
    leaves = leaf_centres(cert).shape[0]
    assert res.check.leaf_centres == leaves >= 1
    assert res.check.points == leaves + 1 + 2 ** cert.system.n + RANDOM_POINTS
    assert res.check.agrees and res.check.max_relative <= TOLERANCE
    assert 0 <= res.check.max_difference < 1e-13          # float64 round-off, not a looser formula
    assert_agrees(cert, fmt, Path(res.files[0]))
    back = check_against(cert, res.files[0])
    assert back.agrees and back.problems == [], back.problems


def test_leaf_centres_are_the_centres_of_the_proof_leaves(pendulum):
    cert = load_certificate(pendulum[0])
    centres = leaf_centres(cert)
    dom = cert.domain.numpy()
    assert centres.shape == (cert.record.verdict["evidence"]["leaves"], cert.system.n)
    assert np.all((centres > dom[:, 0]) & (centres < dom[:, 1]))
    assert len({tuple(c) for c in centres}) == len(centres)


def test_the_metadata_names_the_certificate_file(pendulum, tmp_path):
    cert = load_certificate(pendulum[0])
    res = export_controller(cert, "casadi", out_path(tmp_path, "casadi"))
    meta = json.loads(Path(res.files[1]).read_text())
    assert meta["certificate_sha256"] == hashlib.sha256(Path(pendulum[0]).read_bytes()).hexdigest()
    assert meta["certified"] is True and meta["verdict"] == "CERTIFIED" and meta["rho"] == cert.rho
    assert meta["domain"] == cert.domain.tolist() and meta["input_bounds"] is None
    assert meta["states"] == ["theta", "omega"] and meta["inputs"] == ["tau"]
    assert meta["ccmcert_version"] and meta["export_format"] == "casadi"


def test_c_metadata_comment_and_entry_point(pendulum, tmp_path):
    needs("c")
    cert = load_certificate(pendulum[0])
    res = export_controller(cert, "c", out_path(tmp_path, "c"))
    src, head = (Path(f).read_text() for f in res.files)
    for text in (src, head):
        assert text.startswith("/*") and "certified: true" in text.split("*/")[0]
        meta = json.loads(re.search(r"^ \* ccmcert-metadata: (.*)$", text, re.M).group(1))
        assert meta["certificate_sha256"] == res.certificate_sha256
    assert "int ccmcert_controller(const double *x, double *u);" in head
    assert "#define CCMCERT_N_STATES 2" in head and "#define CCMCERT_N_INPUTS 1" in head
    # C89 has no log1p: the file refuses to compile rather than fall back to log(1 + t)
    c89 = subprocess.run([CC, "-std=c89", "-c", res.files[0], "-o", str(tmp_path / "x.o")], capture_output=True,
                         text=True)
    assert c89.returncode != 0 and "C99" in c89.stderr


# ------------------------------------------------------------------ other controllers


@pytest.mark.slow
@pytest.mark.parametrize("hidden", [(16,), (12, 8)], ids=["one_layer", "two_layers"])
@pytest.mark.parametrize("anchor", [False, True], ids=["no_anchor", "anchor"])
@pytest.mark.parametrize("fmt", FORMATS)
def test_anchor_and_depth(pendulum, tmp_path, fmt, hidden, anchor):
    needs(fmt)
    cert = variant(pendulum, tmp_path, hidden, anchor)
    res = export_controller(cert, fmt, out_path(tmp_path, fmt))
    assert res.check.agrees
    got, want = assert_agrees(cert, fmt, Path(res.files[0]))
    u_star = cert.controller.u_star.numpy()
    # the last point is x*: the anchor holds u(x*) = u* exactly, the paper's form does not
    assert (np.abs(got[-1] - u_star).max() < 1e-12) == anchor, (got[-1], u_star)


@pytest.mark.slow
@pytest.mark.parametrize("target", [50.0, 1000.0])
@pytest.mark.parametrize("fmt", FORMATS)
def test_large_preactivations_stay_accurate(pendulum, tmp_path, fmt, target):
    """|s| up to 50 covers the range where a thresholded softplus (torch's, s > 20) is off by
    up to 2e-9; up to 1000, where log(1 + exp(s)) overflows."""
    needs(fmt)
    cert = variant(pendulum, tmp_path, (16, 16), True, target=target)
    X, _ = check_points(cert)
    with torch.no_grad():
        s = torch.from_numpy(X) @ cert.controller.layers()[0][0].T + cert.controller.layers()[0][1]
    assert float(s.abs().max()) == pytest.approx(target)
    assert bool(((s > 20) & (s < 25)).any()) and bool((s < -20).any())
    res = export_controller(cert, fmt, out_path(tmp_path, fmt))
    assert res.check.agrees, res.check
    assert_agrees(cert, fmt, Path(res.files[0]))


def thresholded_softplus(self, s):
    """A formula that looks right and is not: softplus(s) = s for s > 20 (torch.nn.functional's)."""
    ca = self.ca
    return ca.if_else(s > 20, s, ca.log1p(ca.exp(s)))


def test_the_check_refuses_an_inaccurate_formula(pendulum, tmp_path, monkeypatch):
    cert = variant(pendulum, tmp_path, (16, 16), True, target=50.0)
    monkeypatch.setattr(codegen.CasadiOps, "softplus", thresholded_softplus)
    out = out_path(tmp_path, "casadi")
    with pytest.raises(ExportCheckError, match="disagrees with the certificate's controller.*nothing was written"):
        export_controller(cert, "casadi", out)
    assert not out.exists() and not Path(str(out) + ".json").exists()


# ------------------------------------------------------------------ tampering


def perturb_c(path: Path) -> None:
    """Change the first weight of the largest constant array in the sixth digit."""
    text = path.read_text()
    arrays = list(re.finditer(r"static const casadi_real casadi_c\d+\[(\d+)\] = \{([^}]*)\}", text))
    big = max(arrays, key=lambda a: int(a.group(1)))
    first = big.group(2).split(",")[0].strip()
    new = f"{float(first) * (1 + 1e-6):.16e}"
    assert new != first
    path.write_text(text[:big.start(2)] + big.group(2).replace(first, new, 1) + text[big.end(2):])


def perturb_onnx(path: Path) -> None:
    import onnx
    from onnx import numpy_helper
    model = onnx.load(str(path))
    init = max(model.graph.initializer, key=lambda t: numpy_helper.to_array(t).size)
    a = numpy_helper.to_array(init).copy()
    a.flat[0] *= 1 + 1e-6
    init.CopyFrom(numpy_helper.from_array(a, init.name))
    onnx.save(model, str(path))


def perturb_casadi(path: Path, cert) -> None:
    w = codegen.controller_weights(cert.controller)
    codegen.casadi_function(dataclasses.replace(w, W_o=w.W_o * (1 + 1e-6))).save(str(path))


@pytest.mark.slow
@pytest.mark.parametrize("fmt", FORMATS)
def test_a_changed_weight_is_caught(pendulum, tmp_path, fmt):
    needs(fmt)
    cert = load_certificate(pendulum[0])
    res = export_controller(cert, fmt, out_path(tmp_path, fmt))
    main = Path(res.files[0])
    {"c": perturb_c, "onnx": perturb_onnx, "casadi": lambda p: perturb_casadi(p, cert)}[fmt](main)
    back = check_against(cert, main)
    assert not back.agrees
    assert any("disagrees with the certificate's controller" in p for p in back.problems), back.problems
    assert back.check.max_difference > TOLERANCE
    r = runner.invoke(app, ["verify", str(pendulum[0]), "--against", str(main), "--json"])
    assert r.exit_code == 1, r.output[-2000:]
    data = json.loads(r.stdout)
    assert data["verdict"] == "CERTIFIED" and data["against"]["agrees"] is False


def change_hash(fmt: str, files: list, new: str) -> None:
    if fmt == "onnx":
        import onnx
        model = onnx.load(files[0])
        for p in model.metadata_props:
            if p.key == "certificate_sha256":
                p.value = new
        onnx.save(model, files[0])
        return
    for f in files if fmt == "c" else files[1:]:
        text = Path(f).read_text()
        old = re.search(r'"certificate_sha256": "([0-9a-f]{64})"', text).group(1)
        Path(f).write_text(text.replace(old, new))


@pytest.mark.parametrize("fmt", FORMATS)
def test_a_changed_certificate_hash_is_caught(pendulum, tmp_path, fmt):
    needs(fmt)
    cert = load_certificate(pendulum[0])
    res = export_controller(cert, fmt, out_path(tmp_path, fmt))
    change_hash(fmt, res.files, "0" * 64)
    back = check_against(cert, res.files[0])
    assert not back.agrees and back.check.agrees     # the function is intact, the claim is not
    assert any("certificate_sha256" in p and str(pendulum[0]) in p for p in back.problems), back.problems
    r = runner.invoke(app, ["verify", str(pendulum[0]), "--against", res.files[-1]])
    assert r.exit_code == 1 and "DISAGREES" in r.stdout, r.output[-2000:]


def test_an_export_of_another_certificate_is_caught(pendulum, tmp_path):
    other = variant(pendulum, tmp_path, (16,), True)
    res = export_controller(other, "casadi", out_path(tmp_path, "casadi"))
    back = check_against(load_certificate(pendulum[0]), res.files[0])
    assert not back.agrees
    assert any("certificate_sha256" in p for p in back.problems)
    assert any("disagrees with the certificate's controller" in p for p in back.problems)


def test_a_c_header_with_other_metadata_is_caught(pendulum, tmp_path):
    needs("c")
    cert = load_certificate(pendulum[0])
    res = export_controller(cert, "c", out_path(tmp_path, "c"))
    change_hash("c", res.files[1:], "f" * 64)     # the header only
    back = check_against(cert, res.files[0])
    assert any("header" in p for p in back.problems), back.problems


# ------------------------------------------------------------------ uncertified certificates


@pytest.mark.parametrize("fmt", FORMATS)
def test_an_uncertified_certificate_is_refused_unless_forced(pendulum, tmp_path, fmt):
    needs(fmt)
    cert = variant(pendulum, tmp_path, (16,), True, verdict="UNKNOWN", name="unknown.pt")
    out = out_path(tmp_path, fmt)
    with pytest.raises(NotCertifiedError, match="UNKNOWN, not CERTIFIED"):
        export_controller(cert, fmt, out)
    assert not out.exists()
    res = export_controller(cert, fmt, out, force=True)
    assert res.certified is False and res.metadata["certified"] is False and res.metadata["verdict"] == "UNKNOWN"
    back = check_against(cert, out)
    assert back.agrees and back.metadata["certified"] is False
    if fmt == "c":
        assert "certified: FALSE" in out.read_text().split("*/")[0]


def test_a_forced_export_relabelled_certified_is_caught(pendulum, tmp_path):
    cert = variant(pendulum, tmp_path, (16,), True, verdict="UNKNOWN", name="unknown.pt")
    res = export_controller(cert, "casadi", out_path(tmp_path, "casadi"), force=True)
    side = Path(res.files[1])
    side.write_text(side.read_text().replace('"certified": false', '"certified": true'))
    back = check_against(cert, res.files[0])
    assert not back.agrees and any("certified" in p for p in back.problems), back.problems


# ------------------------------------------------------------------ no compiler, no extra


def test_without_a_compiler_c_is_checked_through_casadi_and_cannot_be_rechecked(pendulum, tmp_path, monkeypatch):
    monkeypatch.setattr(export_c, "find_compiler", lambda: None)
    cert = load_certificate(pendulum[0])
    res = export_controller(cert, "c", out_path(tmp_path, "c"))
    assert res.check.agrees and "no C compiler" in res.check.evaluated_by
    with pytest.raises(ExportError, match="no C compiler"):
        check_against(cert, res.files[0])
    r = runner.invoke(app, ["verify", str(pendulum[0]), "--against", res.files[0]])
    assert r.exit_code == 2 and "no C compiler" in r.stderr


def test_onnx_without_the_extra_names_it(pendulum, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "onnxruntime", None)     # import onnxruntime now raises ImportError
    r = runner.invoke(app, ["export", str(pendulum[0]), "--format", "onnx", "-o", str(tmp_path / "u.onnx")])
    assert r.exit_code == 2, r.output
    assert "pip install 'ccmcert[export]'" in r.stderr and "onnxruntime" in r.stderr
    assert not (tmp_path / "u.onnx").exists()


# ------------------------------------------------------------------ command line


def test_cli_export_writes_and_reports(pendulum, tmp_path):
    out = tmp_path / "u.casadi"
    r = runner.invoke(app, ["export", str(pendulum[0]), "--format", "casadi", "-o", str(out)])
    assert r.exit_code == 0, r.output[-2000:]
    for word in ("format", "files written", "max difference", "points checked", "certified"):
        assert word in r.stdout
    assert out.is_file()
    j = runner.invoke(app, ["export", str(pendulum[0]), "--format", "casadi", "-o", str(out), "--json"])
    data = json.loads(j.stdout)
    assert j.exit_code == 0 and data["certified"] is True and data["check"]["agrees"] is True
    assert data["check"]["max_difference"] <= TOLERANCE
    v = runner.invoke(app, ["verify", str(pendulum[0]), "--against", str(out), "--json"])
    assert v.exit_code == 0 and json.loads(v.stdout)["against"]["agrees"] is True


@pytest.mark.parametrize("args, code, text", [
    (["--format", "rust", "-o", "u.rs"], 2, "allowed: casadi, c, onnx"),
    (["--format", "casadi", "-o", "u.c"], 2, "ending in .casadi"),
    (["--format", "c", "-o", "my ctrl.c"], 2, "letters, digits"),
])
def test_cli_export_bad_options(pendulum, tmp_path, monkeypatch, args, code, text):
    monkeypatch.chdir(tmp_path)
    r = runner.invoke(app, ["export", str(pendulum[0]), *args])
    assert r.exit_code == code and text in r.stderr, (r.exit_code, r.output)
    assert "Traceback" not in r.output


def test_cli_export_of_an_uncertified_certificate(pendulum, tmp_path):
    cert = variant(pendulum, tmp_path, (16,), True, verdict="FALSIFIED", name="falsified.pt")
    out = tmp_path / "u.casadi"
    r = runner.invoke(app, ["export", cert.path, "--format", "casadi", "-o", str(out)])
    assert r.exit_code == 1 and "not CERTIFIED" in r.stderr and "--force" in r.stderr, r.output
    assert not out.exists()
    f = runner.invoke(app, ["export", cert.path, "--format", "casadi", "-o", str(out), "--force"])
    assert f.exit_code == 0 and "no" in f.stdout and "FALSIFIED" in f.stdout, f.output
    assert json.loads(Path(str(out) + ".json").read_text())["certified"] is False


def test_cli_unreadable_certificate_and_export(pendulum, tmp_path):
    r = runner.invoke(app, ["export", str(tmp_path / "missing.pt"), "--format", "casadi", "-o", str(tmp_path / "u.casadi")])
    assert r.exit_code == 2 and "no such file" in r.stderr
    bad = tmp_path / "u.casadi"
    bad.write_text("not casadi")
    (tmp_path / "u.casadi.json").write_text("{")
    v = runner.invoke(app, ["verify", str(pendulum[0]), "--against", str(bad)])
    assert v.exit_code == 2 and "not valid JSON" in v.stderr and "Traceback" not in v.output


# ------------------------------------------------------------------ the tracking law


@pytest.mark.parametrize("fmt", FORMATS)
def test_the_tracking_law_is_exported_and_checked(pendulum, tmp_path, fmt):
    """--tracking: u(x, x_d, u_d) = u_d + u(x) - u(x_d) of the input (x, x_d, u_d), in every format,
    checked at export and by verify --against; a plain export is not taken for it."""
    needs(fmt)
    from ccmcert.export.export import tracking_u
    cert = load_certificate(pendulum[0])
    res = export_controller(cert, fmt, out_path(tmp_path, fmt), tracking=True)
    assert res.check.agrees and res.check.max_relative <= TOLERANCE and res.metadata["tracking"] is True
    Z = np.random.default_rng(3).normal(size=(200, 2 * cert.system.n + cert.system.m))
    got, _ = export_formats.FORMATS[fmt].evaluate(Path(res.files[0]), Z, Z.shape[1], cert.system.m)
    assert np.allclose(got, tracking_u(cert.controller, Z), rtol=1e-12, atol=1e-12)
    Z[:, 2:4] = Z[:, 0:2]  # at x = x_d the law gives u_d
    assert np.allclose(export_formats.FORMATS[fmt].evaluate(Path(res.files[0]), Z, 5, 1)[0][:, 0], Z[:, 4], atol=1e-12)
    back = check_against(cert, res.files[0])
    assert back.agrees and back.problems == [], back.problems


def test_a_tracking_law_is_refused_where_tracking_is(tmp_path):
    """g(x): the tracking law is not certified (ccmcert.track.tracking.why_not_applicable)."""
    from types import SimpleNamespace
    spec = load_system(ROOT / "tests" / "systems" / "g_depends_on_x.yaml")
    fake = SimpleNamespace(verdict="CERTIFIED", system=spec, metric=None, path="fake.pt")
    with pytest.raises(NotCertifiedError, match="g depends on the state"):
        export_controller(fake, "casadi", tmp_path / "u.casadi", tracking=True)
