"""Convex synthesis (ccmcert/design/synthesis.py): the robust contraction LMI against systems with a
known threshold, its K and M re-verified by the branch and bound (the SDP is never the
certificate), the solver fallbacks, and the largest invariant ellipsoid against a hand
computation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ccmcert.design import synthesis as sy
from ccmcert.claims.report import CERTIFIED
from ccmcert.claims.required import region_search
from ccmcert.errors import ConfigError
from ccmcert.model.spec import load_system, loads_system
from ccmcert.run import Run

from problems import SQUARE, linear_closed_loop, linear_yaml

pytestmark = pytest.mark.usefixtures("one_thread")

# The first mode is uncontrollable at rate a: contraction at rate rho is possible iff rho < a.
RATE_A = 1.0
A_UNC = np.array([[-RATE_A, 0.0], [0.0, 0.0]])
B_UNC = np.array([[0.0], [1.0]])


def _certify(spec, K, M, rho):
    loop = linear_closed_loop(spec, K, M, rho)
    return region_search(loop, loop.plant.domain, 1e-6, 50_000, 20)


def test_threshold_of_an_uncontrollable_mode():
    """Feasible below rho = a, infeasible above; the margin is the hand value: the (1,1) entry
    of the LMI is 2 (rho - a) W_11, whatever K, so t* = 2 (a - rho) w_max below the threshold
    and 2 (a - rho) w_min above it."""
    for factor in (0.9, 0.99):
        r = sy.robust_contraction_lmi(A_UNC, B_UNC, factor * RATE_A)
        assert r.feasible, r.message
        assert r.margin == pytest.approx(2 * (1 - factor) * RATE_A * 1000.0, rel=1e-4)
        assert r.sample_margin > 0 and r.K.shape == (1, 2) and r.M.shape == (2, 2)
        np.testing.assert_allclose(r.M, r.M.T, rtol=0, atol=0)
        np.testing.assert_allclose(r.M @ r.W, np.eye(2), atol=1e-8)
        assert r.rate_bound <= RATE_A * (1 + 1e-6)  # a proven rate never beats the threshold
    for factor in (1.01, 1.1):
        r = sy.robust_contraction_lmi(A_UNC, B_UNC, factor * RATE_A)
        assert not r.feasible
        assert r.margin == pytest.approx(-2 * (factor - 1) * RATE_A * 1.0, rel=1e-4)
        assert "infeasible" in r.message and "\n" not in r.message
        assert r.rate_bound <= RATE_A * (1 + 1e-6)


def test_lmi_design_is_certified_by_branch_and_bound_below_the_threshold_only():
    spec_lo = loads_system(linear_yaml(A_UNC, B_UNC, rho=0.9 * RATE_A))
    samples = sy.jacobian_samples(spec_lo)
    assert samples.coords == () and samples.covers  # a linear system: one Jacobian
    good = sy.robust_contraction_lmi(samples.A, spec_lo.g, 0.9 * RATE_A)
    assert good.feasible
    assert _certify(spec_lo, good.K, good.M, 0.9 * RATE_A).verdict == CERTIFIED
    # above the threshold no K, M can be certified: neither the design made below it...
    assert _certify(spec_lo, good.K, good.M, 1.1 * RATE_A).verdict != CERTIFIED
    # ...nor the solver's best (infeasible) answer at that rate
    bad = sy.robust_contraction_lmi(samples.A, spec_lo.g, 1.1 * RATE_A)
    assert not bad.feasible and bad.K is not None
    assert _certify(spec_lo, bad.K, bad.M, 1.1 * RATE_A).verdict != CERTIFIED


def test_pendulum_lmi_design_certifies_the_domain():
    spec = load_system("systems/pendulum.yaml")
    samples = sy.jacobian_samples(spec, points=5)
    assert samples.coords == (0,)              # df/dx depends on theta only
    assert samples.n_vertices == 2 and samples.covers  # one varying entry, -g/l cos(theta)
    r = sy.robust_contraction_lmi(samples.A, spec.g, 0.5)
    assert r.feasible, r.message
    rep = _certify(spec, r.K, r.M, 0.5)
    assert rep.verdict == CERTIFIED, rep.reason


def test_samples_follow_the_dependencies_and_the_enclosure_holds_them():
    spec = load_system("systems/quadrotor_hcd.yaml")
    assert sy.jacobian_dependencies(spec) == (6, 7, 8)  # f, phi, theta; not psi
    assert sy.affine_coordinates(spec) == (6,)          # f enters linearly: its ends suffice
    s = sy.jacobian_samples(spec, points=3, extra=np.array([spec.x_star + 0.1]))
    # 2 x 3 x 3 grid, x* (thrust grav is not an end), one extra; 8 entries vary: no vertices
    assert s.A.shape == (2 * 3 * 3 + 1 + 1, 10, 10) and s.n_vertices == 0 and not s.covers
    # the inner thrust values are convex combinations of the ends' Jacobians
    x = sy.grid_points(spec, 3)
    mid = x[0].copy()
    mid[6] = 0.3 * x[0, 6] + 0.7 * x[9, 6]
    assert x[9, 7:9].tolist() == x[0, 7:9].tolist()
    np.testing.assert_allclose(sy.jacobians_at(spec, mid[None])[0],
                               0.3 * sy.jacobians_at(spec, x[:1])[0] + 0.7 * sy.jacobians_at(spec, x[9:10])[0], atol=1e-12)
    m3 = load_system("systems/manchester3d.yaml")  # df/dx affine in x: the corners cover it
    assert sy.affine_coordinates(m3) == (0, 2)
    s3 = sy.jacobian_samples(m3, points=5, vertices=False)
    assert s3.covers and len(s3.A) == 2 * 2 + 1
    pend = load_system("systems/pendulum.yaml")
    V = sy.enclosure_vertices(pend)
    grid = sy.jacobians_at(pend, sy.grid_points(pend, 41))
    assert (grid >= V.min(0) - 1e-12).all() and (grid <= V.max(0) + 1e-12).all()


def test_solver_failure_and_fallback_do_not_raise(monkeypatch):
    monkeypatch.setattr(sy, "SOLVERS", ("NO_SUCH_SOLVER", "SCS"))
    r = sy.robust_contraction_lmi(A_UNC, B_UNC, 0.5)
    assert r.solver == "SCS" and r.feasible, r.message
    monkeypatch.setattr(sy, "SOLVERS", ("NO_SUCH_SOLVER",))
    r = sy.robust_contraction_lmi(A_UNC, B_UNC, 0.5)
    assert not r.feasible and r.K is None and "not solved" in r.message and "LQR" in r.message

    import cvxpy as cp

    def broken(self, *args, **kwargs):
        raise cp.error.SolverError("numerical trouble")
    monkeypatch.setattr(sy, "SOLVERS", ("CLARABEL",))
    monkeypatch.setattr(cp.Problem, "solve", broken)
    r = sy.robust_contraction_lmi(A_UNC, B_UNC, 0.5)
    assert not r.feasible and "numerical trouble" in r.message


def test_bad_input_is_a_config_error():
    with pytest.raises(ConfigError, match="B must be"):
        sy.robust_contraction_lmi(A_UNC, np.ones((3, 1)), 0.5)
    with pytest.raises(ConfigError, match="w_min"):
        sy.robust_contraction_lmi(A_UNC, B_UNC, 0.5, w_min=10.0, w_max=1.0)
    with pytest.raises(ConfigError, match="strictly inside"):
        sy.input_margins([1.0], [[-1.0, 1.0]])


def test_largest_feasible_rho_brackets_the_threshold():
    scan = sy.largest_feasible_rho(A_UNC, B_UNC, rel_tol=0.01)
    assert 0.98 * RATE_A <= scan.rho < RATE_A
    assert scan.best.feasible and scan.best.rho == scan.rho
    assert all((m > 0) == (rho < RATE_A) for rho, m in scan.tried)
    # an unstable uncontrollable mode: no rate at all, found by halving, not an endless bisection
    none = sy.largest_feasible_rho(-A_UNC, B_UNC)
    assert none.rho == 0.0 and none.best is None and "infeasible already" in none.message
    low = sy.largest_feasible_rho(0.05 * A_UNC, B_UNC, rel_tol=0.01)  # threshold 0.05, below the start 0.1
    assert 0.049 <= low.rho < 0.05


def test_invariant_ellipsoid_matches_the_hand_computation():
    """xdot = diag(1, -2) x + u, rho = 0.5, u* = (0.5, 0), u in [-1, 3] x [-1, 1] (so
    ubar = (1.5, 1)), box half-widths (3, 1.5). By symmetry (x2 -> -x2) the optimum is
    diagonal and decouples: mode 1 needs K_1 >= a_1 + rho = 1.5 and K_1 sqrt(W_11) <= 1.5,
    so W_11 = 1 (input-limited); mode 2 contracts at rate 2 > rho with K_2 = 0, so
    W_22 = h_2^2 = 2.25 (box-limited). Volume pi sqrt(W_11 W_22) = 1.5 pi."""
    A, B = np.diag([1.0, -2.0]), np.eye(2)
    bounds = np.array([[-1.0, 3.0], [-1.0, 1.0]])
    r = sy.invariant_ellipsoid_lmi(A, B, 0.5, [0.5, 0.0], bounds, [3.0, 1.5], margin=1e-6)
    assert r.feasible, r.message
    assert r.level == 1.0
    exact = 1.5 * math.pi
    assert r.volume == pytest.approx(exact, rel=0.01)
    assert r.volume <= exact * (1 + 1e-6)
    np.testing.assert_allclose(np.diag(r.W), [1.0, 2.25], rtol=0.01)
    np.testing.assert_allclose(r.input_limit, [1.5, 1.0])
    # K maps E into the input bounds: max over E of |K_j (x - x*)| = sqrt(K_j W K_j') <= ubar_j
    peak = np.sqrt(np.einsum("ji,ik,jk->j", r.K, r.W, r.K))
    assert (peak <= r.input_limit * (1 + 1e-6)).all()
    assert (np.sqrt(np.diag(r.W)) <= np.array([3.0, 1.5]) * (1 + 1e-6)).all()  # E inside the box
    np.testing.assert_allclose(r.M @ r.W, np.eye(2), atol=1e-8)
    assert r.K[0, 0] == pytest.approx(1.5, rel=1e-3)


def test_invariant_ellipsoid_infeasible_rate_is_a_result():
    r = sy.invariant_ellipsoid_lmi(A_UNC, B_UNC, 1.1 * RATE_A, [0.0], [[-1.0, 1.0]], [1.0, 1.0])
    assert not r.feasible and r.K is None and "\n" not in r.message


# ------------------------------------------ controller.prestabilize: lmi in training


def _trained(tmp_path, rho: float, prestabilize: str):
    from ccmcert.train.train import record_from_training, train
    text = linear_yaml(A_UNC, B_UNC, rho=rho, metric="constant").replace(
        "certificate:", f"controller: {{prestabilize: {prestabilize}, hidden: [8]}}\n"
        "train: {rounds: 1, steps: 5, batch: 128, falsify: 500}\ncertificate:")
    spec = loads_system(text)
    result = train(spec, Run(time_limit=30))
    rec, final = record_from_training(spec, result)
    return spec, result, rec, final


def test_training_starts_from_the_lmi_and_stops_where_the_linear_controller_suffices(tmp_path):
    """Below the threshold the LMI design alone is certified by the branch and bound: no
    training round runs, and the certificate's controller is that linear feedback."""
    spec, result, rec, final = _trained(tmp_path, 0.9 * RATE_A, "lmi")
    pre = rec.training["prestabilization"]
    assert pre["kind"] == "lmi" and pre["lmi"]["feasible"], pre["message"]
    assert pre["baseline"]["verdict"] == "CERTIFIED"
    assert final.report.certified and result.rounds == 0
    assert float(result.loop.controller.W_o.detach().abs().max()) == 0.0  # the network adds nothing
    assert np.allclose(result.loop.controller.K.numpy(), pre["K"])


def test_an_infeasible_lmi_falls_back_to_lqr_with_its_reason(tmp_path):
    spec, result, rec, final = _trained(tmp_path, 1.2 * RATE_A, "lmi")
    pre = rec.training["prestabilization"]
    assert pre["kind"] == "lqr" and not pre["lmi"]["feasible"]
    assert "LMI infeasible" in pre["message"] and "fall back to LQR" in pre["message"]
    assert not final.report.certified  # above the threshold: no controller can


def test_an_unbounded_domain_takes_lqr_under_auto():
    """The LMI needs Jacobian samples over a bounded domain: on an unbounded side that df/dx
    depends on, auto (the default) takes LQR and says why, instead of failing."""
    from ccmcert.design.prestabilize import candidates

    spec = loads_system("""
name: unbounded
states: [x1, x2]
inputs: [u]
f: [x2, -x1 - x1**3]
g: [[0], [1]]
equilibrium: {x: [0, 0]}
domain: {x1: [-.inf, .inf], x2: [-1, 1]}
certificate: {method: thm2}
""")
    found = candidates(spec)
    assert [c.kind for c in found] == ["lqr"]
    assert "unbounded" in found[0].message


# ----------------------------------------------- the high-gain design (docs/theory.md 8.3)

# problems.SQUARE: a constant metric contracts with some controller exactly for rho < 1; by
# Finsler's lemma one linear gain then does, so the high-gain design must reach up to that
# threshold and not past it.


def test_the_high_gain_design_reaches_the_threshold_of_any_controller():
    spec = loads_system(SQUARE.format(rho=0.9))
    samples = sy.jacobian_samples(spec, 5)
    res = sy.high_gain_contraction_lmi(samples.A, spec.g, 0.9, 0.05)
    assert res.feasible, res.message
    S = samples.A - np.asarray(spec.g) @ res.K  # Q = M (A - g K) + ... < 0 on every sample, from K and M alone
    Q = res.M @ S + np.swapaxes(S, 1, 2) @ res.M + 1.8 * res.M
    assert np.linalg.eigvalsh(Q)[:, -1].max() < 0
    loop = linear_closed_loop(spec, res.K, res.M, 0.9)
    rep = region_search(loop, loop.plant.domain, 1e-6, 20_000, 30)
    assert rep.verdict == CERTIFIED, rep.reason
    rng = np.random.default_rng(0)  # Q < 0 off the samples too, in float64
    for x2 in rng.uniform(-1, 1, 200):
        A = np.array([[-1.0, 2 * x2], [0.0, 0.0]]) - np.asarray(spec.g) @ res.K
        Q = res.M @ A + A.T @ res.M + 1.8 * res.M
        assert np.linalg.eigvalsh(Q)[-1] < 0
    near = sy.high_gain_contraction_lmi(samples.A, spec.g, 0.98, 0.01)  # rate 0.99 < 1: still feasible
    assert near.feasible, near.message
    above = sy.high_gain_contraction_lmi(samples.A, spec.g, 1.0, 0.001)  # rate 1.001: no W at all
    assert not above.feasible and above.status == "infeasible" and "whatever the controller" in above.message


def test_the_high_gain_design_of_a_fully_actuated_system():
    """Ker(g') = 0: the controller-free condition is empty, W = I, and the gain alone contracts."""
    A = np.array([[[0.5, 1.0], [0.0, 2.0]], [[1.0, 0.0], [3.0, -1.0]]])
    B = np.array([[1.0, 0.2], [0.0, 2.0]])
    res = sy.high_gain_contraction_lmi(A, B, 1.0, 0.5)
    assert res.feasible and np.allclose(res.W, np.eye(2)), res.message
    S = A - B @ res.K
    assert np.linalg.eigvalsh(S + np.swapaxes(S, 1, 2) + 2.0 * np.eye(2))[:, -1].max() < 0


def test_the_high_gain_design_refuses_a_varying_g():
    A = np.zeros((2, 2, 2))
    B = np.stack([np.array([[0.0], [1.0]]), np.array([[0.0], [2.0]])])
    with pytest.raises(ConfigError, match="constant B"):
        sy.high_gain_contraction_lmi(A, B, 0.1, 0.01)


def test_auto_tries_the_high_gain_design_only_where_it_applies():
    from ccmcert.design import prestabilize as ps

    spec = loads_system(SQUARE.format(rho=0.9))
    high = ps.high_gain(spec)
    assert high is not None and high.kind == "lmi" and "high-gain" in high.message
    limited = loads_system(SQUARE.format(rho=0.9) + "input_bounds: {u: [-1, 1]}\n")
    assert ps.high_gain(limited) is None  # its gains would saturate
    lqr = loads_system(SQUARE.format(rho=0.9) + "controller: {prestabilize: lqr}\n")
    assert ps.high_gain(lqr) is None
    identity = loads_system(SQUARE.format(rho=0.9).replace("certificate: {", "certificate: {metric: identity, "))
    assert ps.high_gain(identity) is None  # the loop would not use its metric
    varying = loads_system(SQUARE.format(rho=0.9).replace("g: [[0], [1]]", "g: [[0], [1 + x1**2]]"))
    assert ps.high_gain(varying) is None  # g(x): Ker(g') moves, the design does not apply


def test_training_solves_the_high_gain_design_only_after_the_candidates_fail(monkeypatch):
    from ccmcert.train import train as tr

    spec = loads_system(SQUARE.format(rho=0.5))
    monkeypatch.setattr(tr, "high_gain", lambda spec: pytest.fail("solved although a candidate certified"))
    parts = tr._linear_parts(spec)
    first = next(parts)  # the caller stops here when this one certifies X
    assert first.kind in ("lmi", "lqr")
    with pytest.raises(pytest.fail.Exception):
        list(parts)  # asked for more: only then is the high-gain design solved
