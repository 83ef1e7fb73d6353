"""End to end through the CLI: train, verify, and an independent check of the claim."""

import json
import math
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

import ccmcert
from ccmcert.cli import app

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()


def run(*args):
    return runner.invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def pendulum_cert(tmp_path_factory):
    out = tmp_path_factory.mktemp("pend") / "p.pt"
    r = run("train", ROOT / "systems/pendulum.yaml", "-o", out)
    assert r.exit_code == 0, r.output
    return out


def hand_written_pendulum(x):
    grav, m, l, c = 9.81, 0.15, 0.5, 0.1
    th, om = x[..., 0], x[..., 1]
    return torch.stack([om, (-m * grav * l * torch.sin(th) - c * om) / (m * l * l)], -1), \
        torch.tensor([[0.0], [1.0 / (m * l * l)]], dtype=torch.float64)


def test_train_then_verify_pendulum(pendulum_cert):
    r = run("verify", pendulum_cert, "--falsify", 100000, "--json")
    assert r.exit_code == 0, r.output
    data = json.loads(r.output)
    assert data["verdict"] == "CERTIFIED"
    assert data["disagreements"] == []
    assert data["falsifier"]["worst_lambda"] < 0
    roa = data["report"]["roa"]
    assert roa["ball_radius"] > 0 and roa["overshoot"] >= 1


def test_independent_check_of_the_pendulum_claim(pendulum_cert):
    """Autograd through the loaded controller and metric, hand-written dynamics:
    no sampled x in X has lambda_max(Q(x)) >= 0."""
    cert = ccmcert.load_certificate(pendulum_cert)
    assert cert.verdict == "CERTIFIED"
    dom = cert.domain
    gen = torch.Generator().manual_seed(1)
    x = dom[:, 0] + torch.rand(20000, 2, generator=gen, dtype=torch.float64) * (dom[:, 1] - dom[:, 0])
    corners = torch.cartesian_prod(dom[0], dom[1])
    x = torch.cat([x, corners, cert.x_star[None]]).requires_grad_(True)
    f, g = hand_written_pendulum(x)
    u = cert.controller(x)
    xdot = f + u @ g.T
    n = 2
    A = torch.stack([torch.autograd.grad(xdot[:, i].sum(), x, retain_graph=True)[0] for i in range(n)], 1)
    M = cert.metric(x)
    Mdot = torch.zeros_like(M)
    for i in range(n * M.requires_grad):
        for j in range(n):
            gij = torch.autograd.grad(M[:, i, j].sum(), x, retain_graph=True, allow_unused=True)[0]
            if gij is not None:
                Mdot[:, i, j] = (gij * xdot).sum(-1)
    Q = Mdot + M @ A + (M @ A).transpose(1, 2) + 2 * cert.rho * M
    lam = torch.linalg.eigvalsh(Q.detach())[:, -1]
    assert float(lam.max()) < 0
    # and the equilibrium is exact
    f0, _ = hand_written_pendulum(cert.x_star[None])
    assert float((f0 + cert.controller(cert.x_star[None]) @ g.T).norm()) < 1e-12


def test_controller_change_is_never_certified(pendulum_cert, tmp_path):
    rec = torch.load(pendulum_cert, weights_only=True)
    rec["controller"]["state"]["K"] = -rec["controller"]["state"]["K"]
    bad = tmp_path / "bad.pt"
    torch.save(rec, bad)
    r = run("verify", bad, "--json")
    assert r.exit_code == 1
    assert json.loads(r.output)["verdict"] in ("FALSIFIED", "UNKNOWN")


def test_thm2_fully_actuated_certifies_globally(tmp_path):
    out = tmp_path / "co.pt"
    r = run("train", ROOT / "systems/coupled_oscillators.yaml", "--method", "thm2", "-o", out)
    assert r.exit_code == 0, r.output
    r = run("verify", out, "--json")
    assert r.exit_code == 0, r.output
    data = json.loads(r.output)
    assert data["numbers"]["eta"] == pytest.approx(-(data["numbers"]["c1"] + data["numbers"]["c2"]))
    assert data["report"]["roa"]["ball_radius"] in (math.inf, "inf")


def test_thm2_on_pendulum_explains_structural_limit(tmp_path):
    out = tmp_path / "pt2.pt"
    r = run("train", ROOT / "systems/pendulum.yaml", "--method", "thm2", "--time-limit", 2, "-o", out)
    assert r.exit_code == 1
    assert "under-actuated" in r.output
    r = run("verify", out)
    assert r.exit_code == 1
    assert "under-actuated" in r.output
