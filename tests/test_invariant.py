"""Invariant regions that are unions of leaves (ccmcert.region.invariant, docs/theory.md section 12):
saturated trajectories from sampled points of the region stay in it and converge within the
stated bound, on a plant whose answer is known (a double integrator, where no union of boxes in
the state's own coordinates can be invariant); the face geometry on hand-made partitions; the
frame's inverse enclosure; edited regions refused by `check`; and the command line."""

from __future__ import annotations

import json
import math
from pathlib import Path

import mpmath
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from ccmcert.artifact import artifact
from ccmcert.cli.cli import app
from ccmcert.errors import ConfigError
from ccmcert.region import frame as fr
from ccmcert.region import invariant as inv
from ccmcert.region import leaves as lv
from ccmcert.sim.simulate import region_rollouts

from problems import linear_loop, trained

ROOT = Path(__file__).resolve().parents[1]
D = torch.float64
runner = CliRunner()
SMALL = inv.InvariantOptions(max_leaves=2500, rounds=3, frames=("modal",))
pytestmark = pytest.mark.usefixtures("one_thread")


def _trained(name: str, folder: Path) -> Path:
    return trained(ROOT / "tests" / "systems" / f"{name}.yaml", folder)


@pytest.fixture(scope="module")
def cert_path(tmp_path_factory) -> Path:
    return _trained("linear2", tmp_path_factory.mktemp("inv"))


@pytest.fixture(scope="module")
def cert(cert_path):
    return artifact.load_certificate(cert_path)


@pytest.fixture(scope="module")
def region(cert):
    return inv.find(cert.loop(), cert.delta, cert.domain, SMALL)


def _sample(region, k: int, seed: int = 0) -> torch.Tensor:
    """k points drawn in the member leaves (mapped to x), kept where `contains` agrees."""
    g = torch.Generator().manual_seed(seed)
    mem = region.leaves[region.member]
    i = torch.randint(0, mem.shape[0], (k,), generator=g)
    z = mem[i, :, 0] + torch.rand(k, mem.shape[1], generator=g, dtype=D) * (mem[i, :, 1] - mem[i, :, 0])
    x = z @ torch.linalg.inv(region.frame.T).T + region.frame.x_star
    return x[region.contains(x)]


def _rollouts(cert, region, x: torch.Tensor, p: torch.Tensor | None = None, dt: float = 0.01, T: float = 12.0):
    """(left R at some step, worst |x - x*|_M / bound, worst distance of u past U) of saturated RK4."""
    r = region_rollouts(cert, region, x, p, dt, T)
    return r.left_region, r.bound_ratio_max, r.input_over_limit_max


def test_saturated_trajectories_from_the_region_stay_in_it_and_converge_within_the_bound(cert, region):
    assert region is not None and region.frame.name == "modal"
    x = _sample(region, 400)
    assert x.shape[0] > 300
    left, ratio, over = _rollouts(cert, region, x)
    assert left == 0                 # forward invariant
    assert ratio <= 1.0 + 1e-9       # |x(t) - x*|_M <= exp(-rho t) L(B)
    assert over <= 0.0               # the actuator never saturates on R


def test_the_region_is_larger_than_the_ellipsoid_and_its_volume_is_the_members(cert, region):
    z = region.leaves[region.member]
    vol_z = float((z[..., 1] - z[..., 0]).prod(-1).sum())
    assert region.volume == pytest.approx(vol_z / abs(float(torch.linalg.det(region.frame.T))), rel=1e-9)
    assert region.volume <= vol_z / abs(float(torch.linalg.det(region.frame.T)))
    assert region.volume > cert.region_of_attraction.volume
    # Monte Carlo: the share of X's points that `contains` is the volume's share
    x = cert.domain[:, 0] + torch.rand(200_000, 2, dtype=D, generator=torch.Generator().manual_seed(1)) * 4.0
    assert float(region.contains(x).double().mean()) == pytest.approx(region.share, abs=0.01)


def test_no_union_of_boxes_in_the_state_frame_holds_a_kinematic_row(cert):
    """docs/theory.md 12.3: p' = v leaves every bounded union of boxes in (p, v) with volume."""
    state = inv.InvariantOptions(max_leaves=2500, rounds=2, frames=("state",))
    assert inv.find(cert.loop(), cert.delta, cert.domain, state) is None


def test_uncertain_damping_holds_at_every_corner_of_the_parameter_box(tmp_path):
    c = artifact.load_certificate(_trained("linear2_damping", tmp_path))
    region = inv.find(c.loop(), c.delta, c.domain, SMALL)
    assert region is not None
    x = _sample(region, 200, seed=3)
    for damping in (0.4, 0.6):
        left, ratio, over = _rollouts(c, region, x, torch.tensor([damping], dtype=D), T=8.0)
        assert (left, over <= 0.0) == (0, True) and ratio <= 1.0 + 1e-9


def _facts(cert, region):
    return inv._facts(cert.loop(), cert.delta, region.frame, cert.domain, region.leaves)


def test_check_recomputes_the_region_and_refuses_edits(cert, region):
    loop, dom, f = cert.loop(), cert.domain, region.frame
    again = inv.check(loop, cert.delta, dom, f, region.bits, region.dims, region.member.numpy())
    assert again.volume == region.volume and bool((again.member == region.member).all())
    facts = _facts(cert, region)
    member = region.member.clone()

    def refused(m, bits=region.bits, dims=region.dims, match=""):
        with pytest.raises(ConfigError, match=match):
            inv.check(loop, cert.delta, dom, f, bits, dims, np.asarray(m))

    outside = lv.exposed(len(member), 2, facts.pairs, member, facts.boundary)
    neighbour = torch.nonzero(~member & ~facts.leaf_ok).flatten()
    refused(member | torch.nn.functional.one_hot(neighbour[0], len(member)).bool(), match="does not discharge")
    peeled = torch.nonzero(~member & facts.leaf_ok & (~facts.face_ok).any(-1)).flatten()
    k = next(int(i) for i in peeled if bool(inv.lv.reachable(len(member), facts.pairs, member | (torch.arange(len(member)) == i),
                                                                 facts.seeds)[i]))
    refused(member | (torch.arange(len(member)) == k), match="exposed face")
    m = member.clone()
    m[facts.seeds[0]] = False
    refused(m, match="x\\*")
    refused(member[:-1], match="flags")
    refused(member, bits=region.bits[:-3], match="split tree")
    assert outside.any()


def test_check_refuses_a_member_cut_off_from_x_star(cert, region):
    facts = _facts(cert, region)
    N = len(region.member)
    lone = torch.zeros(N, dtype=torch.bool)
    lone[facts.seeds] = True
    far = torch.nonzero(region.member & ~lv.reachable(N, facts.pairs, lone, facts.seeds)).flatten()
    # members not adjacent to the seeds' leaves: keep the seeds and one far member only
    m = lone.clone()
    m[far[-1]] = True
    with pytest.raises(ConfigError, match="joined to x\\*|exposed face"):
        inv.check(cert.loop(), cert.delta, cert.domain, region.frame, region.bits, region.dims, m.numpy())


def _grid(n_side: int) -> torch.Tensor:
    """The n_side x n_side grid of [0, n_side]^2, the first cell split in two along side 0."""
    cells = [[[i, i + 1], [j, j + 1]] for j in range(n_side) for i in range(n_side)]
    cells = [[[0, 0.5], [0, 1]], [[0.5, 1], [0, 1]]] + cells[1:]
    return torch.tensor(cells, dtype=D)


def test_exposed_faces_and_adjacency_on_a_hand_made_partition():
    leaves = _grid(3)
    dom = torch.tensor([[0.0, 3.0], [0.0, 3.0]], dtype=D)
    pairs = lv.across(leaves)
    adj = {(int(i), int(f), int(j)) for i, f, j in zip(*pairs)}
    assert (0, 1, 1) in adj and (1, 0, 0) in adj        # the two halves of the first cell
    assert (0, 3, 4) in adj and (1, 3, 4) in adj        # both halves lie under cell (0, 1)
    assert (4, 2, 0) in adj and (4, 2, 1) in adj
    assert all(i != j for i, _, j in adj) and len(adj) == 2 * (12 + 2)   # the grid's 12 edges, 2 more from the split
    member = torch.zeros(len(leaves), dtype=torch.bool)
    member[[0, 1, 2, 4]] = True                          # the first row's two cells and the cell above the split one
    ex = lv.exposed(len(leaves), 2, pairs, member, lv.on_boundary(leaves, dom))
    assert ex[4].tolist() == [True, True, False, True]   # left: X's side; right: cell (1, 1) is out; below: both halves in
    assert ex[1].tolist() == [False, False, True, False]
    assert ex[2].tolist() == [False, True, True, True]
    lone = member.clone()
    lone[2] = False
    lone[8] = True
    assert lv.reachable(len(leaves), pairs, lone, torch.tensor([0]))[8].item() is False


def test_chain_lengths_sum_the_diameters_along_the_shortest_chain():
    leaves = _grid(3)
    pairs = lv.across(leaves)
    member = torch.ones(len(leaves), dtype=torch.bool)
    diam = torch.linspace(1.0, 2.0, len(leaves), dtype=D)
    L = lv.chain_lengths(len(leaves), pairs, member, torch.tensor([0]), diam)
    assert float(L[0]) >= float(diam[0])
    assert float(L[2]) == pytest.approx(float(diam[0] + diam[1] + diam[2]), rel=1e-12)   # 0 -> 1 -> 2 (cell (1, 0))
    assert float(L[2]) >= float(diam[0] + diam[1] + diam[2])


def test_the_inverse_enclosure_contains_the_exact_inverse():
    g = torch.Generator().manual_seed(4)
    for n in (2, 3, 6):
        T = torch.randn(n, n, generator=g, dtype=D) + 2 * torch.eye(n, dtype=D)
        S = fr.inverse_enclosure(T)
        mpmath.mp.dps = 50
        exact = mpmath.matrix(T.tolist()) ** -1
        for i in range(n):
            for j in range(n):
                assert S.lo[i, j].item() <= exact[i, j] <= S.hi[i, j].item()
    with pytest.raises(fr.SingularFrame):
        fr.inverse_enclosure(torch.tensor([[1.0, 1.0], [1.0, 1.0 + 1e-17]], dtype=D))


def test_a_face_sees_the_flow_leave_and_a_kinematic_face_may_end_at_zero(cert):
    loop = cert.loop()
    ident = fr.identity(loop.controller.x_star.detach())
    box = lambda p, v: torch.tensor([[p, v]], dtype=D)  # noqa: E731
    up = inv.face_passes(loop, ident, box([0.5, 1.0], [-1.0, 0.0]))[0]
    assert bool(up[1])          # the face p = 1 with v in [-1, 0]: p' = v <= 0, exactly 0 at its end
    down = inv.face_passes(loop, ident, box([0.5, 1.0], [0.0, 0.5]))[0]
    assert not bool(down[1])    # the face p = 1 with v in [0, 0.5]: p' = v > 0 leaves


def test_refusals_name_the_reason(cert, tmp_path):
    loop = cert.loop()
    wide = cert.domain.clone()
    wide[0, 1] = math.inf
    with pytest.raises(inv.NotApplicable, match="infinite"):
        inv.find(loop, cert.delta, wide)
    d = artifact.load_certificate(_trained("linear2_uncertain", tmp_path))
    with pytest.raises(inv.NotApplicable, match="disturbance"):
        inv.find(d.loop(), d.delta, d.domain)


def test_cli_prints_the_region_writes_the_figure_and_gives_exit_codes(cert_path, tmp_path):
    fig = tmp_path / "roa.png"
    r = runner.invoke(app, ["roa", str(cert_path), "--max-leaves", "1500", "--rounds", "2", "--frame", "modal",
                            "--json", "--figure", str(fig)])
    assert r.exit_code == 0, r.output
    data = json.loads(r.stdout)
    assert data["verdict"] == "CERTIFIED" and data["region"]["frame"] == "modal"
    assert data["region"]["volume"] > 0 and 0 < data["region"]["share_of_X"] <= 1
    assert fig.stat().st_size > 10_000
    r = runner.invoke(app, ["roa", str(cert_path), "--max-leaves", "800", "--rounds", "1", "--frame", "state"])
    assert r.exit_code == 1 and "NO REGION" in r.output
    r = runner.invoke(app, ["roa", str(cert_path), "--frame", "polar"])
    assert r.exit_code == 2 and "--frame" in r.output
    bad = tmp_path / "bad.pt"
    bad.write_bytes(cert_path.read_bytes()[:-100])
    assert runner.invoke(app, ["roa", str(bad)]).exit_code == 2


def test_the_union_with_the_ellipsoid_counts_only_leaves_that_miss_it(cert, region):
    ell = cert.region_of_attraction
    extra = inv.outside_ellipsoid(region, ell.center, cert.metric.fixed().detach(), ell.level)
    x = cert.domain[:, 0] + torch.rand(200_000, 2, dtype=D, generator=torch.Generator().manual_seed(2)) * 4.0
    in_r, in_e = region.contains(x), ell.contains(x)
    assert 0.0 < extra <= float((in_r & ~in_e).double().mean()) * 16.0 + 0.05
    assert ell.volume + extra <= float((in_r | in_e).double().mean()) * 16.0 + 0.05


def test_the_determinant_bound_is_above_the_exact_determinant():
    g = torch.Generator().manual_seed(5)
    mpmath.mp.dps = 50
    for n in (1, 2, 3, 6):
        for _ in range(20):
            T = torch.randn(n, n, generator=g, dtype=D)
            exact = abs(mpmath.det(mpmath.matrix(T.tolist())))
            assert fr.det_abs_upper(T) >= exact
            assert fr.det_abs_upper(T) <= exact * (1 + 1e-9) + 1e-300 or exact < 1e-8
    assert fr.det_abs_upper(torch.tensor([[1.0, 2.0], [2.0, 4.0]], dtype=D)) == math.inf


def test_the_modal_frame_pairs_each_eigenvalue_with_its_conjugate():
    A = torch.block_diag(torch.tensor([[-1.0, 2.0], [-2.0, -1.0]]), torch.tensor([[-1.0, 3.0], [-3.0, -1.0]])).to(D)
    f = fr.modal(A, torch.zeros(4, dtype=D))
    assert f is not None
    rotated = f.T @ A @ torch.linalg.inv(f.T)
    for i in (0, 2):  # two [[a, b], [-b, a]] blocks, nothing between them
        block = rotated[i:i + 2, i:i + 2]
        assert abs(float(block[0, 0] - block[1, 1])) < 1e-9 and abs(float(block[0, 1] + block[1, 0])) < 1e-9
    assert float(rotated[:2, 2:].abs().max()) < 1e-9 and float(rotated[2:, :2].abs().max()) < 1e-9


def test_the_state_frame_is_left_out_for_a_kinematic_row_unless_asked_for(cert):
    loop = cert.loop()
    assert inv.kinematic_row(loop, cert.domain) == 0          # p' = v
    assert [f.name for f in inv.frames(loop, ("modal", "state"), cert.domain)] == ["modal"]
    assert [f.name for f in inv.frames(loop, ("state",), cert.domain)] == ["state"]


def test_a_decoupled_stable_plant_has_all_of_x_as_its_region_in_the_state_frame():
    """x' = -x on [-1, 1]^2 with M = I: X itself contracts at rho = 0.5 and the flow enters it on
    every face, so the state frame's region is X, and the plant has no kinematic row."""
    spec, loop = linear_loop(-np.eye(2), [[1.0], [0.0]], [[0.0, 0.0]], 0.5)
    dom = torch.as_tensor(spec.domain, dtype=D)
    assert inv.kinematic_row(loop, dom) is None
    r = inv.find(loop, 1e-6, dom, inv.InvariantOptions(max_leaves=200, frames=("state",)))
    assert r is not None and r.volume == pytest.approx(4.0, rel=1e-12) and r.volume <= 4.0
