"""Hostile and altered certificate files.

1. Broken files (truncated, corrupt, code-carrying pickles, wrong schema, wrong fields,
   shapes, dtypes, NaN/inf weights, oversize, not a file): `load_certificate` raises
   ArtifactError naming the field, and `ccmcert verify` exits 2 with one line on stderr,
   no traceback, and nothing in the file is ever run.
2. Well-formed but altered files (weights, gains, rho, domain, metric, recorded numbers,
   proof): `ccmcert verify --json` must never say CERTIFIED (exit 1), and names the
   disagreeing field where a recorded number was changed.

Everything is derived from one real certificate trained once per module (~6 s).

"""

from __future__ import annotations

import builtins
import copy
import json
import math
import os
import pickle
import inspect
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

import ccmcert.artifact.artifact
from ccmcert.artifact.artifact import load_certificate, read_record
from ccmcert.cli.cli import app
from ccmcert.errors import ArtifactError

ROOT = Path(__file__).resolve().parents[1]
PENDULUM = ROOT / "systems" / "pendulum.yaml"
F64 = torch.float64
# click < 8.2 mixes stderr into stdout unless asked not to; 8.2+ always keeps result.stderr apart
runner = CliRunner(mix_stderr=False) if "mix_stderr" in inspect.signature(CliRunner.__init__).parameters \
    else CliRunner()


# ------------------------------------------------------------------ fixtures


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    """(path, record) of a real CERTIFIED pendulum certificate, trained with a short budget."""
    d = tmp_path_factory.mktemp("good")
    system = d / "pendulum_fast.yaml"
    # linear_first off: a trained network and a split tree to alter (the linear part alone certifies this X)
    system.write_text(PENDULUM.read_text() + "train: {steps: 10, batch: 256, falsify: 1000, linear_first: false}\n")
    out = d / "good.pt"
    r = runner.invoke(app, ["train", str(system), "-o", str(out), "--json"])
    assert r.exit_code == 0, r.output[-3000:]
    v = runner.invoke(app, ["verify", str(out), "--json"])
    assert v.exit_code == 0 and json.loads(v.stdout)["verdict"] == "CERTIFIED", v.output[-3000:]
    rec = torch.load(out, map_location="cpu", weights_only=True)
    assert rec["proof"] is not None and rec["proof"]["trees"][0]["n_bits"] >= 3
    return out, rec


@pytest.fixture(autouse=True)
def _in_tmp_cwd(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)


def mutated(good, f) -> dict:
    rec = copy.deepcopy(good[1])
    f(rec)
    return rec


def write(tmp_path, rec=None, raw: bytes | None = None, name: str = "x.pt") -> Path:
    p = tmp_path / name
    if raw is not None:
        p.write_bytes(raw)
    else:
        torch.save(rec, p)
    return p


def assert_refused(path: Path, subs: list[str]) -> None:
    """load_certificate raises ArtifactError with `subs`; `ccmcert verify` exits 2, one
    line on stderr naming the file, no traceback."""
    with pytest.raises(ArtifactError) as info:
        load_certificate(path)
    msg = str(info.value)
    assert str(path) in msg, msg
    for s in subs:
        assert s in msg, (s, msg)
    result = runner.invoke(app, ["verify", str(path)])
    assert "Traceback" not in result.output, result.output[-3000:]
    assert isinstance(result.exception, SystemExit), repr(result.exception)
    assert result.exit_code == 2, (result.exit_code, result.output[-3000:])
    lines = result.stderr.strip("\n").splitlines()
    assert len(lines) == 1, result.stderr[:3000]
    assert str(path) in lines[0] and len(lines[0]) < 4000, lines[0][:500]
    for s in subs:
        assert s in lines[0], (s, lines[0])


def verify_json(path: Path, *extra: str) -> tuple[int, dict]:
    result = runner.invoke(app, ["verify", str(path), "--json", *extra])
    assert "Traceback" not in result.output, result.output[-3000:]
    assert result.exception is None or isinstance(result.exception, SystemExit), repr(result.exception)
    return result.exit_code, (json.loads(result.stdout) if result.exit_code in (0, 1) else {})


def assert_not_certified(path: Path, *extra: str, disagree: str | None = None, reason: str | None = None,
                         allow_refusal: bool = False) -> dict:
    code, data = verify_json(path, *extra)
    if allow_refusal and code == 2:
        return {}
    assert code == 1, (code, data.get("verdict"), data.get("report", {}).get("reason"))
    assert data["verdict"] in ("FALSIFIED", "UNKNOWN"), data["verdict"]
    if disagree is not None:
        assert any(d.startswith(disagree) for d in data["disagreements"]), data["disagreements"]
    if reason is not None:
        assert reason in data["report"]["reason"], data["report"]["reason"]
    return data


class SystemCall:
    """Unpickling this runs a shell command."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


class ExecCall:
    """Unpickling this runs Python code."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (builtins.exec, (f"open({self.marker!r}, 'w').write('pwned')",))


def test_the_good_certificate_loads_and_verifies(good):
    cert = load_certificate(good[0])
    assert cert.verdict == "CERTIFIED"
    code, data = verify_json(good[0])
    assert code == 0 and data["verdict"] == "CERTIFIED" and data["disagreements"] == []


# ------------------------------------------------------ 1. refused outright

NOT_READABLE = "not a readable certificate file"


def _cut(key):
    return lambda r: r.pop(key)


BROKEN = {  # name: (make(good, tmp_path) -> path, substrings)
    "truncated": (lambda g, t: write(t, raw=g[0].read_bytes()[: g[0].stat().st_size // 2]), [NOT_READABLE]),
    "empty": (lambda g, t: write(t, raw=b""), [NOT_READABLE]),
    "random_bytes": (lambda g, t: write(t, raw=bytes(torch.randint(0, 256, (4096,),
                                                                   generator=torch.Generator().manual_seed(3),
                                                                   dtype=torch.uint8).tolist())),
                     [NOT_READABLE]),
    "text_file": (lambda g, t: write(t, raw=PENDULUM.read_bytes()), [NOT_READABLE]),
    "schema_version_99": (lambda g, t: write(t, mutated(g, lambda r: r.__setitem__("schema_version", 99))),
                          ["schema_version", "99"]),
    "schema_version_missing": (lambda g, t: write(t, mutated(g, _cut("schema_version"))), ["schema_version"]),
    "wrong_format": (lambda g, t: write(t, mutated(g, lambda r: r.__setitem__("format", "ccmcert-checkpoint"))),
                     ["format", "ccmcert-checkpoint"]),
    "not_a_dict": (lambda g, t: write(t, [1, 2, 3]), ["not a ccmcert certificate"]),
    "extra_key": (lambda g, t: write(t, mutated(g, lambda r: r.__setitem__("frobnicate", 1))), ["'frobnicate'"]),
    "missing_rho": (lambda g, t: write(t, mutated(g, _cut("rho"))), ["missing field 'rho'"]),
    "missing_domain": (lambda g, t: write(t, mutated(g, _cut("domain"))), ["missing field 'domain'"]),
    "missing_controller": (lambda g, t: write(t, mutated(g, _cut("controller"))),
                           ["missing field 'controller'"]),
    "missing_system_yaml": (lambda g, t: write(t, mutated(g, _cut("system_yaml"))),
                            ["missing field 'system_yaml'"]),
    "missing_proof": (lambda g, t: write(t, mutated(g, _cut("proof"))), ["missing field 'proof'"]),
    "rho_wrong_type": (lambda g, t: write(t, mutated(g, lambda r: r.__setitem__("rho", "0.5"))), ["'rho'", "str"]),
    "rho_nan": (lambda g, t: write(t, mutated(g, lambda r: r.__setitem__("rho", math.nan))), ["'rho'", "nan"]),
    "domain_shape_3x2": (lambda g, t: write(t, mutated(g, lambda r: r.__setitem__("domain", torch.zeros(3, 2, dtype=F64)))),
                         ["'domain'", "(3, 2)"]),
    "domain_inverted": (lambda g, t: write(t, mutated(g, lambda r: r.__setitem__("domain", r["domain"].flip(1)))),
                        ["'domain'", "inverted"]),
    "x_star_moved": (lambda g, t: write(t, mutated(g, lambda r: r.__setitem__("x_star", r["x_star"] + 0.1))),
                     ["'x_star'"]),
    "weights_float32": (lambda g, t: write(t, mutated(g, lambda r: r["controller"]["state"].__setitem__(
        "weights.0", r["controller"]["state"]["weights.0"].float()))), ["weights.0", "float32", "float64"]),
    "L_float32": (lambda g, t: write(t, mutated(g, lambda r: r.__setitem__("L", r["L"].float()))), ["'L'", "float64"]),
    "weights_nan": (lambda g, t: write(t, mutated(g, lambda r: r["controller"]["state"]["weights.1"].__setitem__(
        (0, 0), math.nan))), ["weights.1", "NaN"]),
    "weights_inf": (lambda g, t: write(t, mutated(g, lambda r: r["controller"]["state"]["W_o"].__setitem__(
        (0, 0), math.inf))), ["W_o", "infinite"]),
    "metric_P_nan": (lambda g, t: write(t, mutated(g, lambda r: r["metric"]["state"]["P"].__setitem__(
        (0, 0), math.nan))), ["metric.state.P", "NaN"]),
    "controller_unknown_tensor": (lambda g, t: write(t, mutated(g, lambda r: r["controller"]["state"].__setitem__(
        "backdoor", torch.zeros(1, dtype=F64)))), ["'backdoor'"]),
    "controller_missing_tensor": (lambda g, t: write(t, mutated(g, lambda r: r["controller"]["state"].pop("K"))),
                                  ["missing tensors", "'K'"]),
    "controller_hidden_mismatch": (lambda g, t: write(t, mutated(g, lambda r: r["controller"]["config"].__setitem__(
        "hidden", [16, 16]))), ["controller.state", "shape"]),
    "metric_kind_bogus": (lambda g, t: write(t, mutated(g, lambda r: r["metric"]["config"].__setitem__(
        "kind", "__import__"))), ["metric.config.kind", "__import__"]),
    "metric_kind_unhashable": (lambda g, t: write(t, mutated(g, lambda r: r["metric"]["config"].__setitem__(
        "kind", ["neural"]))), ["metric.config.kind", "neural"]),
    "embedded_yaml_broken": (lambda g, t: write(t, mutated(g, lambda r: r.__setitem__("system_yaml", "name: [\n"))),
                             ["system_yaml", "YAML syntax error"]),
    "embedded_yaml_payload": (lambda g, t: write(t, mutated(g, lambda r: r.__setitem__(
        "system_yaml", r["system_yaml"].replace("  - omega\n", "  - __import__('os').system('touch PWNED')\n")))),
        ["system_yaml", "f[0]", "__import__"]),
    "a_directory": (lambda g, t: (t / "dir.pt").mkdir() or t / "dir.pt", ["is a directory"]),
    "nonexistent": (lambda g, t: t / "nope.pt", ["no such file"]),
}


@pytest.mark.parametrize("case", list(BROKEN))
def test_broken_file_is_refused(good, tmp_path, case):
    make, subs = BROKEN[case]
    path = make(good, tmp_path)
    assert_refused(path, subs)
    assert not (tmp_path / "PWNED").exists()


# Code-carrying pickles: refused, and the payload never runs.

def _pickles(tmp_path: Path, good) -> dict:
    marker = tmp_path / "PWNED_MARKER"
    wrapped = copy.deepcopy(good[1])
    wrapped["training"] = ExecCall(marker)  # a valid certificate carrying one hostile object
    return {
        "pickle_dumps_os_system": lambda p: p.write_bytes(pickle.dumps(SystemCall(marker))),
        "pickle_dumps_exec": lambda p: p.write_bytes(pickle.dumps({"format": "ccmcert-certificate",
                                                                   "x": ExecCall(marker)})),
        "pickle_dumps_protocol2": lambda p: p.write_bytes(pickle.dumps(SystemCall(marker), protocol=2)),
        "torch_save_os_system": lambda p: torch.save(SystemCall(marker), p),
        "torch_save_exec_in_certificate": lambda p: torch.save(wrapped, p),
    }


PICKLE_CASES = ["pickle_dumps_os_system", "pickle_dumps_exec", "pickle_dumps_protocol2", "torch_save_os_system",
                "torch_save_exec_in_certificate"]


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
@pytest.mark.parametrize("case", PICKLE_CASES)
def test_code_carrying_pickle_is_refused_and_never_runs(good, tmp_path, case):
    path = tmp_path / f"{case}.pt"
    _pickles(tmp_path, good)[case](path)
    marker = tmp_path / "PWNED_MARKER"
    assert not marker.exists()
    assert_refused(path, [NOT_READABLE])
    assert not marker.exists(), "unpickling ran the payload"
    # also the other entry that opens .pt files
    r = runner.invoke(app, ["grid-bound", str(path)])
    assert r.exit_code == 2 and "Traceback" not in r.output
    assert not marker.exists(), "unpickling ran the payload"


def test_the_payloads_are_live(tmp_path):
    """Control: an unsafe load of the same objects does run them, so 'no marker' above means
    the loader refused them, not that the payload was a dud."""
    marker = tmp_path / "PWNED_MARKER"
    pickle.loads(pickle.dumps(SystemCall(marker)))
    assert marker.exists()
    marker.unlink()
    torch.save(ExecCall(marker), tmp_path / "e.pt")
    torch.load(tmp_path / "e.pt", weights_only=False)
    assert marker.exists()


@pytest.mark.slow
def test_pickle_refusal_is_one_line_in_a_real_process(good, tmp_path):
    path = tmp_path / "evil.pt"
    marker = tmp_path / "PWNED_MARKER"
    path.write_bytes(pickle.dumps(SystemCall(marker)))
    cmd = [sys.executable, "-c", "from ccmcert.cli.cli import main; main()", "verify", str(path)]
    p = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert not marker.exists()
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert len(p.stderr.strip("\n").splitlines()) == 1, p.stderr


# Size limit.

def test_size_limit_refuses_before_reading(good):
    with pytest.raises(ArtifactError, match="over the limit"):
        read_record(good[0], max_bytes=1000)


def test_size_limit_follows_max_bytes(good, monkeypatch):
    monkeypatch.setattr(ccmcert.artifact.artifact, "MAX_BYTES", 1000)
    assert_refused(good[0], ["over the limit", "1000"])


# Library defects found with hostile files: each should be a clean exit 2 (or 1).

def test_optional_field_of_wrong_type(good, tmp_path):
    path = write(tmp_path, mutated(good, lambda r: r.__setitem__("du_L", "abc")))
    assert_refused(path, ["du_L"])


def test_roa_ball_radius_not_a_number(good, tmp_path):
    path = write(tmp_path, mutated(good, lambda r: r["roa"].__setitem__("ball_radius", "abc")))
    code, data = verify_json(path)
    assert code in (1, 2)


def test_absurd_metric_width(good, tmp_path):
    path = write(tmp_path, mutated(good, lambda r: r["metric"].__setitem__(
        "config", {"kind": "neural", "n": 2, "eps": 0.01, "hidden": 10**12, "r": 1})))
    assert_refused(path, ["metric"])


def test_sparse_weight_tensor(good, tmp_path):
    path = write(tmp_path, mutated(good, lambda r: r["controller"]["state"].__setitem__(
        "W_o", r["controller"]["state"]["W_o"].to_sparse())))
    assert_refused(path, ["W_o"])


# --------------------------------------------- 2. altered but well formed

def _state(r, what="controller"):
    return r[what]["state"]


def _scale(key, s):
    return lambda r: _state(r).__setitem__(key, _state(r)[key] * s)


def _rho_both(r, rho=50.0):
    assert "rho: 0.5" in r["system_yaml"]
    r["rho"] = rho
    r["system_yaml"] = r["system_yaml"].replace("rho: 0.5", f"rho: {rho}")


def _enlarge_domain(r):
    d = r["domain"].clone()
    d[:, 0] -= 2.0
    d[:, 1] += 2.0
    r["domain"] = d


def _enlarge_both(r):
    _enlarge_domain(r)
    y = r["system_yaml"]
    assert "theta: [pi/4 - 1.5, pi/4 + 1.5]" in y and "omega: [-4, 4]" in y
    r["system_yaml"] = y.replace("theta: [pi/4 - 1.5, pi/4 + 1.5]", "theta: [pi/4 - 3.5, pi/4 + 3.5]").replace(
        "omega: [-4, 4]", "omega: [-6, 6]")


def _set(key, value):
    return lambda r: r.__setitem__(key, value(r) if callable(value) else value)


def _tree(r):
    return r["proof"]["trees"][0]


def _proof(key, value):
    """A field of the proof's one tree."""
    return lambda r: _tree(r).__setitem__(key, value(_tree(r)))


def _margins(value):
    return lambda r: _tree(r)["margins"].__setitem__("contraction", value(_tree(r)["margins"]["contraction"]))


# name: (mutation, extra verify args, disagreement that must be named, reason substring)
MUTATIONS = {
    "W_o_negated": (_scale("W_o", -1.0), (), "L", None),
    "W_o_times_100": (_scale("W_o", 100.0), (), "L", None),
    "first_layer_times_100": (_scale("weights.0", 100.0), (), "L", None),
    "output_scale_50": (lambda r: r["controller"]["config"].__setitem__("scale", 50.0), (), "L", None),
    "K_sign_flipped": (_scale("K", -1.0), (), "L", None),
    "K_sign_flipped_search": (_scale("K", -1.0), ("--search",), "L", None),
    "K_sign_flipped_falsify": (_scale("K", -1.0), ("--falsify", "2000"), None, None),
    "K_halved": (_scale("K", 0.5), (), "L", None),
    "anchor_off": (lambda r: r["controller"]["config"].__setitem__("anchor", False), (), None, "equilibrium"),
    "rho_50_record_only": (_set("rho", 50.0), (), "rho", None),
    "rho_50_record_and_yaml": (_rho_both, (), "c1", None),
    "rho_50_record_and_yaml_search": (_rho_both, ("--search",), None, None),
    "domain_enlarged_record_only": (_enlarge_domain, (), "domain", None),
    "domain_enlarged_record_and_yaml": (_enlarge_both, (), "c2", None),
    "metric_P_times_10": (lambda r: _state(r, "metric").__setitem__("P", _state(r, "metric")["P"] * 10), (), "L", None),
    "metric_identity": (lambda r: r.__setitem__("metric", {"config": {"kind": "identity", "n": 2}, "state": {}}),
                        (), "L", None),
    "physics_negative_damping": (lambda r: r.__setitem__("system_yaml", r["system_yaml"].replace("c: 0.1", "c: -5")),
                                 (), "c2", None),
    "method_thm2_rho_50": (lambda r: (r.__setitem__("method", "thm2"), r.__setitem__("rho", 50.0)), (), None, None),
    "c2_changed": (_set("c2", lambda r: r["c2"] - 1.0), (), "c2", "c2"),
    "c2_changed_slightly": (_set("c2", lambda r: r["c2"] * (1 + 1e-6)), (), "c2", "c2"),
    "c2_changed_search": (_set("c2", lambda r: r["c2"] - 1.0), ("--search",), "c2", None),
    "c1_changed": (_set("c1", lambda r: r["c1"] * 0.5), (), "c1", None),
    "eta_changed": (_set("eta", lambda r: r["eta"] - 1.0), (), "eta", None),
    "eta_infinite": (_set("eta", math.inf), (), "eta", None),
    "L_changed": (_set("L", lambda r: r["L"] - 1.0), (), "L", None),
    "du_U_changed": (_set("du_U", lambda r: r["du_U"] * 0.5), (), "du_U", None),
    "roa_radius_inflated": (lambda r: r["roa"].__setitem__("ball_radius", 10.0), (), "roa", None),
    "roa_removed": (_set("roa", None), (), "roa", None),
    "margins_all_shifted": (_margins(lambda m: m - 0.5), (), None, "proof.margins"),
    "margin_one_leaf": (_margins(lambda m: torch.cat([m[:1] - 100.0, m[1:]])), (), None, "proof.margins"),
    "margins_truncated": (_margins(lambda m: m[:-1]), (), None, "proof.margins"),
    "margins_nan": (_margins(lambda m: torch.full_like(m, math.nan)), (), None, "proof.margins"),
    "margins_of_another_obligation": (lambda r: _tree(r).__setitem__("margins", {"invariance": _tree(r)["margins"]["contraction"]}),
                                      (), None, "contraction"),
    "margins_of_an_unknown_obligation_too": (lambda r: _tree(r)["margins"].__setitem__("invariance", _tree(r)["margins"]["contraction"]),
                                             (), None, "does not have: 'invariance'"),
    "proof_tree_with_an_unknown_entry": (lambda r: _tree(r).__setitem__("note", torch.zeros(1)), (), None, "unknown entry"),
    "proof_with_an_unknown_entry": (lambda r: r["proof"].__setitem__("note", 1), (), None, "unknown entry"),
    "roa_with_an_unknown_field": (lambda r: r["roa"].__setitem__("invariant_set", [1.0]), (), "roa ('invariant_set'", None),
    "proof_top_claims_two_roots": (lambda r: r["proof"]["top"].update(bits=torch.tensor([128, 0], dtype=torch.uint8), n_bits=3,
                                                                      dims=torch.tensor([0], dtype=torch.uint8)),
                                   (), None, "roots"),
    "proof_second_tree_for_one_root": (lambda r: r["proof"]["trees"].append(r["proof"]["trees"][0]), (), None, "roots"),
    "proof_trees_not_a_list": (lambda r: r["proof"].__setitem__("trees", {"0": _tree(r)}), (), None, "malformed"),
    "proof_top_missing": (lambda r: r["proof"].pop("top"), (), None, "malformed"),
    "proof_bits_empty": (_proof("bits", lambda p: p["bits"][:0]), (), None, "malformed"),
    "proof_n_bits_truncated": (_proof("n_bits", lambda p: p["n_bits"] - 2), (), None, "malformed"),
    "proof_bits_not_a_tensor": (_proof("bits", lambda p: p["bits"].tolist()), (), None, "malformed"),
    "proof_n_bits_not_int": (_proof("n_bits", lambda p: "seven"), (), None, "malformed"),
    "proof_removed": (_set("proof", None), (), None, "no proof"),
    "metric_eps_negative": (lambda r: r["metric"]["config"].__setitem__("eps", -10.0), (), None, None),
}
XFAIL_MUTATIONS: dict = {}


@pytest.mark.parametrize("case", [
    pytest.param(c, marks=[pytest.mark.xfail(strict=True, reason=XFAIL_MUTATIONS[c])] if c in XFAIL_MUTATIONS else [])
    for c in MUTATIONS])
def test_altered_certificate_is_not_certified(good, tmp_path, case):
    f, extra, disagree, reason = MUTATIONS[case]
    path = write(tmp_path, mutated(good, f))
    data = assert_not_certified(path, *extra, disagree=disagree, reason=reason,
                                allow_refusal=(case == "metric_eps_negative"))
    if case == "K_sign_flipped_falsify":
        assert data["verdict"] == "FALSIFIED"


def test_metric_eps_negative_is_refused(good, tmp_path):
    path = write(tmp_path, mutated(good, lambda r: r["metric"]["config"].__setitem__("eps", -10.0)))
    assert_refused(path, ["metric.config.eps", "-10"])


def test_every_single_proof_bit_flip_is_caught(good, tmp_path):
    """Flip each meaningful bit of the split tree in turn (padding bits carry nothing)."""
    n_bits = int(good[1]["proof"]["trees"][0]["n_bits"])
    for i in range(n_bits):
        def flip(r, i=i):
            b = _tree(r)["bits"].clone()
            b[i // 8] ^= 0x80 >> (i % 8)
            _tree(r)["bits"] = b
        path = write(tmp_path, mutated(good, flip), name=f"flip{i}.pt")
        assert_not_certified(path)


# A counterexample is a proven statement about the claim of the embedded system: an edited
# domain or rate must not turn into a FALSIFIED at a point or rate the system never claimed.
def _widen_with_counterexample(r):
    _enlarge_domain(r)
    r["verdict"]["counterexample"] = (r["domain"][:, 1] - 1e-3).tolist()


def _counterexample_outside(r):
    r["verdict"]["verdict"] = "FALSIFIED"
    r["verdict"]["counterexample"] = (r["domain"][:, 1] + 1.0).tolist()


@pytest.mark.parametrize("mutation,extra,disagree", [
    (_widen_with_counterexample, (), "domain"),
    (_enlarge_domain, ("--falsify", "1000"), "domain"),
    (_set("rho", 100.0), ("--falsify", "1000"), "rho"),
    (_counterexample_outside, (), "verdict.counterexample"),
])
def test_an_edited_claim_is_never_falsified_or_certified(good, tmp_path, mutation, extra, disagree):
    data = assert_not_certified(write(tmp_path, mutated(good, mutation)), *extra, disagree=disagree)
    assert data["verdict"] == "UNKNOWN", data["report"]["reason"]
