"""Actuator limits (issue 13): the region's level under input bounds against exact answers, the
input proof against samples and saturated trajectories, and edited files refused."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from problems import linear_closed_loop, verify_edited
from typer.testing import CliRunner

from ccmcert.artifact.artifact import load_certificate, read_record, save
from ccmcert.cli.cli import app
from ccmcert.region.limits import input_level, v_lower
from ccmcert.model.nets import Controller
from ccmcert.region.region import region_of_attraction
from ccmcert.model.spec import loads_system
from ccmcert.artifact.verify import verify_certificate

D = torch.float64

LINEAR = """
name: linear2
states: [x1, x2]
inputs: [u]
f: [x2, x1 - x2]
g: [[0], [1]]
equilibrium: {x: [0, 0]}
domain: {x1: [-5, 5], x2: [-5, 5]}
input_bounds: {u: [-1, 2]}
certificate: {rho: 0.2}
"""

PENDULUM_TIGHT = """
name: pendulum_tight
states: [theta, omega]
inputs: [tau]
parameters: {grav: 9.81, m: 0.15, l: 0.5, c: 0.1}
f:
  - omega
  - (-m*grav*l*sin(theta) - c*omega) / (m*l**2)
g: [[0], [1/(m*l**2)]]
equilibrium: {x: [pi/4, 0]}
domain: {theta: [pi/4 - 1.5, pi/4 + 1.5], omega: [-4, 4]}
input_bounds: {tau: [-1.2*m*grav*l, 1.2*m*grav*l]}
certificate: {method: box, rho: 0.5, metric: constant}
controller: {hidden: [8], alpha: 0.3}
train: {steps: 60, rounds: 2, region_rounds: 2}
"""


def exact_level(K: np.ndarray, M: np.ndarray, ubar: np.ndarray, half: np.ndarray) -> float:
    """The largest c with {x' M x <= c} inside the box of half-widths `half` and |K_j x| <= ubar_j
    on it: min_i h_i^2 / (M^-1)_ii and min_j ubar_j^2 / (K_j M^-1 K_j')."""
    Mi = np.linalg.inv(M)
    c_box = min(half**2 / np.diag(Mi))
    c_u = min(ubar**2 / np.einsum("ji,ik,jk->j", K, Mi, K))
    return float(min(c_box, c_u))


@pytest.mark.parametrize("K,M", [
    ([[3.0, 2.0]], [[2.0, 0.5], [0.5, 1.0]]),
    ([[0.5, 4.0]], [[1.0, 0.0], [0.0, 9.0]]),
    ([[10.0, 0.1]], [[5.0, -2.0], [-2.0, 1.0]]),
])
def test_linear_level_is_the_exact_one_and_never_above(K, M):
    spec = loads_system(LINEAR)
    loop = linear_closed_loop(spec, np.array(K), np.array(M), 0.2)
    roa = region_of_attraction(loop, loop.plant.domain, loop.plant.x_star, 0.0)
    exact = exact_level(np.array(K), np.array(M), np.array([1.0]), np.array([5.0, 5.0]))
    level = roa["ellipsoid"]["level"]
    assert 0.99 * exact <= level <= exact, (level, exact)
    assert roa["input_bounds"] == spec.input_bounds.tolist()


def test_without_limits_the_region_is_the_domains():
    spec = loads_system(LINEAR.replace("input_bounds: {u: [-1, 2]}\n", ""))
    K, M = np.array([[3.0, 2.0]]), np.array([[2.0, 0.5], [0.5, 1.0]])
    roa = region_of_attraction(linear_closed_loop(spec, K, M, 0.2), spec.plant.domain, spec.plant.x_star, 0.0)
    c_box = min(np.array([5.0, 5.0]) ** 2 / np.diag(np.linalg.inv(M)))
    assert roa["input_bounds"] is None
    assert 0.999 * c_box <= roa["ellipsoid"]["level"] <= c_box


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_network_level_holds_on_samples(seed):
    """A random network (not linear): every sampled point with V(x) <= level has u in U, and the
    level is within the search's gap of the smallest V where u was seen to leave U."""
    gen = torch.Generator().manual_seed(seed)
    n, m = 3, 2
    ctrl = Controller(n, m, (8, 8), 0.3, torch.zeros(n, dtype=D), torch.zeros(m, dtype=D),
                      torch.randn(m, n, generator=gen, dtype=D), seed=seed, out_gain=1.0)
    A = torch.randn(n, n, generator=gen, dtype=D)
    P = A @ A.T + 0.5 * torch.eye(n, dtype=D)
    U = torch.tensor([[-1.0, 1.5], [-2.0, 0.8]], dtype=D)
    box = torch.tensor([[-3.0, 3.0]] * n, dtype=D)
    found = input_level(ctrl, P, torch.zeros(n, dtype=D), box, U, 1e6)
    assert found.level > 0
    x = (torch.rand(200_000, n, generator=gen, dtype=D) * 2 - 1) * 3
    V = torch.einsum("bi,ij,bj->b", x, P, x)
    with torch.no_grad():
        u = ctrl(x) + 0.0
    out = ((u < U[:, 0]) | (u > U[:, 1])).any(-1)
    assert not bool(out[V <= found.level].any())
    assert found.level <= float(V[out].min())
    assert found.closed and found.level >= (1 - 1e-3) * min(found.estimate, float(V[out].min()))


def test_centred_form_is_below_every_sampled_value():
    gen = torch.Generator().manual_seed(5)
    P = torch.tensor([[3.0, -1.0], [-1.0, 2.0]], dtype=D)
    xs = torch.tensor([0.3, -0.2], dtype=D)
    lo = torch.rand(50, 2, generator=gen, dtype=D) * 4 - 2
    boxes = torch.stack([lo, lo + torch.rand(50, 2, generator=gen, dtype=D)], -1)
    bound = v_lower(P, xs, boxes)
    t = torch.rand(50, 400, 2, generator=gen, dtype=D)
    pts = boxes[:, None, :, 0] + t * (boxes[:, None, :, 1] - boxes[:, None, :, 0])
    d = pts - xs
    V = torch.einsum("kbi,ij,kbj->kb", d, P, d)
    assert bool((bound[:, None] <= V).all())


@pytest.fixture(scope="module")
def tight(tmp_path_factory):
    d = tmp_path_factory.mktemp("limits")
    system, path = d / "pendulum_tight.yaml", d / "pendulum_tight.pt"
    system.write_text(PENDULUM_TIGHT)
    r = CliRunner().invoke(app, ["train", str(system), "-o", str(path)])
    assert r.exit_code == 0, r.output[-3000:]
    return path


@pytest.mark.slow
def test_the_recorded_region_is_on_the_safe_side_of_the_recomputed_one(tight):
    """The file claims a little less than verify recomputes (so that another machine's ulps never
    turn an honest file into a disagreement), and verify accepts it."""
    cert = load_certificate(tight)
    res = verify_certificate(cert)
    assert res.report.certified, res.report.reason
    new, rec = res.report.roa, cert.record.roa
    assert rec["ellipsoid"]["level"] < new["ellipsoid"]["level"]
    assert rec["ball_radius"] <= new["ball_radius"] and rec["overshoot"] >= new["overshoot"]


def test_certificate_exposes_the_limits_and_region(tight):
    cert = load_certificate(tight)
    U = cert.input_bounds
    assert U.shape == (1, 2) and abs(float(U[0, 1]) - 1.2 * 0.15 * 9.81 * 0.5) < 1e-12
    R = cert.region_of_attraction
    assert R.matrix is not None and R.level > 0 and R.volume > 0
    assert bool(R.contains(cert.x_star[None])[0])


def test_region_training_keeps_at_least_the_linear_region(tight):
    """Under input limits training keeps the best certified state: never a smaller region than
    the linear part alone (the invariant-ellipsoid design here)."""
    cert = load_certificate(tight)
    pre = cert.record.training["prestabilization"]
    assert pre["baseline"]["verdict"] == "CERTIFIED"
    assert cert.region_of_attraction.volume >= pre["baseline"]["region_volume"] * (1 - 1e-8)  # the file shades by 1e-9


def test_points_in_the_region_contract_and_respect_the_limits(tight):
    cert = load_certificate(tight)
    R, loop, U = cert.region_of_attraction, cert.loop(), cert.input_bounds
    gen = torch.Generator().manual_seed(0)
    L = torch.linalg.cholesky(torch.linalg.inv(R.matrix))
    z = torch.randn(5000, 2, generator=gen, dtype=D)
    z = z / z.norm(dim=-1, keepdim=True) * torch.rand(5000, 1, generator=gen, dtype=D).sqrt()
    x = R.center + math.sqrt(R.level) * z @ L.T
    x = x[R.contains(x)]
    assert x.shape[0] > 4000
    with torch.no_grad():
        u, lam = cert.controller(x), loop.lambda_max(x)
    assert bool((lam < 0).all())
    assert bool(((u >= U[:, 0]) & (u <= U[:, 1])).all())


@pytest.mark.slow
def test_saturated_trajectories_stay_in_the_region(tight):
    """From the region's boundary, with the actuator saturating at U, V(x(t)) never rises above
    its start (integrated with a stiff solver to a tight tolerance) and falls."""
    from scipy.integrate import solve_ivp

    cert = load_certificate(tight)
    R, plant = cert.region_of_attraction, cert.system.plant
    gen = torch.Generator().manual_seed(1)
    L = torch.linalg.cholesky(torch.linalg.inv(R.matrix))
    z = torch.randn(12, 2, generator=gen, dtype=D)
    starts = R.center + math.sqrt(R.level) * 0.999 * (z / z.norm(dim=-1, keepdim=True)) @ L.T

    def F(t, y):
        x = torch.tensor(y, dtype=D)[None]
        with torch.no_grad():
            return plant.closed_loop(x, plant.saturate(cert.controller(x)))[0].numpy()
    M, c = R.matrix.numpy(), R.center.numpy()
    for x0 in starts.numpy():
        sol = solve_ivp(F, (0.0, 3.0), x0, method="LSODA", rtol=1e-10, atol=1e-12, max_step=0.05)
        d = sol.y.T - c
        V = np.einsum("bi,ij,bj->b", d, M, d)
        assert (V <= V[0] * (1 + 1e-6)).all(), V.max() / V[0]
        assert V[-1] < 0.5 * V[0]


EDITS = {  # field: a change that claims more than was proven
    "level": lambda roa: {**roa, "ellipsoid": {**roa["ellipsoid"], "level": roa["ellipsoid"]["level"] * (1 + 1e-8)}},
    "M": lambda roa: {**roa, "ellipsoid": {**roa["ellipsoid"], "M": [[v / 100 for v in r] for r in roa["ellipsoid"]["M"]]}},
    "x_star": lambda roa: {**roa, "x_star": [v + 1.0 for v in roa["x_star"]]},
    "input_bounds": lambda roa: {**roa, "input_bounds": [[-6.0, 6.0]]},
    "ball_radius": lambda roa: {**roa, "ball_radius": roa["ball_radius"] * (1 + 1e-8)},
    "rate": lambda roa: {**roa, "rate": 50.0},
    "overshoot": lambda roa: {**roa, "overshoot": 1.0},
    "offset": lambda roa: {**roa, "equilibrium_offset": 0.0},
    "envelope": lambda roa: {**roa, "envelope_radius": 99.0},
}


@pytest.mark.parametrize("edit", sorted(EDITS))
def test_edited_region_or_limits_are_not_certified(tight, tmp_path, edit):
    res = verify_edited(tight, tmp_path / "edited.pt", roa=EDITS[edit](dict(read_record(tight).roa)))
    assert not res.report.certified
    assert any(d.startswith("roa") for d in res.disagreements)


def test_a_limit_with_cancellation_is_its_exact_value_rounded_inwards():
    """A limit's float evaluation may cancel ((2^53 + 1) - 2^53 - 0.5 is -0.5 in float64): the file's
    limit is the exact value, rounded inwards."""
    spec = loads_system(LINEAR.replace("input_bounds: {u: [-1, 2]}",
                                       "input_bounds: {u: ['-0.6', '(2**53 + 1) - 2**53 - 0.5']}"))
    lo, hi = spec.input_bounds[0]
    assert -0.6 < lo < -0.6 * (1 - 1e-14) and 0.5 * (1 - 1e-14) < hi < 0.5
    third = loads_system(LINEAR.replace("input_bounds: {u: [-1, 2]}", "input_bounds: {u: ['-1/3', '1/3']}"))
    from fractions import Fraction
    assert Fraction(third.input_bounds[0, 1]) < Fraction(1, 3) and Fraction(third.input_bounds[0, 0]) > Fraction(-1, 3)


def test_a_limit_that_cancels_beyond_float_range_is_exact():
    """0.5 - ((1e70 + 1) - 1e70) is -0.5 exactly (60-digit arithmetic would say 0.5): u* = 0 is then
    outside [-1, -0.5] and the file is refused."""
    from ccmcert.errors import SpecError

    with pytest.raises(SpecError, match="strictly inside"):
        loads_system(LINEAR.replace("input_bounds: {u: [-1, 2]}", "input_bounds: {u: [-1, '0.5 - ((1e70 + 1) - 1e70)']}"))


@pytest.mark.parametrize("field,value", [("envelope_radius", 10**400), ("m_lower", True), ("overshoot", "1"),
                                          ("ball_radius", float("nan"))])
def test_odd_recorded_numbers_disagree_without_a_crash(tight, tmp_path, field, value):
    rec = read_record(tight)
    out = tmp_path / "odd.pt"
    save(rec.replace(roa={**rec.roa, field: value}), out)
    try:
        res = verify_certificate(load_certificate(out))
    except Exception as exc:  # refused on load is fine; a crash in verify is not
        from ccmcert.errors import ArtifactError
        assert isinstance(exc, ArtifactError), repr(exc)
        return
    assert not res.report.certified


def test_semi_axes_and_domain_level_are_checked(tight, tmp_path):
    rec = read_record(tight)
    for edit in ({"semi_axes": [50.0, 50.0]}, {"level_domain": 2500.0}):
        out = tmp_path / "semi.pt"
        save(rec.replace(roa={**rec.roa, "ellipsoid": {**rec.roa["ellipsoid"], **edit}}), out)
        assert not verify_certificate(load_certificate(out)).report.certified
