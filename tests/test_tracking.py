"""`ccmcert track`: the tracking tube of a certificate, on a linear plant whose certified controller
is linear (so the tracking error is known in closed form), with references that are feasible,
infeasible (a known residual), leave X or the input limits at known times, and broken files."""

from __future__ import annotations

import json
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from scipy.linalg import expm
from typer.testing import CliRunner

from ccmcert.artifact import artifact
from ccmcert.cli.cli import app
from ccmcert.errors import SpecError
from ccmcert.model.metric_neural import NeuralMetric
from ccmcert.model.spec import load_system
from ccmcert.track.reference import loads_reference
from ccmcert.track.tracking import CERTIFIED, NOT_CERTIFIED, TrackOptions, load_reference, track, why_not_applicable

from problems import trained

ROOT = Path(__file__).resolve().parents[1]
LINEAR = ROOT / "tests" / "systems" / "linear2.yaml"
D = torch.float64
runner = CliRunner()


@pytest.fixture(scope="module")
def cert_path(tmp_path_factory) -> Path:
    return trained(LINEAR, tmp_path_factory.mktemp("cert"))


@pytest.fixture(scope="module")
def cert(cert_path):
    c = artifact.load_certificate(cert_path)
    x = torch.randn(50, 2, dtype=D)
    with torch.no_grad():  # the certified controller is the LQR gain alone (linear_first): pi(x) = -K x
        assert torch.allclose(c.controller(x), -x @ c.controller.K.T, atol=1e-12)
    return c


def _ref(cert, text: str, tmp_path: Path | None = None):
    return loads_reference(text, cert.system, "ref.yaml")


SWING = """
name: swing
system: linear2
t: [0, 6]
parameters: {a: 0.5, w: 1.5}
let:
  p_d: a*sin(w*t)
  v_d: {derivative: p_d}
x: {p: p_d, v: v_d}
u: solve
"""


def _M(cert):
    return cert.metric.fixed().detach().numpy()


def _m_norm(M, d):
    return np.sqrt(np.einsum("...i,ij,...j->...", d, M, d))


def test_feasible_reference_is_tracked_within_the_tube_in_closed_form(cert):
    ref = _ref(cert, SWING)
    res = track(cert, ref)
    assert res.verdict == CERTIFIED, res.reason
    assert res.r0 > 0 and res.residual < 1e-6 and res.state_margin.value >= 0
    # the error of the linear loop is exp((A - B K) t) delta0, exactly
    K = cert.controller.K.numpy()
    A_cl = np.array([[0.0, 1.0], [0.0, -0.5]]) - np.array([[0.0], [1.0]]) @ K
    M = _M(cert)
    L = np.linalg.cholesky(M)
    rng = np.random.default_rng(0)
    z = rng.normal(size=(200, 2))
    delta0 = np.linalg.solve(L.T, (z / np.linalg.norm(z, axis=1, keepdims=True)).T).T * res.r0  # |d0|_M = r0
    for t in np.linspace(0, 6, 61):
        err = _m_norm(M, delta0 @ expm(A_cl * t).T)
        assert err.max() <= float(res.radius(torch.tensor([t]))[0]) * (1 + 1e-9)


def test_largest_initial_error_is_the_room_along_the_reference(cert):
    """With no residual r(t) = exp(-rho t) r0, so r0 is min_t exp(rho t) dist_M(x_d(t), boundary of X)."""
    ref = _ref(cert, SWING)
    res = track(cert, ref, TrackOptions(verify=False))
    M = _M(cert)
    s = np.sqrt(np.diag(np.linalg.inv(M)))
    t = np.linspace(0, 6, 200_001)
    xd = np.stack([0.5 * np.sin(1.5 * t), 0.75 * np.cos(1.5 * t)], -1)
    room = np.min(np.minimum(xd + 2, 2 - xd) / s, -1)
    # the input limits (+-6) may bind first; the tube's bound of |K delta| is sum_i |K_i| s_i r
    K = cert.controller.K.numpy()[0]
    ud = -0.5 * 2.25 * np.sin(1.5 * t) + 0.5 * 0.75 * np.cos(1.5 * t)
    u_room = (6 - np.abs(ud)) / np.sum(np.abs(K) * s)
    best = np.min(np.minimum(room, u_room) * np.exp(cert.rho * t))
    assert res.r0 <= best * (1 + 1e-9)
    assert res.r0 >= best * (1 - 2e-3)


def test_infeasible_reference_has_its_residual_as_offset(cert):
    """x_d = (eps sin t, 0): e = (eps cos t, 0), so sup |e|_M = eps sqrt(M_11) (at t = 0)."""
    eps = 0.01
    ref = _ref(cert, f"name: offset\nt: [0, 5]\nx: {{p: {eps}*sin(t), v: 0}}\nu: solve\n")
    res = track(cert, ref, TrackOptions(verify=False))
    want = eps * math.sqrt(_M(cert)[0, 0])
    assert want <= res.residual <= want * (1 + 1e-3)
    assert res.offset == pytest.approx(want / cert.rho, rel=2e-3) and res.offset >= res.residual / cert.rho
    assert res.verdict == CERTIFIED, res.reason
    # the true error (linear, driven by -e) stays within the bound from the tube's edge
    K = cert.controller.K.numpy()
    A_cl = np.array([[0.0, 1.0], [0.0, -0.5]]) - np.array([[0.0], [1.0]]) @ K
    M, h = _M(cert), 1e-3
    d = np.linalg.solve(np.linalg.cholesky(M).T, np.array([1.0, 0.0])) * res.r0
    rhs = lambda t, d: A_cl @ d - np.array([eps * math.cos(t), 0.0])
    for k in range(5000):
        t = k * h
        k1 = rhs(t, d); k2 = rhs(t + h / 2, d + h / 2 * k1); k3 = rhs(t + h / 2, d + h / 2 * k2); k4 = rhs(t + h, d + h * k3)
        d = d + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        assert _m_norm(M, d) <= float(res.radius(torch.tensor([t + h]))[0]) * (1 + 1e-6)


def test_reference_that_leaves_x_is_refused_at_the_time_it_leaves(cert):
    ref = _ref(cert, "name: away\nt: [0, 10]\nx: {p: 0.5*t - 1, v: 0.5}\nu: solve\n")
    res = track(cert, ref, TrackOptions(verify=False))
    assert res.verdict == NOT_CERTIFIED
    assert "leaves X" in res.reason and "p upper bound" in res.reason
    t = float(res.reason.split("t = ")[1].split()[0])
    assert 6 - 10 / 512 - 1e-9 <= t <= 6  # p_d = 2 at t = 6, within one segment


def test_input_limits_bind_where_u_d_is_largest(cert):
    """p_d = a sin(w t): u_d = p_d'' + 0.5 p_d' has amplitude a w sqrt(w^2 + 1/4) > 6 = the limit."""
    a, w = 0.05, 11.0
    ref = _ref(cert, f"name: fast\nt: [0, 1]\nlet: {{p_d: {a}*sin({w}*t), v_d: {{derivative: p_d}}}}\n"
                     "x: [p_d, v_d]\nu: solve\n")
    res = track(cert, ref, TrackOptions(verify=False))
    assert res.verdict == NOT_CERTIFIED and "input margin is negative" in res.reason
    t = float(res.reason.split("t = ")[1].split()[0])
    ud = lambda t: -a * w * w * np.sin(w * t) + 0.5 * a * w * np.cos(w * t)
    ts = np.linspace(0, 1, 100_001)
    first = ts[np.argmax(np.abs(ud(ts)) > 6.0)]  # u_d itself first passes the limit here
    assert first - 1 / 512 - 1e-9 <= t <= first and res.input_margin.value < 0


def test_a_reference_across_atan2s_cut_is_refused_where_it_jumps(cert):
    """atan2(sin t, cos t) = t jumps from pi to -pi at t = pi, where CasADi's derivative (1) does
    not: the segments that may meet the cut fail closed."""
    ref = _ref(cert, "name: wrap\nt: [0, 6]\nx: {p: \"0.1*atan2(sin(t), cos(t))\", v: 0.1}\nu: solve\n")
    res = track(cert, ref, TrackOptions(verify=False))
    assert res.verdict == NOT_CERTIFIED and "not finite near t = 3.1" in res.reason


def test_enclosures_contain_the_reference_and_its_residual(cert):
    ref = _ref(cert, SWING)
    seg = ref.enclose(ref.initial(64))
    gen = torch.Generator().manual_seed(0)
    for _ in range(20):
        t = seg.lo + torch.rand(seg.lo.shape, generator=gen, dtype=D) * (seg.hi - seg.lo)
        x, u = ref.at(t)
        e = ref.programs["e"](t[:, None])[..., 0]
        for v, enc in ((x, seg.x), (u, seg.u), (e, seg.e)):
            assert bool(((enc.lo <= v) & (v <= enc.hi)).all())


def test_sampled_reference_is_the_interpolant_and_its_residual_is_enclosed(cert, tmp_path):
    ref = _ref(cert, SWING)
    t = torch.linspace(0, 6, 301, dtype=D)
    x, u = ref.at(t)
    rows = ["v,u,t,p"] + [f"{x[i, 1].item()!r},{u[i, 0].item()!r},{t[i].item()!r},{x[i, 0].item()!r}" for i in range(301)]
    csv_path = tmp_path / "swing.csv"
    csv_path.write_text("\n".join(rows) + "\n")
    sampled = load_reference(csv_path, cert.system)
    res = track(cert, sampled, TrackOptions(verify=False))
    assert res.verdict == CERTIFIED, res.reason
    # the interpolant's residual slope - A x - B u, sampled along each piece (largest at its ends)
    M = _M(cert)
    xs, us = x.numpy(), u.numpy()[:, 0]
    slope = (xs[1:] - xs[:-1]) / 0.02
    worst = 0.0
    for lam in np.linspace(0, 1, 9):
        xm, um = xs[:-1] + lam * (xs[1:] - xs[:-1]), us[:-1] + lam * (us[1:] - us[:-1])
        e = slope - np.stack([xm[:, 1], -0.5 * xm[:, 1] + um], -1)
        worst = max(worst, _m_norm(M, e).max())
    assert worst <= res.residual <= 1.05 * worst


@pytest.mark.parametrize("text, key", [
    ("name: a\nt: [0, 1]\nx: {p: t}\nu: solve\n", "x"),                                   # a state missing
    ("name: a\nt: [0, 1]\nx: {p: t, v: 1, w: 0}\nu: solve\n", "x.w"),                     # unknown state
    ("name: a\nt: [0, 1]\nx: {p: erf(t), v: 1}\nu: solve\n", "x.p"),                      # not a function of the language
    ("name: a\nt: [1, 0]\nx: {p: t, v: 1}\nu: solve\n", "t"),                              # empty span
    ("name: a\nsystem: pendulum\nt: [0, 1]\nx: {p: t, v: 1}\nu: solve\n", "system"),      # another system's
    ("name: a\nt: [0, 1]\nlet: {q: {derivative: z}}\nx: {p: t, v: 1}\nu: solve\n", "let.q.derivative"),
    ("name: a\nt: [0, 1]\nlet: {sin: t}\nx: {p: t, v: 1}\nu: solve\n", "let.sin"),        # a function's name
    ("name: a\nt: [0, 1]\nx: {p: t, v: 1}\nu: solve\nextra: 1\n", "extra"),
    ("name: a\nt: [0, 1]\nx: {p: __import__('os'), v: 1}\nu: solve\n", "x.p"),           # never evaluated
])
def test_broken_references_name_the_key(cert, text, key):
    with pytest.raises(SpecError) as exc:
        _ref(cert, text)
    assert f": {key}:" in str(exc.value)


@pytest.mark.parametrize("rows, where", [
    (["t,p,v,u", "0,0,0,0", "0,1,0,0"], "line 3"),      # times not increasing
    (["t,p,u", "0,0,0", "1,0,0"], "(header)"),          # a state missing
    (["t,p,v,u", "0,0,0,0", "1,x,0,0"], "line 3"),      # not a number
])
def test_broken_samples_name_the_line(cert, tmp_path, rows, where):
    path = tmp_path / "bad.csv"
    path.write_text("\n".join(rows) + "\n")
    with pytest.raises(SpecError) as exc:
        load_reference(path, cert.system)
    assert where in str(exc.value)


def test_g_of_x_and_state_dependent_metrics_are_refused_with_the_reason(cert):
    spec = load_system(ROOT / "tests" / "systems" / "g_depends_on_x.yaml")
    assert "g depends on the state" in why_not_applicable(SimpleNamespace(system=spec, metric=cert.metric))
    lin = cert.system
    exact = NeuralMetric(2, torch.tensor([[1.0], [0.0]], dtype=D), torch.zeros(2, dtype=D))
    assert "varies with x" in why_not_applicable(SimpleNamespace(system=lin, metric=exact))
    tilted = NeuralMetric(2, torch.tensor([[0.8], [0.6]], dtype=D), torch.zeros(2, dtype=D))
    assert "varies along g" in why_not_applicable(SimpleNamespace(system=lin, metric=tilted))
    assert why_not_applicable(cert) is None


def test_tampered_certificate_is_not_tracked(cert_path, tmp_path):
    rec = artifact.read_record(cert_path)
    state = dict(rec.controller["state"])
    state["K"] = state["K"] * 0.5
    out = tmp_path / "tampered.pt"
    artifact.save(rec.replace(controller={**rec.controller, "state": state}), out)
    cert = artifact.load_certificate(out)
    res = track(cert, _ref(cert, SWING))
    assert res.verdict == NOT_CERTIFIED and "certificate itself is not certified" in res.reason


def test_cli_exit_codes_and_json(cert_path, tmp_path):
    good, away = tmp_path / "swing.yaml", tmp_path / "away.yaml"
    good.write_text(SWING)
    away.write_text("name: away\nt: [0, 10]\nx: {p: 0.5*t - 1, v: 0.5}\nu: solve\n")
    r = runner.invoke(app, ["track", str(cert_path), str(good), "--json"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    assert d["verdict"] == CERTIFIED and d["certified"] and d["r0"] > 0 and d["certificate"]["verdict"] == "CERTIFIED"
    r = runner.invoke(app, ["track", str(cert_path), str(away)])
    assert r.exit_code == 1 and "leaves X" in r.output
    r = runner.invoke(app, ["track", str(cert_path), str(tmp_path / "missing.yaml")])
    assert r.exit_code == 2 and "no such file" in r.output
    r = runner.invoke(app, ["track", str(cert_path), str(good), "--r0", "-1"])
    assert r.exit_code == 2


def test_simulate_reference_stays_in_the_tube_and_draws_it(cert_path, tmp_path):
    ref = tmp_path / "swing.yaml"
    ref.write_text(SWING + "path: [p, v]\n")
    fig = tmp_path / "swing.png"
    r = runner.invoke(app, ["simulate", str(cert_path), "--reference", str(ref), "--n", "20", "-o", str(fig), "--json"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    assert d["run"]["ok"] and d["run"]["starts"] == 20 and d["run"]["worst_ratio"] <= 1.0 + 1e-6
    assert d["tube"]["verdict"] == CERTIFIED and fig.stat().st_size > 10_000


def test_the_rollout_check_catches_a_tube_that_is_too_tight(cert):
    """A claimed rate far above the true one: the starts on the tube's edge break it."""
    import dataclasses
    from ccmcert.sim.tracked import simulate_tracking
    ref = _ref(cert, SWING)
    tube = track(cert, ref, TrackOptions(verify=False))
    wrong = dataclasses.replace(tube, rho=50.0)
    # the too-tight tube breaks within 0.02 s (the same starts break on [0, 6]): its rollouts need 1 s
    first_second = _ref(cert, SWING.replace("t: [0, 6]", "t: [0, 1]"))
    run = simulate_tracking(cert, first_second, wrong, n=10, seed=1)
    assert not run.ok and len(run.broke_bound) >= 5
    assert simulate_tracking(cert, ref, tube, n=10, seed=1).ok


SHIPPED = {  # reference -> verdict on the shipped certificate of its system (docs/results.md)
    "quadrotor_hcd/hover": CERTIFIED, "quadrotor_hcd/spiral": CERTIFIED, "quadrotor_hcd/figure8": CERTIFIED,
    "quadrotor_hcd/trefoil": CERTIFIED, "quadrotor_hcd/figure8_heading": NOT_CERTIFIED,
    "pendulum/swing": CERTIFIED, "pvtol/figure8": CERTIFIED,
}


@pytest.fixture(scope="module")
def shipped_certificate():
    """system -> its shipped certificate, verified once (track's own `verify` would re-check the same
    file for each of its references: five times for quadrotor_hcd)."""
    from ccmcert.artifact.verify import verify_certificate

    done = {}

    def get(system: str):
        if system not in done:
            cert = artifact.load_certificate(ROOT / "certificates" / f"{system}.pt")
            checked = verify_certificate(cert)
            assert checked.report.certified, checked.report.reason
            done[system] = cert
        return done[system]
    return get


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(SHIPPED))
def test_shipped_references_on_the_shipped_certificates(name, shipped_certificate):
    system = name.split("/")[0]
    cert = shipped_certificate(system)  # verified: track need not re-check it
    res = track(cert, load_reference(ROOT / "references" / f"{name}.yaml", cert.system), TrackOptions(verify=False))
    assert res.verdict == SHIPPED[name], res.reason
    if res.certified:
        assert res.r0 > 0 and res.offset < 1e-2 * res.r0  # the residual is a small share of the tube
    else:
        assert "leaves X at t = 3.7" in res.reason and "psi lower bound" in res.reason


@pytest.fixture(scope="module")
def uncertain(tmp_path_factory):
    """linear2 with c in [0.4, 0.6] (nominal 0.5) and a disturbance E = (0, 1), |w| <= 0.01."""
    return artifact.load_certificate(trained(ROOT / "tests" / "systems" / "linear2_uncertain.yaml",
                                              tmp_path_factory.mktemp("cert")))


def test_uncertain_parameters_and_disturbances_add_their_known_terms(uncertain):
    """u: solve takes the nominal c = 0.5, so e = (0, (c - 0.5) v_d) over the box c in [0.4, 0.6]:
    sup |e|_M = 0.1 a sqrt(M_22) (v_d = a cos t reaches a); the disturbance adds sqrt(M_22) 0.01."""
    a = 0.5
    ref = loads_reference(f"name: circle\nt: [0, 7]\nx: {{p: {a}*sin(t), v: {a}*cos(t)}}\nu: solve\n",
                          uncertain.system, "circle.yaml")
    res = track(uncertain, ref, TrackOptions(verify=False))
    M = _M(uncertain)
    want = 0.1 * a * math.sqrt(M[1, 1])
    assert want <= res.residual <= want * (1 + 1e-3)
    assert res.disturbance == pytest.approx(0.01 * math.sqrt(M[1, 1]), rel=1e-9) and res.disturbance >= 0.01 * math.sqrt(M[1, 1])
    assert res.offset >= (res.residual + res.disturbance) / uncertain.rho
    assert res.verdict == CERTIFIED, res.reason


def test_a_jump_made_by_sign_is_refused_and_a_pulse_is_enclosed(cert):
    """CasADi writes sqrt(y**2) as |y| and its derivative as sign(y), which it differentiates to 0
    across the jump (an independent review's counterexamples): x_d with a step is refused, and a
    residual pulse is enclosed by interval arithmetic, not by the mean-value form."""
    step = ("name: step\nt: [0, 5.12]\nlet: {k0: sqrt((t-1.0037)**2), st: {derivative: k0}}\n"
            "x: {p: 0.2*st, v: 0}\nu: solve\n")
    with pytest.raises(SpecError, match="sign"):
        _ref(cert, step)
    a, b, c = 1.0001, 1.0049, 40.0  # p_d = c (|t - a| - |t - b| + (b - a)) / 2: a ramp of slope c on [a, b]
    expr = f"{c}*(sqrt((t-{a})**2) - sqrt((t-{b})**2) + {b - a})/2"
    pulse = f"name: pulse\nt: [0, 2]\nx: {{p: '{expr}', v: 0}}\nu: solve\n"
    res = track(cert, _ref(cert, pulse), TrackOptions(verify=False))
    assert res.residual >= c * math.sqrt(_M(cert)[0, 0]) * (1 - 1e-9)  # e_1 = p_d' - v_d = c on (a, b)
    assert res.verdict == NOT_CERTIFIED


def test_the_residual_keeps_an_allowance_for_casadis_folding(cert):
    """A constant reference off the equilibrium: CasADi folds g pinv(g) and cancels, so the
    program's residual is exactly 0; the enclosure keeps FOLD_REL of the terms' magnitudes."""
    res = track(cert, _ref(cert, "name: still\nt: [0, 10]\nx: {p: 0.3, v: 0.1}\nu: solve\n"), TrackOptions(verify=False))
    assert res.residual > 0 and res.verdict == CERTIFIED
