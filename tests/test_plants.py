"""Real plants (issue 15): a state-dependent input matrix g(x), parameters known to an interval,
bounded disturbances. Verdicts against exact thresholds, enclosures of every new term against
sampled points, parameter boxes that are widened or edited, and the Python API."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from problems import threshold_rho, verify_edited
from typer.testing import CliRunner

from ccmcert.artifact.artifact import load_certificate, read_record
from ccmcert.claims.bounds import lambda_max_lower, q_enclosure_at, q_upper_bound
from ccmcert.cli.cli import app
from ccmcert.model.enclosures import controller_value_box
from ccmcert.claims.falsify import falsify
from ccmcert.arith.interval import Interval
from ccmcert.model.loop import ClosedLoop
from ccmcert.model.metric_constant import ConstantMetric
from ccmcert.model.metric_neural import NeuralMetric
from ccmcert.model.nets import Controller
from ccmcert.claims.report import CERTIFIED, FALSIFIED
from ccmcert.claims.required import region_search
from ccmcert.model.spec import loads_system

D = torch.float64
ROOT = __import__("pathlib").Path(__file__).resolve().parents[1]

# A linear closed loop in disguise: g(x) = B (1 + 0.5 sin x0) and f = A x + (g(x) - B) K x, so that
# u = -K x gives F(x) = (A - B K) x exactly, while every enclosure sees df/dx, u dg/dx and g(x) du/dx
# apart. Its contraction threshold in M is the linear one (tests/problems.threshold_rho).
A = np.array([[0.0, 1.0], [2.0, -1.0]])
B = np.array([[0.0], [1.0]])
K = np.array([[6.0, 3.0]])
M = np.array([[2.0, 0.5], [0.5, 1.0]])


def disguised_yaml(rho: float, half: float = 0.5) -> str:
    kx = f"({K[0, 0]}*x0 + {K[0, 1]}*x1)"
    return f"""
name: disguised
states: [x0, x1]
inputs: [u]
f:
  - {A[0, 0]}*x0 + {A[0, 1]}*x1
  - {A[1, 0]}*x0 + {A[1, 1]}*x1 + 0.5*sin(x0)*{kx}
g: [[0], [1 + 0.5*sin(x0)]]
equilibrium: {{x: [0, 0]}}
domain: {{x0: [-{half}, {half}], x1: [-{half}, {half}]}}
certificate: {{rho: {rho}}}
"""


def linear_controller(spec, K, hidden=(4,)):
    dyn = spec.plant
    ctrl = Controller(spec.n, spec.m, hidden, 0.3, dyn.x_star, dyn.u_star, torch.tensor(K, dtype=D))
    with torch.no_grad():
        ctrl.W_o.zero_()
    return ctrl


def disguised_loop(rho: float) -> ClosedLoop:
    spec = loads_system(disguised_yaml(rho))
    metric = ConstantMetric(2, 0.0, torch.tensor(M, dtype=D))
    return ClosedLoop(spec.plant, linear_controller(spec, K), metric, rho)


def test_the_disguised_linear_loop_has_the_linear_q():
    loop = disguised_loop(0.3)
    x = (torch.rand(200, 2, generator=torch.Generator().manual_seed(0), dtype=D) - 0.5)
    Acl = torch.tensor(A - B @ K, dtype=D)
    Mt = torch.tensor(M, dtype=D)
    want = Mt @ Acl + Acl.T @ Mt + 0.6 * Mt
    with torch.no_grad():
        got = loop.q_matrix(x)
    assert torch.allclose(got, want.expand_as(got), atol=1e-12)


def test_g_of_x_verdicts_respect_the_exact_threshold():
    rstar = threshold_rho(A, B, K, M)
    assert rstar > 0.05
    loop = disguised_loop(0.9 * rstar)
    rep = region_search(loop, loop.plant.domain, 1e-9, 50_000, 16)
    assert rep.verdict == CERTIFIED, rep.reason
    for factor in (1.05, 1.5):
        loop = disguised_loop(factor * rstar)
        rep = region_search(loop, loop.plant.domain, 1e-9, 5_000, 10)
        assert rep.verdict == FALSIFIED, rep.reason  # Q is constant: every point is a counterexample
        x = torch.tensor([rep.counterexample], dtype=D)
        with torch.no_grad():
            assert float(lambda_max_lower(q_enclosure_at(loop, x))[0]) > 0


def test_a_missing_input_jacobian_term_would_be_caught():
    """Without sum_j u_j dg_j/dx the Jacobian at a point off x* would differ from A - B K: the term
    is there and it is not zero."""
    loop = disguised_loop(0.3)
    x = torch.tensor([[0.3, -0.2]], dtype=D)
    with torch.no_grad():
        term = loop.plant.input_jacobian(x, loop.controller(x))
    assert float(term.abs().max()) > 0.1


# ------------------------------------------------------------ enclosures of the new terms

CARTPOLE = ROOT / "systems" / "cartpole.yaml"
UNCERTAIN = ROOT / "systems" / "pendulum_uncertain.yaml"


def random_loop(path, seed: int, metric: str = "constant") -> ClosedLoop:
    from ccmcert.model.spec import load_system

    spec = load_system(path)
    dyn = spec.plant
    gen = torch.Generator().manual_seed(seed)
    K = torch.randn(spec.m, spec.n, generator=gen, dtype=D)
    ctrl = Controller(spec.n, spec.m, (6, 5), 0.3, dyn.x_star, dyn.u_star, K)
    with torch.no_grad():
        for p in ctrl.parameters():
            p.add_(0.3 * torch.randn(p.shape, generator=gen, dtype=D))
    P = torch.eye(spec.n, dtype=D) + 0.2 * torch.randn(spec.n, spec.n, generator=gen, dtype=D)
    met = (ConstantMetric(spec.n, 0.01, P.T @ P) if metric == "constant"
           else NeuralMetric(spec.n, dyn.kernel, dyn.x_star, 5, 0.01, P.T @ P, seed))
    if metric == "neural":
        with torch.no_grad():
            met.W2.add_(0.2 * torch.randn(met.W2.shape, generator=gen, dtype=D))
    return ClosedLoop(dyn, ctrl, met, 0.2)


def sample_boxes(domain, k: int, gen, scale: float = 0.1):
    lo, hi = domain[:, 0], domain[:, 1]
    c = lo + torch.rand(k, lo.shape[0], generator=gen, dtype=D) * (hi - lo)
    r = scale * (hi - lo) * torch.rand(k, lo.shape[0], generator=gen, dtype=D)
    return Interval(torch.maximum(c - r, lo), torch.minimum(c + r, hi))


def points_in(box: Interval, per: int, gen) -> torch.Tensor:
    u = torch.rand(per, *box.lo.shape, generator=gen, dtype=D)
    return box.lo + u * (box.hi - box.lo)  # (per, k, n)


@pytest.mark.parametrize("path, metric", [(CARTPOLE, "constant"), (CARTPOLE, "neural"), (UNCERTAIN, "constant")])
def test_every_new_term_encloses_sampled_points(path, metric):
    loop = random_loop(path, 3, metric)
    plant = loop.plant
    gen = torch.Generator().manual_seed(5)
    box = sample_boxes(plant.domain, 64, gen)
    pts = points_in(box, 20, gen)
    with torch.no_grad():
        g_enc, u_enc = plant.g_box(box), controller_value_box(loop.controller, box)
        dg_enc = plant.input_jacobian_box(box, u_enc)
        df_enc, f_enc = plant.jacobian_box(box), plant.f_box(box)
        ub = q_upper_bound(loop, box)
        for s in range(pts.shape[0]):
            x = pts[s]
            p = plant.sample_parameters(x.shape[0], gen)
            u = loop.controller(x)
            assert bool(g_enc.contains(plant.g_at(x, p)).all())
            assert bool(dg_enc.contains(plant.input_jacobian(x, u, p)).all())
            assert bool(df_enc.contains(plant.jacobian(x, p)).all())
            assert bool(f_enc.contains(plant.f(x, p)).all())
            lam = loop.lambda_max(x, p)
            assert bool((lam <= ub + 1e-9 * (1 + ub.abs())).all()), float((lam - ub).max())


def test_point_enclosure_of_q_holds_at_every_parameter_value():
    loop = random_loop(UNCERTAIN, 7)
    plant = loop.plant
    gen = torch.Generator().manual_seed(2)
    x = plant.domain[:, 0] + torch.rand(50, 2, generator=gen, dtype=D) * (plant.domain[:, 1] - plant.domain[:, 0])
    with torch.no_grad():
        enc = q_enclosure_at(loop, x)  # over the whole parameter box
        for _ in range(5):
            p = plant.sample_parameters(50, gen)
            Q = loop.q_matrix(x, p)
            assert bool((enc.lo <= Q + 1e-12).all() and (Q - 1e-12 <= enc.hi).all())


# ------------------------------------------------------------------ uncertain parameters


def scalar_yaml(box: tuple[float, float], rho: float) -> str:
    """xdot = a x + u: with u = -k x the loop contracts at rate k - a; contraction at rate rho
    for every a in the box iff k - a_hi > rho."""
    return f"""
name: scalar
states: [x]
inputs: [u]
parameters: {{a: [{box[0]}, {box[1]}]}}
f: [a*x]
g: [[1]]
equilibrium: {{x: [0]}}
domain: {{x: [-1, 1]}}
certificate: {{rho: {rho}}}
"""


def scalar_loop(box, rho: float, k: float = 2.0) -> ClosedLoop:
    spec = loads_system(scalar_yaml(box, rho))
    return ClosedLoop(spec.plant, linear_controller(spec, [[k]]), ConstantMetric(1, 0.0, torch.eye(1, dtype=D)), rho)


def test_a_parameter_box_inside_the_threshold_is_certified_and_widened_is_falsified():
    # k = 2, rho = 0.5: contraction iff a < 1.5
    loop = scalar_loop((0.5, 1.4), 0.5)
    assert region_search(loop, loop.plant.domain, 1e-9, 5_000, 10).verdict == CERTIFIED
    wide = scalar_loop((0.5, 1.8), 0.5)
    assert region_search(wide, wide.plant.domain, 1e-9, 5_000, 10).verdict != CERTIFIED
    fals = falsify(wide, wide.plant.domain, wide.plant.x_star, 2000, seed=0)
    assert fals["counterexample"] and fals["worst_p"][0] > 1.5
    # the nominal value alone contracts: the counterexample needs the parameter sampling
    with torch.no_grad():
        assert float(wide.lambda_max(torch.tensor([fals["worst_x"]], dtype=D))[0]) < 0


@pytest.fixture(scope="module")
def uncertain_cert(tmp_path_factory):
    out = tmp_path_factory.mktemp("uncertain") / "pu.pt"
    r = CliRunner().invoke(app, ["train", str(UNCERTAIN), "-o", str(out)])
    assert r.exit_code == 0, r.output[-3000:]
    return out


def test_uncertain_certificate_states_the_box_and_the_equilibrium_ball(uncertain_cert):
    cert = load_certificate(uncertain_cert)
    lo, hi = cert.parameters["m"]
    assert lo < 0.135 and hi > 0.165 and hi - lo < 0.03 + 1e-15  # outwards by an ulp
    assert cert.parameters["grav"] == (9.81, 9.81)
    assert cert.record.parameters == {k: list(v) for k, v in cert.system.uncertain.items()} and len(cert.record.parameters) == 2
    roa = cert.record.roa
    r_p = roa["equilibrium_radius_M"]
    assert 0 < r_p < math.sqrt(roa["ellipsoid"]["level"])  # the equilibrium ball lies inside the region
    # the true equilibria (theta_e, 0) of the parameter box's corners lie within d_M <= r_p of x*
    loop, R = cert.loop(), cert.region_of_attraction
    from scipy.optimize import brentq

    for m_ in (0.135, 0.165):
        for c_ in (0.09, 0.11):
            p = torch.tensor([[m_, c_]], dtype=D)

            def omega_dot(th, p=p):
                x = torch.tensor([[th, 0.0]], dtype=D)
                with torch.no_grad():
                    return float(loop.xdot(x, p)[0, 1])
            th = brentq(omega_dot, math.pi / 4 - 1.0, math.pi / 4 + 1.0)
            d = torch.tensor([th - math.pi / 4, 0.0], dtype=D)
            assert math.sqrt(float(d @ R.matrix @ d)) <= r_p


@pytest.mark.slow
def test_uncertain_trajectories_from_the_region_converge_near_x_star(uncertain_cert):
    from scipy.integrate import solve_ivp

    cert = load_certificate(uncertain_cert)
    loop, R = cert.loop(), cert.region_of_attraction
    r_p = cert.record.roa["equilibrium_radius_M"]
    gen = torch.Generator().manual_seed(4)
    L = torch.linalg.cholesky(torch.linalg.inv(R.matrix))
    z = torch.randn(6, 2, generator=gen, dtype=D)
    starts = R.center + math.sqrt(R.level) * 0.99 * (z / z.norm(dim=-1, keepdim=True)) @ L.T
    for x0, p in zip(starts, loop.plant.sample_parameters(6, gen)):
        def F(t, y, p=p):
            with torch.no_grad():
                return loop.xdot(torch.tensor(y, dtype=D)[None], p[None])[0].numpy()
        # 8 s: every run is at its equilibrium to ~1e-7 by then (the same end as at 20 s); DOP853
        # keeps the tolerances with about half of RK45's evaluations
        sol = solve_ivp(F, (0.0, 8.0), x0.numpy(), rtol=1e-9, atol=1e-11, method="DOP853")
        d = sol.y.T - R.center.numpy()
        V = np.sqrt(np.einsum("bi,ij,bj->b", d, R.matrix.numpy(), d))
        assert V.max() <= math.sqrt(R.level) * (1 + 1e-6)  # never leaves the region
        assert V[-1] <= r_p * (1 + 1e-6)  # ends in the equilibrium ball


@pytest.mark.parametrize("box", ["[0.14, 0.16]", "[0.13, 0.17]"])  # the same nominal (midpoint)
def test_a_file_claiming_another_parameter_box_than_the_proof_is_not_certified(uncertain_cert, tmp_path, box):
    rec = read_record(uncertain_cert)
    edited = rec.system_yaml.replace("m: [0.135, 0.165]", f"m: {box}")
    assert edited != rec.system_yaml
    res = verify_edited(uncertain_cert, tmp_path / "edited.pt", system_yaml=edited)
    assert not res.report.certified
    assert any(d.startswith("parameters") for d in res.disagreements)


def test_an_exact_parameter_box_records_nothing_and_the_api_gives_points():
    spec = loads_system(disguised_yaml(0.3).replace("name: disguised", "name: d\nparameters: {k: 2}"))
    assert spec.uncertain == {} and spec.parameter_box == {"k": (2.0, 2.0)}
    assert spec.plant.sample_parameters(4, torch.Generator()) is None


def test_parameter_bounds_are_rounded_outwards():
    spec = loads_system(scalar_yaml((0.1, 0.3), 0.5).replace("a: [0.1, 0.3]", "a: [1/3, 2/3]"))
    lo, hi = spec.uncertain["a"]
    from fractions import Fraction

    assert Fraction(lo) <= Fraction(1, 3) and Fraction(hi) >= Fraction(2, 3)
    spec = loads_system(scalar_yaml((0.1, 0.3), 0.5).replace("a: [0.1, 0.3]", "a: {range: [0.135, 1], nominal: 0.25}"))
    lo, hi = spec.uncertain["a"]
    assert spec.parameters["a"] == 0.25 and Fraction(lo) <= Fraction(135, 1000) and hi >= 1.0


def test_theorem2_refuses_a_state_dependent_g():
    from ccmcert.errors import SpecError

    with pytest.raises(SpecError, match="thm2 needs a constant g"):
        loads_system(disguised_yaml(0.3).replace("certificate: {rho: 0.3}", "certificate: {rho: 0.3, method: thm2}"))


def test_grid_bound_takes_the_parameter_box_into_its_sup():
    """c2 of grid-bound bounds lambda_max(Sym[M df/dx]) at sampled states and parameters."""
    from ccmcert.claims.gridbound import grid_bound
    from ccmcert.model.spec import load_system

    spec = load_system(UNCERTAIN)
    dyn = spec.plant
    metric = ConstantMetric(2, 0.0, torch.tensor(M, dtype=D))
    gb = grid_bound(dyn, metric, 0.5, resolution=41)
    gen = torch.Generator().manual_seed(0)
    x = dyn.domain[:, 0] + torch.rand(4000, 2, generator=gen, dtype=D) * (dyn.domain[:, 1] - dyn.domain[:, 0])
    p = dyn.sample_parameters(4000, gen)
    with torch.no_grad():
        MJ = metric(x) @ dyn.jacobian(x, p)
        lam = torch.linalg.eigvalsh(MJ + MJ.transpose(-1, -2))[..., -1]
    assert float(lam.max()) <= gb.c2
    # the nominal parameters alone give a smaller sup: the box is in it
    with torch.no_grad():
        MJ0 = metric(x) @ dyn.jacobian(x)
    assert float(torch.linalg.eigvalsh(MJ0 + MJ0.transpose(-1, -2))[..., -1].max()) < float(lam.max())


# ------------------------------------------------------------------------ disturbances

DISTURBED = UNCERTAIN.read_text().replace("certificate:", "disturbance: {matrix: [[0], [1]], bound: 0.2}\ncertificate:")


@pytest.fixture(scope="module")
def disturbed_cert(tmp_path_factory):
    d = tmp_path_factory.mktemp("disturbed")
    (d / "pud.yaml").write_text(DISTURBED)
    r = CliRunner().invoke(app, ["train", str(d / "pud.yaml"), "-o", str(d / "pud.pt")])
    assert r.exit_code == 0, r.output[-3000:]
    return d / "pud.pt"


def test_the_tube_follows_from_the_metric_and_the_region(disturbed_cert):
    cert = load_certificate(disturbed_cert)
    assert cert.disturbance["bound"] == 0.2 and cert.disturbance["matrix"].shape == (2, 1)
    roa = cert.record.roa
    tube, level, r_p = roa["disturbance"], roa["ellipsoid"]["level"], roa["equilibrium_radius_M"]
    Mx = np.array(roa["ellipsoid"]["M"])
    E = np.array([[0.0], [1.0]])
    sigma = math.sqrt(np.linalg.eigvalsh(E.T @ Mx @ E)[-1])
    assert sigma <= tube["gain"] <= sigma * (1 + 1e-6)
    assert tube["tube_radius_M"] >= r_p + sigma * 0.2 / 0.5
    assert tube["w_max"] <= (math.sqrt(level) - r_p) * 0.5 / sigma * (1 + 1e-6)  # the file shades by 1e-9
    assert tube["fits"] and tube["w_max"] > 0.2


@pytest.mark.slow
def test_disturbed_rollouts_stay_in_the_region_and_end_in_the_tube(disturbed_cert):
    from ccmcert.sim.simulate import simulate

    cert = load_certificate(disturbed_cert)
    res = simulate(cert, n=12, disturbance=True, t_final=6.0)  # every run is at its end state by t = 4
    assert res.ok and res.disturbance is not None
    R, r = cert.region_of_attraction, res.disturbance["tube_radius_M"]
    for tr in res.trajectories:
        d = tr.x - R.center.numpy()
        v = np.sqrt(np.einsum("ti,ij,tj->t", d, R.matrix.numpy(), d))
        assert v.max() <= math.sqrt(R.level) * (1 + 1e-6)
        assert v[-1] <= r


@pytest.mark.parametrize("field, value", [("w_max", 10.0), ("tube_radius_M", 0.0), ("bound", 0.01)])
def test_an_edited_tube_is_not_certified(disturbed_cert, tmp_path, field, value):
    roa = dict(read_record(disturbed_cert).roa)
    roa["disturbance"] = {**roa["disturbance"], field: value}
    res = verify_edited(disturbed_cert, tmp_path / "edited.pt", roa=roa)
    assert not res.report.certified
    assert any(d.startswith("roa") for d in res.disagreements)


def test_simulate_disturbance_needs_one_in_the_file(uncertain_cert):
    from ccmcert.errors import ConfigError
    from ccmcert.sim.simulate import simulate

    with pytest.raises(ConfigError, match="declares no disturbance"):
        simulate(load_certificate(uncertain_cert), n=2, disturbance=True)


def test_the_once_refused_g_of_x_file_is_a_valid_system():
    from ccmcert.model.spec import load_system

    spec = load_system(ROOT / "tests" / "systems" / "g_depends_on_x.yaml")
    assert not spec.g_constant
    x = torch.tensor([[math.pi / 4, 0.0], [1.0, 0.5]], dtype=D)
    g = spec.plant.g_at(x)
    assert torch.allclose(g[:, 1, 0], x[:, 0] / (0.15 * 0.5**2))


@pytest.mark.slow
def test_simulate_disturbance_on_the_command_line(disturbed_cert, uncertain_cert, tmp_path):
    import inspect

    runner = CliRunner(mix_stderr=False) if "mix_stderr" in inspect.signature(CliRunner.__init__).parameters \
        else CliRunner()
    r = runner.invoke(app, ["simulate", str(disturbed_cert), "--disturbance", "--n", "3", "--t-final", "2",
                            "-o", str(tmp_path / "t.png")])  # the command's output, not the rollouts (above)
    assert r.exit_code == 0, r.output[-2000:]
    flat = " ".join(r.output.split())
    assert "pushing |x - x*|_M up" in flat and "tube" in flat and (tmp_path / "t.png").stat().st_size > 0
    r = runner.invoke(app, ["simulate", str(uncertain_cert), "--disturbance", "--n", "3"])
    assert r.exit_code == 2 and "declares no disturbance" in " ".join(r.stderr.split())


@pytest.mark.slow
def test_simulate_at_sampled_parameters_holds_the_claim(uncertain_cert):
    from ccmcert.sim.simulate import simulate

    cert = load_certificate(uncertain_cert)
    res = simulate(cert, n=8, parameters="sampled", t_final=8.0)  # at its equilibrium to ~1e-7 by then
    assert res.ok
    m = res.parameter_values["m"]
    lo, hi = cert.parameters["m"]
    assert min(m) == lo and max(m) == hi and len(m) == 8  # the corners come first
    R, r_p = cert.region_of_attraction, cert.record.roa["equilibrium_radius_M"]
    ends = np.array([tr.x[-1] for tr in res.trajectories]) - R.center.numpy()
    d = np.sqrt(np.einsum("bi,ij,bj->b", ends, R.matrix.numpy(), ends))
    assert (d <= r_p).all() and d.max() > 1e-3  # the equilibria moved with m, inside the ball
