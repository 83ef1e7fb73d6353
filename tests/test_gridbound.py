import json
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from ccmcert.cli.cli import app
from ccmcert.claims.gridbound import grid_bound
from ccmcert.model.metric_constant import ConstantMetric
from ccmcert.model.metric_identity import IdentityMetric
from ccmcert.model.spec import load_system

ROOT = Path(__file__).resolve().parents[1]


def test_pendulum_widened_c2_is_sound_and_tight(tmp_path):
    text = (ROOT / "systems/pendulum.yaml").read_text().replace("theta: [pi/4 - 1.5, pi/4 + 1.5]", "theta: [-pi, pi]")
    p = tmp_path / "wide.yaml"
    p.write_text(text)
    r = CliRunner().invoke(app, ["grid-bound", str(p), "--json"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.output)
    assert 18.125 <= d["c2"] <= 19.03
    assert 18.125 <= d["c2_grid"] <= 19.03
    assert d["c2_interval"] >= 18.125
    assert d["covering_radius"] > 0 and d["lipschitz"][0] == pytest.approx(2 * 9.81 / 0.5, rel=1e-9)


@pytest.mark.parametrize("name", ["pendulum", "inverted_pendulum", "manchester3d"])
def test_c2_bounds_dense_samples(name):
    spec = load_system(ROOT / f"systems/{name}.yaml")
    dyn = spec.plant
    gen = torch.Generator().manual_seed(0)
    P = torch.randn(spec.n, spec.n, generator=gen, dtype=torch.float64)
    for metric in (IdentityMetric(spec.n), ConstantMetric(spec.n, 0.1, P @ P.T + torch.eye(spec.n, dtype=torch.float64))):
        rep = grid_bound(dyn, metric, 0.3, resolution=41)
        dom = dyn.domain
        x = dom[:, 0] + torch.rand(50000, spec.n, generator=gen, dtype=torch.float64) * (dom[:, 1] - dom[:, 0])
        with torch.no_grad():
            MD = metric(x) @ dyn.jacobian(x)
            lam = torch.linalg.eigvalsh(MD + MD.transpose(1, 2))[:, -1]
            lamM = torch.linalg.eigvalsh(metric(x[:1]))[0, -1]
        assert float(lam.max()) <= rep.c2_interval
        assert rep.c2_grid is None or float(lam.max()) <= rep.c2_grid
        assert rep.c1 >= 2 * 0.3 * float(lamM)
        assert rep.c2 == min(v for v in (rep.c2_grid, rep.c2_interval) if v is not None)


def test_non_smooth_dynamics_get_no_lipschitz_grid():
    # df/dx = [[0, 1], [3 sign(x1 - 0.3), -1]]: CasADi's d2f/dx2 is zero, so a grid with
    # "Lipschitz constant 0" would report the value at one point. Only cells may count.
    spec = load_system(ROOT / "tests/systems/kink.yaml")
    assert not spec.plant.smooth
    assert load_system(ROOT / "systems/pendulum.yaml").plant.smooth
    rep = grid_bound(spec.plant, IdentityMetric(2), 0.1, resolution=41)
    assert rep.c2_grid is None
    S = torch.tensor([[0.0, 4.0], [4.0, -2.0]], dtype=torch.float64)  # Sym(df/dx) for x1 > 0.3
    assert rep.c2 >= float(torch.linalg.eigvalsh(S)[-1])
