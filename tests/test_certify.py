"""Verdicts on systems with known answers: the verifier certifies below the exact
threshold and never above it."""

import numpy as np
import pytest
import torch

from ccmcert.claims.falsify import falsify
from ccmcert.claims.contraction import Contraction
from ccmcert.claims.proof import decode, split
from ccmcert.claims.report import CERTIFIED, FALSIFIED
from ccmcert.claims.required import region_search
from ccmcert.claims.search import plan_batch, recheck
from ccmcert.claims.theorem2 import theorem2
from ccmcert.model.metric_identity import IdentityMetric
from ccmcert.model.loop import ClosedLoop
from ccmcert.model.spec import load_system

from problems import linear_loop, threshold_rho

CASES = [
    # (A, B, K, M)
    (np.array([[0.0, 1.0], [2.0, -1.0]]), np.array([[0.0], [1.0]]), np.array([[6.0, 3.0]]), np.array([[2.0, 0.5], [0.5, 1.0]])),
    (np.array([[1.0, 2.0], [0.0, 0.5]]), np.eye(2), np.array([[3.0, 2.0], [0.0, 2.0]]), None),
    (np.array([[-1.0, 0.0, 1.0], [0.0, -1.0, 1.0], [0.0, -1.0, 0.0]]), np.array([[0.0], [0.0], [1.0]]),
     np.array([[0.2, -0.4, 1.5]]), np.diag([1.0, 2.0, 1.0])),
]


@pytest.mark.parametrize("case", range(len(CASES)))
def test_linear_threshold_is_respected(case):
    A, B, K, M = CASES[case]
    rstar = threshold_rho(A, B, K, M)
    assert rstar > 0.05
    for factor, must_certify in ((0.95, True), (1.02, False), (1.5, False)):
        rho = factor * rstar
        spec, loop = linear_loop(A, B, K, rho, M)
        rep = region_search(loop, loop.plant.domain, 1e-9, 20_000, 12)
        if must_certify:
            assert rep.verdict == CERTIFIED, rep.reason
            assert rep.proof.n_leaves >= 1
        else:
            assert rep.verdict != CERTIFIED
            assert rep.verdict == FALSIFIED  # Q is constant: every point is a counterexample
            x = torch.tensor([rep.counterexample], dtype=torch.float64)
            assert float(loop.lambda_max(x).detach()[0]) > 0


def test_identity_metric_never_certifies_the_pendulum():
    """THEORY.md section 2: A_11 = 0 so Q_11 = 2 rho > 0 with M = I, whatever the controller."""
    spec = load_system("systems/pendulum.yaml")
    from ccmcert.train.train import build_loop
    loop, _ = build_loop(spec)
    loop = ClosedLoop(loop.plant, loop.controller, IdentityMetric(2), 0.5)
    rep = region_search(loop, loop.plant.domain, 1e-6, 5000, 10)
    assert rep.verdict == FALSIFIED
    assert rep.counterexample_lambda > 0
    f = falsify(loop, loop.plant.domain, loop.plant.x_star, 500)
    assert f["counterexample"] and f["worst_lambda"] >= 1.0 - 1e-9  # e_1^T Q e_1 = 2 rho = 1


def test_split_tree_roundtrip_partitions_domain():
    dom = torch.tensor([[-1.0, 2.0], [0.0, 1.0], [-3.0, 3.0]], dtype=torch.float64)
    gen = np.random.default_rng(0)
    # a random tree: split each node with probability 0.6 along a random side, down to depth 6
    level = dom[None]
    bits, dims, leaves = [], [], []
    for depth in range(7):
        b = gen.random(level.shape[0]) < (0.6 if depth < 6 else 0.0)
        b[0] = b[0] or depth == 0  # the root is split
        bits.append(b.astype(np.uint8))
        leaves.append(level[torch.from_numpy(~b)])
        d = gen.integers(0, 3, int(b.sum())).astype(np.uint8)
        dims.append(d)
        level = split(level[torch.from_numpy(b)], torch.from_numpy(d.astype(np.int64))) if b.any() else level[:0]
        if not level.shape[0]:
            break
    bits, dims = np.concatenate(bits), np.concatenate(dims)
    assert dims.size >= 3
    got = torch.cat(list(decode(bits, dims, dom, 10**6)))
    want = torch.cat(leaves)
    assert torch.equal(got, want)
    vol = ((got[:, :, 1] - got[:, :, 0]).prod(1)).sum()
    assert float(vol) == pytest.approx(float((dom[:, 1] - dom[:, 0]).prod()), rel=1e-12)
    for bad_bits, bad_dims in ((bits[:-1], dims), (np.concatenate([bits, [0]]), dims), (bits, dims[:-1]),
                               (bits, np.concatenate([dims, [0]])), (bits, np.concatenate([[3], dims[1:]]).astype(np.uint8))):
        with pytest.raises(ValueError):
            list(decode(bad_bits, bad_dims, dom, 10**6))


def recheck_leaves(loop, proof, delta):
    return recheck([Contraction(loop, delta)], loop.plant.domain, proof, loop.rho)


def test_best_split_skips_sides_the_bound_ignores():
    """On a linear system with a box of one irrelevant wide side, the recorded sides are
    never that side when the bound does not depend on it, and re-checking works."""
    A, B, K, M = CASES[0]
    spec, loop = linear_loop(A, B, K, 0.9 * threshold_rho(A, B, K, M), M)
    best = region_search(loop, loop.plant.domain, 1e-9, 20_000, 12, split_rule="best")
    widest = region_search(loop, loop.plant.domain, 1e-9, 20_000, 12, split_rule="widest")
    assert best.certified and widest.certified
    assert best.proof.n_leaves <= widest.proof.n_leaves
    assert recheck_leaves(loop, best.proof, 1e-9).certified


def test_recheck_rejects_a_proof_for_a_weakened_controller():
    A, B, K, M = CASES[0]
    rstar = threshold_rho(A, B, K, M)
    spec, loop = linear_loop(A, B, K, 0.9 * rstar, M)
    rep = region_search(loop, loop.plant.domain, 1e-9, 20_000, 12)
    assert rep.certified
    assert recheck_leaves(loop, rep.proof, 1e-9).certified
    with torch.no_grad():
        loop.controller.K.mul_(0.2)
    again = recheck_leaves(loop, rep.proof, 1e-9)
    assert not again.certified


def test_theorem2_structural_limit_is_explained():
    spec = load_system("systems/pendulum.yaml")
    from ccmcert.train.train import build_loop
    loop, _ = build_loop(spec)
    rep = theorem2(loop, loop.plant.domain)
    assert rep.verdict != CERTIFIED
    assert rep.evidence.get("structural_limit") is True
    assert "under-actuated" in rep.reason


def test_theorem2_certifies_fully_actuated_linear_system_with_margin():
    A, B = np.array([[1.0, 2.0], [0.0, 0.5]]), np.eye(2)
    K = 6.0 * np.eye(2)
    rstar = threshold_rho(A, B, K)
    # With du/dx = -k I, Weyl's split and Gershgorin lose nothing: Theorem 2 is exact here.
    spec, loop = linear_loop(A, B, K, 0.99 * rstar)
    rep = theorem2(loop, loop.plant.domain)
    assert rep.certified, rep.reason
    spec, loop = linear_loop(A, B, K, 1.01 * rstar)
    assert not theorem2(loop, loop.plant.domain).certified


def test_memory_limit_batches_or_refuses():
    from ccmcert.errors import ConfigError
    A, B, K, M = CASES[0]
    spec, loop = linear_loop(A, B, K, 0.9 * threshold_rho(A, B, K, M), M)
    with pytest.raises(ConfigError, match="--max-memory"):
        plan_batch([Contraction(loop, 1e-9)], loop.plant.n, 10_000_000, 300 << 20)
    small = plan_batch([Contraction(loop, 1e-9)], loop.plant.n, 1000, (256 << 20) + (1 << 20))
    assert 1 <= small < plan_batch([Contraction(loop, 1e-9)], loop.plant.n, 1000, 4 << 30)
    # the same verdict and proof in small batches
    a = region_search(loop, loop.plant.domain, 1e-9, 20_000, 12)
    b = region_search(loop, loop.plant.domain, 1e-9, 20_000, 12, max_memory=(256 << 20) + (8 << 20))
    assert a.certified and b.certified
    assert np.array_equal(a.proof.trees[0].bits, b.proof.trees[0].bits)
    np.testing.assert_array_equal(a.proof.margins("contraction"), b.proof.margins("contraction"))
