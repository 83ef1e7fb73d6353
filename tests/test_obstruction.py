"""ccmcert.design.obstruction: where no constant metric can contract with any controller, proved by a
dual certificate; checked on systems whose answer is known by hand, against sampled metrics, and
on the issue-14 quadrotor whose full region it rules out."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ccmcert.design import obstruction as ob
from ccmcert.errors import ConfigError
from ccmcert.claims.report import CERTIFIED, UNKNOWN
from ccmcert.model.spec import load_system, loads_system
from ccmcert.design.synthesis import grid_points, jacobians_at
from ccmcert.train.train import train

import problems

pytestmark = pytest.mark.usefixtures("one_thread")

# problems.SQUARE: a constant metric exists exactly below rho* = 1, whatever u is (derived there).
SQUARE = problems.SQUARE + """controller: {{hidden: [8]}}
train: {{rounds: 2, steps: 10, batch: 128, falsify: 500, time_limit: 60}}
"""


def _square(rho: float):
    return loads_system(SQUARE.format(rho=rho), "square.yaml")


def _worst_cf(spec, W: np.ndarray, rho: float) -> float:
    """max over the grid states of lambda_max(V^T (A W + W A^T + 2 rho W) V)."""
    V = spec.kernel
    A = jacobians_at(spec, grid_points(spec, 5))
    L = V.T @ (A @ W + W @ A.transpose(0, 2, 1) + 2 * rho * W) @ V
    return float(np.linalg.eigvalsh(L).max())


def test_the_known_threshold_of_the_square_system():
    above = ob.constant_metric_obstruction(_square(1.25))
    assert above is not None and above.proved, above.message
    assert above.kappa >= ob.KAPPA_MIN and "no constant metric" in above.message
    below = ob.constant_metric_obstruction(_square(0.75))
    assert below is not None and not below.proved and below.margin <= 0
    assert _worst_cf(_square(0.75), np.eye(2), 0.75) < 0  # W = I: the hand solution below rho*


def test_a_proof_holds_for_every_sampled_metric():
    """Where the obstruction is proved, every sampled W (condition numbers up to 1e4) fails (CF)
    at some grid state: the claim checked directly, without the dual."""
    spec, rho = _square(1.25), 1.25
    res = ob.constant_metric_obstruction(spec)
    assert res.proved
    rng = np.random.default_rng(0)
    for _ in range(300):
        Q, _ = np.linalg.qr(rng.normal(size=(2, 2)))
        W = Q @ np.diag(np.exp(rng.uniform(0, np.log(min(res.kappa, 1e4)), 2))) @ Q.T
        assert _worst_cf(spec, W, rho) >= 0


@pytest.mark.parametrize("f, rho", [("[-x1 + x2**2, 0]", 0.75),  # below rho* = 1
                                    ("[x1 + x2, 0]", 5.0)])       # unstable but controllable: any rate
def test_the_check_never_proves_a_feasible_case_whatever_the_solver_says(f, rho):
    """Where a metric W exists, no dual certificate can pass the float64 check for cond(W):
    random positive semidefinite Z_i (what a broken solver might return), zeros and negations
    included. In the second system G_uu > 0 for every Z: only the off-diagonal block G_au keeps
    the check honest."""
    spec = loads_system(SQUARE.format(rho=rho).replace("[-x1 + x2**2, 0]", f), "sq.yaml")
    W = _feasible(f, rho)
    assert _worst_cf(spec, W, rho) < 0
    known = np.linalg.cond(W)  # a true proof covers only condition numbers below this one's
    assert not ob.constant_metric_obstruction(spec).proved
    A, dA = ob._jacobians(spec, grid_points(spec, 5))
    unact = np.flatnonzero(spec.kernel.any(axis=1))
    rng = np.random.default_rng(1)
    trials = [[np.zeros((1, 1)) for _ in A], [-np.ones((1, 1)) for _ in A]]
    trials += [[rng.exponential(size=(1, 1)) * rng.integers(0, 2) for _ in A] for _ in range(200)]
    for Z in trials:
        margin, off = ob._checked(A, dA, unact, rho, Z)
        kappa = ob.condition_bound(margin, off, len(unact))  # the production formula
        assert not (margin > 0 and kappa >= known), (margin, off, known)


def test_the_reported_kappa_stays_below_a_known_feasible_metrics(monkeypatch):
    """xdot1 = x1 + b x2: (CF) is 2 (1 + rho) W11 + 2 b W12 < 0, met by a thin W (cond about 1.6e7).
    A dual that weighs every state (the SDP would not) proves something; what it proves must not
    cover that W (a kappa formula a factor too large would)."""
    b, rho = 1e-3, 1.0
    spec = loads_system(SQUARE.format(rho=rho).replace("[-x1 + x2**2, 0]", f"[x1 + {b}*x2, 0]"), "b.yaml")
    w12 = -(1 + rho) / b * (1 + 1e-3)
    W = np.array([[1.0, w12], [w12, 2 * w12 * w12]])
    assert _worst_cf(spec, W, rho) < 0
    monkeypatch.setattr(ob, "_dual", lambda A, unact, rho: ([np.ones((1, 1)) / len(A) for _ in A], "optimal", "x"))
    weak = ob.constant_metric_obstruction(spec)
    assert weak.margin > 0 and not weak.proved  # a bound below KAPPA_MIN is no proof
    monkeypatch.setattr(ob, "KAPPA_MIN", 1.0)
    res = ob.constant_metric_obstruction(spec)
    assert res.margin > 0 and res.kappa < np.linalg.cond(W)


def test_the_off_diagonal_bound_counts_the_jacobians_uncertainty():
    """One state whose df_1/dx2 is known only to lie in [-1, 1] (A = [[1, 0], [0, 0]] +- dA): at
    df_1/dx2 = 1, rho = 1, (CF) 4 W11 + 2 W12 < 0 is met by a W of finite condition; the bound from
    Z = 1 (G_au = 0 in float, up to 1 in truth) must stay below it."""
    A, dA = np.array([[[1.0, 0.0], [0.0, 0.0]]]), np.array([[[0.0, 1.0], [0.0, 0.0]]])
    W = np.array([[1.0, -2.01], [-2.01, 4.05]])
    assert 4 * W[0, 0] + 2 * W[0, 1] < 0 and np.linalg.eigvalsh(W).min() > 0
    margin, off = ob._checked(A, dA, np.array([0]), 1.0, [np.ones((1, 1))])
    assert margin > 0 and ob.condition_bound(margin, off, 1) < np.linalg.cond(W)


def test_a_sum_positive_only_by_rounding_is_not_a_proof():
    """The exact G_uu is 2 (1.5e16 - 0.5 - 1.5e16 + 0.5e-30) = -1 + 1e-30 < 0; float64 sums it to
    1e-30 > 0: the rounding bound must take it back."""
    A = np.zeros((4, 2, 2))
    A[:, 0, 0] = [1.5e16, -0.5, -1.5e16, 0.5]
    Z = [np.ones((1, 1))] * 3 + [np.full((1, 1), 1e-30)]
    margin, _ = ob._checked(A, np.zeros_like(A), np.array([0]), 0.0, Z)
    assert margin <= 0


def test_an_inexact_jacobian_evaluation_is_not_a_proof():
    """f1 is -x1 + x2^2 written with a cancellation of 1e16-sized terms (the bracket is zero), so
    W = I satisfies (CF) at rho = 0.75; the float Jacobian is off by O(1) there, and only the
    interval enclosure's width keeps the check from a false proof."""
    C = "(1e8 + 0.1)"
    f = f'["-x1 + x2**2 + x1*((x2 + {C})**2 - {C}**2 - 2*{C}*x2 - x2**2)", 0]'
    spec = loads_system(SQUARE.format(rho=0.75).replace("[-x1 + x2**2, 0]", f)
                        .replace("x2: [-1, 1]", "x2: [-1.1, 1.1]"), "c.yaml")
    assert not ob.constant_metric_obstruction(spec).proved


def test_a_domain_without_x_star_uses_only_its_own_states():
    """On x2 in [0.5, 1] the sign of x2 is fixed: W = [[1, -0.3], [-0.3, 1]] satisfies (CF) at 1.25."""
    domain = np.array([[-1.0, 1.0], [0.5, 1.0]])
    spec = _square(1.25)
    W = np.array([[1.0, -0.3], [-0.3, 1.0]])
    for x2 in np.linspace(0.5, 1.0, 11):
        assert 2 * (1.25 - 1) * W[0, 0] + 4 * x2 * W[0, 1] < 0
    assert not ob.constant_metric_obstruction(spec, domain=domain).proved


def _feasible(f: str, rho: float) -> np.ndarray:
    """A metric satisfying (CF), by hand: W = I below rho* = 1 for the square system; for
    xdot1 = x1 + x2, (CF) is 2 (1 + rho) W11 + 2 W12 < 0, met by W12 = -(2 + rho) W11."""
    if "x2**2" in f:
        return np.eye(2)
    return np.array([[1.0, -(2.0 + rho)], [-(2.0 + rho), (2.0 + rho) ** 2 + 1.0]])


def test_where_the_test_does_not_apply():
    state_g = loads_system(SQUARE.format(rho=0.5).replace("g: [[0], [1]]", "g: [[0], [1 + x1**2/2]]"), "sq.yaml")
    assert "depends on the state" in ob.applies(state_g)
    assert ob.constant_metric_obstruction(state_g) is None
    mixed = loads_system(SQUARE.format(rho=0.5).replace("g: [[0], [1]]", "g: [[1], [1]]"), "sq.yaml")
    assert "unactuated" in ob.applies(mixed) and ob.constant_metric_obstruction(mixed) is None
    full = loads_system(SQUARE.format(rho=0.5).replace("g: [[0], [1]]", "g: [[1, 0], [0, 1]]")
                        .replace("inputs: [u]", "inputs: [u, w]").replace("u: [0]", "u: [0, 0]"), "sq.yaml")
    assert "full row rank" in ob.applies(full)


@pytest.mark.slow
def test_the_steep_quadrotors_full_region_is_ruled_out_and_a_smaller_box_is_not():
    """issue 14: systems/quadrotor_hcd_steep.yaml on its X needs a state-dependent metric; on
    x* + 0.875 (X - x*) a constant one may still do (the LMI there is feasible on the grid)."""
    spec = load_system("systems/quadrotor_hcd_steep.yaml")
    full = ob.constant_metric_obstruction(spec)
    assert full.proved and full.kappa > 1e12, full.message
    corner = full.heaviest[0]
    assert corner[6] == pytest.approx(spec.domain[6, 0])  # the thrust at its minimum
    assert abs(corner[7]) == pytest.approx(np.pi / 3) and abs(corner[8]) == pytest.approx(np.pi / 3)
    assert not ob.constant_metric_obstruction(spec.grown(0.875)).proved


def test_training_stops_at_once_where_no_constant_metric_can():
    res = train(_square(1.25))
    assert res.rounds == 0 and res.report.verdict != CERTIFIED
    assert res.report.evidence["obstruction"]["kappa"] >= ob.KAPPA_MIN  # kept when the falsifier also finds a point
    if res.report.verdict == UNKNOWN:
        assert "no constant metric" in res.report.reason and "certificate.metric: neural" in res.report.reason
    assert "obstruction" not in train(_square(0.75)).report.evidence


@pytest.mark.slow
def test_the_command_says_why_it_stopped(tmp_path):
    from typer.testing import CliRunner

    from ccmcert.cli.cli import app

    sysf = tmp_path / "square.yaml"
    sysf.write_text(SQUARE.format(rho=1.25))
    runner = CliRunner()
    r = runner.invoke(app, ["train", str(sysf), "-o", str(tmp_path / "sq.pt"), "--json"])
    assert r.exit_code == 1, r.output
    data = json.loads(r.stdout[r.stdout.index("{"):])
    assert data["rounds"] == 0 and data["training_report"]["evidence"]["obstruction"]["states"] > 0
    r = runner.invoke(app, ["train", str(sysf), "-o", str(tmp_path / "sq.pt")])
    assert r.exit_code == 1 and "training: " in r.output and "no constant metric" in r.output


def test_the_condition_bound_holds_with_six_unactuated_states():
    """r = 6 (the quadrotors): for G = [[0, e], [e^T, c I_6]] the least cond(W) of a W > 0 with
    <G, W> <= 0, by an SDP, must not be below the bound (r^2 in place of r would be, by 1.5x)."""
    import cvxpy as cp

    c, s, r = 1.0, 0.1, 6
    G = np.zeros((r + 1, r + 1))
    G[1:, 1:] = c * np.eye(r)
    G[0, 1], G[1, 0] = s, s
    W, k = cp.Variable((r + 1, r + 1), symmetric=True), cp.Variable()
    cp.Problem(cp.Minimize(k), [W >> np.eye(r + 1), W << k * np.eye(r + 1), cp.trace(G @ W) <= 0]).solve(solver="CLARABEL")
    assert ob.condition_bound(c, s, r) < 0.99 * k.value


def test_a_bad_domain_is_refused():
    spec = _square(1.25)
    with pytest.raises(ConfigError, match="lo <= hi"):
        ob.constant_metric_obstruction(spec, domain=np.array([[-1.0, 1.0], [1.0, -1.0]]))
    with pytest.raises(ConfigError, match="lo <= hi"):
        ob.constant_metric_obstruction(spec, domain=np.array([[np.nan, 1.0], [-1.0, 1.0]]))


@pytest.mark.slow
def test_the_scale_up_to_which_a_constant_metric_may_do():
    """xdot1 = -x1 + x2^2 + x1 x2^2: (CF) = 2 (rho - 1 + x2^2) W11 + 4 x2 (1 + x1) W12, whose values
    at x2 = +-s, x1 = 0 add up to 4 (rho - 1 + s^2) W11: at rho = 0.75 no constant metric once
    s >= 1/2. The bisection over x* + s (X - x*) lands at the hand threshold."""
    spec = loads_system(SQUARE.format(rho=0.75).replace("[-x1 + x2**2, 0]", "[-x1 + x2**2 + x1*x2**2, 0]"), "s.yaml")
    assert ob.constant_metric_obstruction(spec).proved
    s = ob.unobstructed_scale(spec, steps=6)
    assert 0.45 < s <= 0.5
    assert ob.unobstructed_scale(_square(1.25)) is None  # rho >= 1: no scale helps
    res = train(spec)
    assert res.rounds == 0 and "certificate.region: grow" in res.report.reason
