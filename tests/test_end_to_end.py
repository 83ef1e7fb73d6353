"""End to end through the CLI: train, verify, and an independent check of the claim."""

import json
import math
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

import ccmcert
from ccmcert.cli.cli import app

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


def independent_lambda(cert, dynamics, x, create_graph=False):
    """lambda_max(Q(x)) by autograd through the loaded controller and metric and the
    hand-written `dynamics(x) -> (f, g)`: none of ccmcert's Jacobian code is used."""
    if not x.requires_grad:
        x = x.requires_grad_(True)
    f, g = dynamics(x)
    xdot = f + cert.controller(x) @ g.T
    n = x.shape[-1]
    A = torch.stack([torch.autograd.grad(xdot[:, i].sum(), x, retain_graph=True, create_graph=create_graph)[0]
                     for i in range(n)], 1)
    M = cert.metric(x)
    Mdot = torch.zeros_like(M)
    for i in range(n * M.requires_grad):
        for j in range(n):
            gij = torch.autograd.grad(M[:, i, j].sum(), x, retain_graph=True, allow_unused=True,
                                      create_graph=create_graph)[0]
            if gij is not None:
                Mdot[:, i, j] = (gij * xdot).sum(-1)
    Q = Mdot + M @ A + (M @ A).transpose(1, 2) + 2 * cert.rho * M
    return torch.linalg.eigvalsh(0.5 * (Q + Q.transpose(1, 2)))[:, -1]


def independent_worst(cert, dynamics, samples=20000, corners=1024, ascents=16, steps=30, seed=1):
    """The largest lambda_max(Q) found in X: uniform samples, random corners of X, then
    projected gradient ascent from the worst points."""
    dom = cert.domain
    n = dom.shape[0]
    gen = torch.Generator().manual_seed(seed)
    x = dom[:, 0] + torch.rand(samples, n, generator=gen, dtype=torch.float64) * (dom[:, 1] - dom[:, 0])
    pick = torch.randint(0, 2, (corners, n), generator=gen).to(torch.float64)
    x = torch.cat([x, dom[:, 0] + pick * (dom[:, 1] - dom[:, 0]), cert.x_star[None]])
    lam = independent_lambda(cert, dynamics, x.clone()).detach()
    worst = float(lam.max())
    z = x[lam.topk(ascents).indices].clone()
    step = 0.05 * (dom[:, 1] - dom[:, 0])
    for _ in range(steps):
        z.requires_grad_(True)
        val = independent_lambda(cert, dynamics, z, create_graph=True)
        (grad,) = torch.autograd.grad(val.sum(), z)
        worst = max(worst, float(val.detach().max()))
        with torch.no_grad():
            z = torch.minimum(torch.maximum(z + step * grad.sign(), dom[:, 0]), dom[:, 1])
        step = step * 0.85
    return max(worst, float(independent_lambda(cert, dynamics, z.detach()).detach().max()))


def test_independent_check_of_the_pendulum_claim(pendulum_cert):
    """No x in X found with lambda_max(Q(x)) >= 0, by code independent of ccmcert's bounds."""
    cert = ccmcert.load_certificate(pendulum_cert)
    assert cert.verdict == "CERTIFIED"
    assert independent_worst(cert, hand_written_pendulum) < 0
    # and the equilibrium is exact
    f0, g = hand_written_pendulum(cert.x_star[None])
    assert float((f0 + cert.controller(cert.x_star[None]) @ g.T).norm()) < 1e-12


def hand_written_quadrotor(x):
    vx, vy, vz, f, phi, th, psi = (x[..., k] for k in range(3, 10))
    c, s = torch.cos, torch.sin
    zero = torch.zeros_like(f)
    fx = torch.stack([vx, vy, vz,
                      -f * (c(phi) * s(th) * c(psi) + s(phi) * s(psi)),
                      -f * (c(phi) * s(th) * s(psi) - s(phi) * c(psi)),
                      9.81 - f * c(phi) * c(th), zero, zero, zero, zero], -1)
    g = torch.zeros(10, 4, dtype=torch.float64)
    g[6:, :] = torch.eye(4, dtype=torch.float64)
    return fx, g


@pytest.mark.slow
def test_quadrotor10_certified_with_the_defaults_and_checked_independently(tmp_path):
    out = tmp_path / "q.pt"
    r = run("train", ROOT / "systems/quadrotor10.yaml", "-o", out, "--json")
    assert r.exit_code == 0, r.output
    assert json.loads(r.output)["verdict"] == "CERTIFIED"
    cert = ccmcert.load_certificate(out)
    assert independent_worst(cert, hand_written_quadrotor, samples=20000, corners=2048) < 0
    r = run("verify", out, "--json")
    assert r.exit_code == 0, r.output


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


@pytest.mark.slow
def test_thm2_on_pendulum_explains_structural_limit(tmp_path):
    out = tmp_path / "pt2.pt"
    r = run("train", ROOT / "systems/pendulum.yaml", "--method", "thm2", "--time-limit", 2, "-o", out)
    assert r.exit_code == 1
    assert "under-actuated" in r.output
    r = run("verify", out)
    assert r.exit_code == 1
    assert "under-actuated" in r.output


def test_proof_from_another_build_is_not_certified_and_says_why(pendulum_cert, tmp_path):
    # margins recorded by a build whose bounds differ: every leaf still passes on re-check,
    # but the recorded numbers disagree, so the verdict is UNKNOWN and the message names both builds
    rec = torch.load(pendulum_cert, weights_only=True)
    rec["versions"]["ccmcert"] = "0.0.1"
    m = rec["proof"]["trees"][0]["margins"]
    m["contraction"] = m["contraction"] - 0.25
    old = tmp_path / "old.pt"
    torch.save(rec, old)
    r = run("verify", old, "--json")
    assert r.exit_code == 1
    data = json.loads(r.output)
    assert data["verdict"] == "UNKNOWN"
    assert "written by ccmcert 0.0.1" in data["report"]["reason"] and "--search" in data["report"]["reason"]
    r = run("verify", old, "--search", "--json")  # a fresh search does not rest on the stored proof
    assert r.exit_code == 0, r.output
    assert json.loads(r.output)["verdict"] == "CERTIFIED"
