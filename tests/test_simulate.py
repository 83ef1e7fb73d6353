"""`ccmcert.sim.simulate` and the `simulate` command, on a pendulum certificate trained here
(a short run: the LQR-prestabilized controller certifies in the first round)."""

from __future__ import annotations

import csv
import copy
import dataclasses
import json
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from ccmcert.artifact import artifact
from ccmcert.cli.cli import app
from ccmcert.sim.figures import plot
from ccmcert.sim.simulate import simulate, write_csv
from ccmcert.model.spec import load_system
from ccmcert.train.train import record_from_training, train

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()


@pytest.fixture(scope="module")
def cert_path(tmp_path_factory) -> Path:
    spec = load_system(ROOT / "systems" / "pendulum.yaml")
    spec = spec.with_overrides(train=dataclasses.replace(spec.train, steps=20, batch=256, falsify=2000))
    result = train(spec)
    assert result.report.certified, result.report.reason
    path = tmp_path_factory.mktemp("cert") / "pendulum.pt"
    artifact.save(record_from_training(spec, result)[0], path)
    return path


@pytest.fixture(scope="module")
def cert(cert_path):
    return artifact.load_certificate(cert_path)


@pytest.fixture(scope="module")
def run(cert):
    """8 starts in the certified region plus one outside the domain, with the LQR baseline."""
    return simulate(cert, x0=[[3.0, 0.0]], n=8, t_final=3.0, compare="lqr", seed=1)


def _tampered(cert_path: Path, tmp_path: Path, **roa_changes) -> Path:
    rec = artifact.read_record(cert_path)
    if roa_changes.pop("uncertified", False):
        rec = rec.replace(roa=None, verdict={**rec.verdict, "verdict": "UNKNOWN"})
    else:
        rec = rec.replace(roa={**rec.roa, **roa_changes})
    out = tmp_path / "tampered.pt"
    artifact.save(rec, out)
    return out


@pytest.mark.slow
def test_starts_in_region_satisfy_the_bound_and_converge(cert, run):
    assert len(run.trajectories) == 9 and len(run.baseline) == 9
    inside = [tr for tr in run.trajectories if tr.started_in_region]
    assert len(inside) == 8
    x_star = torch.tensor(run.x_star, dtype=torch.float64)
    for tr in inside:
        assert tr.started_in_domain and tr.stayed_in_domain and not tr.diverged
        assert tr.bound_held and tr.metric_bound_held
        assert tr.bound_ratio is not None and tr.bound_ratio <= 1.0
        assert tr.converged and tr.final_distance <= 1e-2 * tr.initial_distance
        assert float((torch.tensor(tr.x[-1]) - x_star).norm()) == pytest.approx(tr.final_distance)
        assert tr.decay_rate is not None and tr.decay_rate >= cert.rho
        assert tr.error_estimate < 1e-4
    assert run.ok and not run.violations
    assert not any(b.diverged for b in run.baseline)  # plain LQR is slower: not all within 1% by T = 3
    assert run.baseline_gain is not None and "RK4" in run.integrator and run.dt > 0


def test_start_outside_the_domain_is_reported(run):
    tr = run.trajectories[0]
    assert tr.x0 == [3.0, 0.0]
    assert not tr.started_in_domain and not tr.started_in_region and not tr.stayed_in_domain
    assert tr.left_domain_at == 0.0 and not tr.violates_certificate
    assert any("outside the domain" in w and "[0]" in w for w in run.warnings)
    assert run.to_dict()["trajectories"][0]["started_in_domain"] is False


@pytest.mark.slow
def test_figure_and_csv(cert, run, tmp_path):
    png = tmp_path / "sim.png"
    plot(cert, run, png)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    plot(cert, run, tmp_path / "sim.svg")
    assert (tmp_path / "sim.svg").read_text()[:200].lstrip().startswith("<?xml")
    path = tmp_path / "sim.csv"
    rows = write_csv(run, path)
    with open(path, newline="") as fh:
        table = list(csv.reader(fh))
    assert table[0] == ["traj", "controller", "t", "x_1", "x_2", "u_1"]
    assert len(table) - 1 == rows == sum(len(tr.t) for tr in run.trajectories + run.baseline)
    assert {r[1] for r in table[1:]} == {"nn", "lqr"}
    assert {int(r[0]) for r in table[1:]} == set(range(9))
    first = [r for r in table[1:] if r[0] == "0" and r[1] == "nn"]
    assert float(first[0][2]) == 0.0 and float(first[0][3]) == 3.0
    assert float(first[-1][2]) == pytest.approx(run.t_final)


@pytest.mark.slow
def test_divergence_is_stopped_and_shown(cert, tmp_path):
    # A destabilizing controller in place of the certified one: positive velocity feedback.
    u_star = cert.system.plant.u_star
    ctrl = copy.deepcopy(cert.controller)
    with torch.no_grad():  # u = u* + 5 omega: the network off, the gain's sign turned
        ctrl.W_o.zero_()
        ctrl.K.copy_(torch.tensor([[0.0, -5.0]], dtype=torch.float64))
    bad = dataclasses.replace(cert, controller=ctrl)
    assert torch.allclose(ctrl(torch.tensor([[0.3, 0.7]], dtype=torch.float64)), u_star + 5.0 * 0.7)
    res = simulate(bad, x0=[[0.8, 0.1]], n=0, t_final=0.5, compare="open-loop")
    tr = res.trajectories[0]
    assert tr.diverged and tr.diverged_at is not None and tr.diverged_at < 0.5
    assert tr.final_distance == float("inf") and not tr.converged and tr.bound_held is False
    assert tr.violates_certificate and not res.ok
    assert torch.isnan(torch.tensor(tr.x[-1])).all()
    assert torch.isfinite(torch.tensor(tr.x[:-1])).any()  # its last finite state is kept
    assert res.baseline[0].converged is False and not res.baseline[0].diverged  # u = u*: slow, damped
    plot(bad, res, tmp_path / "div.png")
    rows = write_csv(res, tmp_path / "div.csv")
    assert rows < 2 * len(tr.t)  # the diverged run's rows after the divergence are left out


@pytest.mark.slow
def test_cli_certified_run_json_and_files(cert_path, tmp_path):
    fig, table = tmp_path / "p.png", tmp_path / "p.csv"
    r = runner.invoke(app, ["simulate", str(cert_path), "--n", "3", "--t-final", "1", "--compare", "lqr",
                            "--x0=-0.5,1", "-o", str(fig), "--csv", str(table), "--json"])
    assert r.exit_code == 0, r.output
    data = json.loads(r.stdout)
    assert data["ok"] is True and data["violations"] == [] and data["compare"] == "lqr"
    assert len(data["trajectories"]) == 4 and data["trajectories"][0]["x0"] == [-0.5, 1.0]
    assert data["figure"] == str(fig) and fig.exists() and table.exists()
    r = runner.invoke(app, ["simulate", str(cert_path), "--n", "2", "--t-final", "1"])
    assert r.exit_code == 0, r.output
    assert "bound held" in r.output and "fixed-step RK4" in r.output


@pytest.mark.parametrize("args, message", [
    (["--x0", "1,2,3"], "expected 2"),
    (["-o", "fig.jpg"], "allowed: .png, .svg, .pdf"),
    (["--compare", "pid"], "allowed: lqr, open-loop, none"),
    (["--from", "box"], "allowed: roa, domain"),
    (["--n", "0"], "at least one"),
])
def test_cli_bad_input_exits_2(cert_path, args, message):
    r = runner.invoke(app, ["simulate", str(cert_path), "--t-final", "0.1", *args])
    assert r.exit_code == 2 and message in r.output


def test_cli_missing_file_exits_2(tmp_path):
    r = runner.invoke(app, ["simulate", str(tmp_path / "none.pt")])
    assert r.exit_code == 2 and "no such file" in r.output


def test_cli_broken_bound_exits_1(cert_path, tmp_path):
    # A file claiming an overshoot below 1: the bound fails at once from any start but x*.
    path = _tampered(cert_path, tmp_path, overshoot=0.05)
    r = runner.invoke(app, ["simulate", str(path), "--n", "2", "--t-final", "0.2"])
    assert r.exit_code == 1, r.output
    assert "CERTIFICATE VIOLATED" in r.output


def test_uncertified_file_samples_the_domain(cert_path, tmp_path):
    path = _tampered(cert_path, tmp_path, uncertified=True)
    r = runner.invoke(app, ["simulate", str(path), "--n", "3", "--t-final", "0.2", "--json"])
    assert r.exit_code == 0, r.output
    data = json.loads(r.stdout)
    assert "domain" in data["sampled_from"] and any("not certified" in w for w in data["warnings"])
    assert all(t["bound_held"] is None and t["started_in_domain"] for t in data["trajectories"])
