"""Broken system files: every one is refused with exit code 2 and ONE line on stderr
that names the file, the key and the bad value, never a traceback (unless --debug).

Each file in tests/bad/systems/ is a small variation of systems/pendulum.yaml. The
table below is run through `ccmcert.model.spec.load_system` (SpecError naming file, key,
value) and through the CLI (`train` and `grid-bound`: exit 2, one line, no traceback).

"""

from __future__ import annotations

import inspect
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from ccmcert.cli.cli import app
from ccmcert.errors import SpecError
from ccmcert.model.spec import load_system

ROOT = Path(__file__).resolve().parents[1]
BAD = ROOT / "tests" / "bad" / "systems"
PENDULUM = ROOT / "systems" / "pendulum.yaml"
MAX_MESSAGE = 4000  # a one-line message longer than this is not a usable message

# click < 8.2 mixes stderr into stdout unless asked not to; 8.2+ always keeps result.stderr apart
runner = CliRunner(mix_stderr=False) if "mix_stderr" in inspect.signature(CliRunner.__init__).parameters \
    else CliRunner()

# (file, substrings the message must contain besides the path, {where: xfail reason})
# where: "spec" (load_system), "train", "grid-bound" (the CLI commands).
CASES = [
    ("yaml_syntax.yaml", ["(yaml)", "YAML syntax error", "line 4"], {}),
    ("unknown_top_key.yaml", ["frobnicate", "unknown key"], {}),
    ("unknown_certificate_key.yaml", ["certificate.rh0", "unknown key"], {}),
    ("unknown_controller_key.yaml", ["controller.hiden", "unknown key"], {}),
    ("unknown_train_key.yaml", ["train.stpes", "unknown key"], {}),
    ("missing_f.yaml", ["f:", "missing"], {}),
    ("missing_domain.yaml", ["domain", "missing"], {}),
    ("missing_equilibrium.yaml", ["equilibrium", "missing"], {}),
    ("missing_states.yaml", ["states", "missing"], {}),
    ("unknown_symbol.yaml", ["f[1]", "'phi'"], {}),
    ("import_payload.yaml", ["f[0]", "__import__('os').system", "not allowed"], {}),
    ("attribute_real.yaml", ["f[0]", "theta.real", "attribute"], {}),
    ("attribute_dunder_class.yaml", ["f[0]", "().__class__", "attribute"], {}),
    ("function_abs.yaml", ["f[0]", "'abs'", "not allowed"], {}),
    ("function_eval.yaml", ["f[0]", "'eval'", "not allowed"], {}),
    ("parameter_interval_inverted.yaml", ["parameters.m", "inverted", "[0.16, 0.14]"], {}),
    ("parameter_unknown_key.yaml", ["parameters.m.nominl", "unknown key", "range, nominal"], {}),
    ("parameter_nominal_outside.yaml", ["parameters.m.nominal", "0.2", "outside"], {}),
    ("parameter_uses_uncertain.yaml", ["parameters.I", "m*l**2", "uncertain parameter m"], {}),
    ("parameter_interval_not_pair.yaml", ["parameters.m", "[lo, hi]", "[0.14]"], {}),
    ("input_bound_uses_uncertain.yaml", ["input_bounds.tau", "-6*m", "uncertain parameter m"], {}),
    ("disturbance_uses_uncertain.yaml", ["disturbance.matrix[1][0]", "1/m", "uncertain parameter m"], {}),
    ("disturbance_wrong_shape.yaml", ["disturbance.matrix", "2 rows", "[[0], [1], [1]]"], {}),
    ("disturbance_negative_bound.yaml", ["disturbance.bound", "non-negative", "-0.1"], {}),
    ("disturbance_unknown_key.yaml", ["disturbance.gain", "unknown key"], {}),
    ("disturbance_missing_bound.yaml", ["disturbance.bound", "missing"], {}),
    ("g_rank_deficient_at_x_star.yaml", ["g:", "rank 0 < 1", "full column rank"], {}),
    ("thm2_with_g_of_x.yaml", ["certificate.method", "constant g"], {}),
    ("f_wrong_rows.yaml", ["f:", "3 entries", "2 states"], {}),
    ("g_wrong_rows.yaml", ["g:", "2 rows", "[[0], ['1/(m*l**2)'], [1]]"], {}),
    ("g_row_wrong_entries.yaml", ["g[1]", "1 entries", "['1/(m*l**2)', 1]"], {}),
    ("equilibrium_wrong_length.yaml", ["equilibrium.x", "2 values", "['pi/4', 0, 0]"], {}),
    ("parameter_nan.yaml", ["parameters.c", "nan", "not finite"], {}),
    ("parameter_inf.yaml", ["parameters.c", "inf", "not finite"], {}),
    ("domain_empty.yaml", ["domain.theta", "[1.0, 1.0]"], {}),
    ("domain_inverted.yaml", ["domain.theta", "[2.0, 1.0]"], {}),
    ("not_an_equilibrium.yaml", ["equilibrium", "[1.0, 0.5]", "not an equilibrium"], {}),
    ("equilibrium_outside_domain.yaml", ["equilibrium.x", "[3.0, 0.0]", "outside the domain"], {}),
    ("method_foo.yaml", ["certificate.method", "'foo'", "box, thm2"], {}),
    ("rho_negative.yaml", ["certificate.rho", "-0.5", "positive"], {}),
    ("hidden_not_integer.yaml", ["controller.hidden", "32.5"], {}),
    (None, ["(file)", "cannot read"], {}),                      # a directory (tests/bad/systems itself)
    ("does_not_exist.yaml", ["(file)", "no such file"], {}),    # a nonexistent path
    # beyond the brief
    ("yaml_python_tag.yaml", ["(yaml)", "python/object/apply:os.system"], {}),
    ("top_level_list.yaml", ["(top level)", "list"], {}),
    ("duplicate_state.yaml", ["states[1]", "duplicate", "'theta'"], {}),
    ("g_rank_deficient.yaml", ["g:", "rank 0"], {}),
    ("rho_nan.yaml", ["certificate.rho", "nan"], {}),
    ("domain_nan.yaml", ["domain.omega", "nan"], {}),
    ("not_utf8.yaml", ["(file)", "cannot read", "utf-8"], {}),
    ("deep_expression.yaml", ["f[0]"], {}),
    ("key_with_newline.yaml", ["frob", "unknown key"], {}),
    ("yaml_alias_bomb.yaml", ["f[0]", "[[1, 1, 1"], {}),
    ("lqr_Q_not_numbers.yaml", ["controller.lqr.Q", "abc"],
     {}),
    ("lqr_Q_wrong_size.yaml", ["controller.lqr.Q", "[1, 2, 3]"],
     {}),
    ("hidden_absurd_width.yaml", ["controller.hidden", "1000000000000000"],
     {}),
    # actuator limits (issue 13)
    ("input_bounds_unknown_input.yaml", ["input_bounds.torque", "unknown input", "tau"], {}),
    ("input_bounds_inverted.yaml", ["input_bounds.tau", "[2.0, -2.0]", "inverted"], {}),
    ("input_bounds_empty.yaml", ["input_bounds.tau", "[1.0, 1.0]", "empty"], {}),
    ("input_bounds_inf.yaml", ["input_bounds.tau", "-inf", "not a finite number"], {}),
    ("input_bounds_ustar_outside.yaml", ["input_bounds.tau", "u* = 0.520254", "[-1.0, 0.3]", "strictly inside"], {}),
    ("input_bounds_not_pair.yaml", ["input_bounds.tau", "[lo, hi]", "got 6"], {}),
]


def _path(name: str | None) -> Path:
    return BAD if name is None else BAD / name


def _params(where: str):
    out = []
    for name, subs, bugs in CASES:
        marks = [pytest.mark.xfail(strict=True, reason=bugs[where])] if where in bugs else []
        out.append(pytest.param(name, subs, marks=marks, id=name or "a_directory"))
    return out


@pytest.fixture(autouse=True)
def _in_tmp_cwd(tmp_path, monkeypatch):
    """Run every case in an empty cwd; no payload may leave a file there."""
    monkeypatch.chdir(tmp_path)
    yield
    assert not (tmp_path / "PWNED").exists(), "a payload in a system file was executed"
    assert sorted(p.name for p in tmp_path.iterdir()) == [], "a refused input left files behind"


def assert_clean_error(result, path: Path, subs: list[str]) -> str:
    """Exit 2, nothing on stdout, exactly one line on stderr naming the file and the
    substrings, no traceback."""
    assert "Traceback" not in result.output, result.output[-3000:]
    assert isinstance(result.exception, SystemExit), repr(result.exception)
    assert result.exit_code == 2, (result.exit_code, result.output[-3000:])
    assert result.stdout == "", result.stdout[-3000:]
    lines = result.stderr.strip("\n").splitlines()
    assert len(lines) == 1, result.stderr[:3000]
    line = lines[0]
    assert len(line) < MAX_MESSAGE, f"{len(line)} characters: {line[:300]}..."
    assert str(path) in line, line
    for s in subs:
        assert s in line, (s, line)
    return line


def test_the_table_covers_every_fixture_file():
    named = {name for name, _, _ in CASES if name}
    assert {p.name for p in BAD.glob("*.yaml")} <= named
    assert {n for n in named if (BAD / n).exists()} == named - {"does_not_exist.yaml"}


def test_the_unbroken_pendulum_loads():
    """Control: the file every fixture is a variation of is valid."""
    spec = load_system(PENDULUM)
    assert spec.n == 2 and spec.m == 1


@pytest.mark.parametrize("name, subs", _params("spec"))
def test_load_system_raises_spec_error(name, subs):
    path = _path(name)
    with pytest.raises(SpecError) as info:
        load_system(path)
    msg = str(info.value)
    assert "\n" not in msg.strip(), msg[:3000]
    assert len(msg) < MAX_MESSAGE, f"{len(msg)} characters: {msg[:300]}..."
    assert str(path) in msg and info.value.path == str(path)
    for s in subs:
        assert s in msg, (s, msg)


@pytest.mark.parametrize("name, subs", _params("train"))
def test_cli_train_refuses(name, subs):
    path = _path(name)
    result = runner.invoke(app, ["train", str(path), "-o", "out.pt"])
    assert_clean_error(result, path, subs)


@pytest.mark.parametrize("name, subs", _params("grid-bound"))
def test_cli_grid_bound_refuses(name, subs):
    path = _path(name)
    result = runner.invoke(app, ["grid-bound", str(path), "--resolution", "5"])
    assert_clean_error(result, path, subs)


def test_debug_shows_the_traceback():
    path = BAD / "method_foo.yaml"
    result = runner.invoke(app, ["--debug", "train", str(path)])
    assert isinstance(result.exception, SpecError), repr(result.exception)
    assert result.exit_code != 0
    assert "certificate.method" in str(result.exception)
    # and without --debug (the flag does not stick between invocations) it is clean again
    assert_clean_error(runner.invoke(app, ["train", str(path)]), path, ["certificate.method"])


@pytest.mark.slow
def test_payload_refused_in_a_real_process(tmp_path):
    """The console entry point, real stdout/stderr and exit code: the __import__ payload
    is refused (exit 2, one line) and never runs."""
    path = BAD / "import_payload.yaml"
    cmd = [sys.executable, "-c", "from ccmcert.cli.cli import main; main()", "train", str(path)]
    p = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert p.returncode == 2, (p.returncode, p.stderr[-2000:])
    assert "Traceback" not in p.stderr and p.stdout == ""
    lines = p.stderr.strip("\n").splitlines()
    assert len(lines) == 1 and str(path) in lines[0] and "f[0]" in lines[0], p.stderr
    assert not (tmp_path / "PWNED").exists()


# ------------------------------------------------------------ bad options

OPTION_CASES = [
    pytest.param(["train", str(PENDULUM), "--rho", "-1"], ["--rho", "-1"], id="train-rho-negative"),
    pytest.param(["train", str(PENDULUM), "--rho", "nan"], ["--rho", "nan"], id="train-rho-nan"),
    pytest.param(["train", str(PENDULUM), "--method", "foo"], ["--method", "'foo'"], id="train-method-foo"),
    pytest.param(["grid-bound", str(PENDULUM), "--resolution", "1"], ["--resolution", "1"], id="grid-resolution-1"),
    pytest.param(["grid-bound", str(PENDULUM), "--resolution", "5", "--rho", "-1"], ["rho", "-1"],
                 id="grid-rho-negative"),
    pytest.param(["train", str(PENDULUM), "--time-limit", "-5"], ["--time-limit", "-5"], id="train-time-limit-negative"),
]


@pytest.mark.parametrize("args, subs", OPTION_CASES)
def test_bad_option_values(args, subs):
    result = runner.invoke(app, args)
    assert "Traceback" not in result.output
    assert result.exit_code == 2, (result.exit_code, result.output[-2000:])
    lines = result.stderr.strip("\n").splitlines()
    assert len(lines) == 1, result.stderr
    for s in subs:
        assert s in lines[0], (s, lines[0])
