"""The obligation contract (issue 27): a second kind of obligation, tests/toy_obligation.py
(one module and its registration), goes through the search, the re-check, the proof and the
worker processes exactly as contraction does, and the search knows neither by type."""

from __future__ import annotations

import ast
import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch
from toy_obligation import Parabola

from ccmcert.claims import obligations

from ccmcert.parallel import parallel
from ccmcert.claims.required import obligations_for
from ccmcert.claims.contraction import Contraction
from ccmcert.claims.obligations import InProcess
from ccmcert.claims.proof import Tree
from ccmcert.claims.report import CERTIFIED, FALSIFIED, UNKNOWN
from ccmcert.claims.search import Budget, recheck, search
from ccmcert.model.spec import load_system
from ccmcert.train.train import build_loop

ROOT = Path(__file__).resolve().parents[1]
SQUARE = torch.tensor([[-1.0, 1.0], [-1.0, 1.0]], dtype=torch.float64)
BUDGET = Budget(max_boxes=20_000, max_depth=30)


def test_the_search_and_the_recheck_take_a_new_kind_as_it_is():
    rep = search([Parabola(0.3)], SQUARE, BUDGET)
    assert rep.verdict == CERTIFIED and "x_0 - x_0^2 <= 0.3" in rep.reason
    assert rep.proof.n_leaves > 1 and rep.evidence["parabola_c"] == 0.3 and "delta" not in rep.evidence
    margins = rep.proof.margins("parabola")
    assert margins.shape == (rep.proof.n_leaves,) and bool((margins <= 0).all())
    assert all(set(np.unique(t.dims)) <= {0} for t in rep.proof.trees)  # only the side it varies along is cut
    again = recheck([Parabola(0.3)], SQUARE, rep.proof, float("nan"))
    assert again.certified and "x_0 - x_0^2 <= 0.3 on each" in again.reason
    # under a stricter claim the same leaves do not all pass; an edited margin is refused
    assert recheck([Parabola(0.26)], SQUARE, rep.proof, float("nan")).verdict == UNKNOWN
    tree = rep.proof.trees[0]
    edited = dataclasses.replace(rep.proof, trees=(Tree(tree.bits, tree.dims, {"parabola": tree.margins["parabola"] - 1e-3}),
                                                   *rep.proof.trees[1:]))
    assert "disagrees" in recheck([Parabola(0.3)], SQUARE, edited, float("nan")).reason


def test_a_new_kind_refutes_the_claim_with_its_own_counterexample():
    rep = search([Parabola(0.2)], SQUARE, BUDGET)
    assert rep.verdict == FALSIFIED and rep.evidence["obligation"] == "parabola"
    x = rep.counterexample[0]
    assert x - x * x > 0.2  # a point where the toy claim is false


def test_two_kinds_together_discharge_both_on_every_leaf():
    spec = load_system(ROOT / "systems/pendulum.yaml")
    loop, _ = build_loop(spec)
    contraction = obligations_for(spec, loop, 0.45)
    alone = search(contraction, loop.plant.domain, BUDGET, loop.rho)
    both = search([*contraction, Parabola(0.3)], loop.plant.domain, BUDGET, loop.rho)
    assert alone.certified and both.certified and both.proof.n_leaves >= alone.proof.n_leaves
    assert bool((both.proof.margins("contraction") <= -0.45).all()) and bool((both.proof.margins("parabola") <= 0).all())
    assert "lambda_max(Q) <= -0.45 and x_0 - x_0^2 <= 0.3" in both.reason
    assert recheck([*contraction, Parabola(0.3)], loop.plant.domain, both.proof, loop.rho).certified
    # a proof of both is not a proof of contraction alone: its margins name an obligation it lacks
    assert "names obligations this certificate does not have" in recheck(contraction, loop.plant.domain, both.proof,
                                                                          loop.rho).reason


@pytest.mark.slow
def test_worker_processes_rebuild_any_registered_kind(monkeypatch, one_thread):
    """A spawned worker starts with no kind registered: it imports the module the description
    names, so it computes the toy's bounds, bit for bit this process's, in the same batches."""
    monkeypatch.setattr(parallel, "EAGER", True)
    spec = load_system(ROOT / "systems/pendulum.yaml")
    loop, _ = build_loop(spec)
    obs = [Contraction(loop, 0.45), Parabola(0.3)]
    described = parallel.obligations_description(obs)
    assert [d["kind"] for d in described["obligations"]] == ["contraction", "parabola"]
    assert described["obligations"][1]["module"] == "toy_obligation"
    runner = parallel._Local(1, parallel.settings(1))
    try:
        ev = parallel.ProcessPool(4, runner)
        one = search(obs, loop.plant.domain, BUDGET, loop.rho, evaluator=InProcess(4))
        two = search(obs, loop.plant.domain, BUDGET, loop.rho, evaluator=ev)
        assert ev.stats["remote_batches"] > 0 and one.verdict == two.verdict == CERTIFIED
        for name in ("contraction", "parabola"):
            assert np.array_equal(one.proof.margins(name), two.proof.margins(name))
        assert recheck(obs, loop.plant.domain, two.proof, loop.rho, evaluator=ev).certified
    finally:
        runner.close()


def test_an_unregistered_obligation_is_named_and_a_kind_registers_once():
    class Unregistered(Parabola):
        pass

    with pytest.raises(obligations.NotRegistered, match="not a registered kind"):
        parallel.obligations_description([Unregistered(0.3)])
    with pytest.raises(ValueError, match="registered twice"):
        obligations.register("parabola")(Unregistered)
    with pytest.raises(Exception, match="does not register"):
        obligations.rebuild_obligation({"kind": "nothing", "module": "toy_obligation"}, [])


def test_the_search_knows_no_obligation_by_type():
    tree = ast.parse((ROOT / "ccmcert/claims/search.py").read_text())
    names = {n.id for n in ast.walk(tree) if isinstance(n, ast.Name)} | {
        a.name for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) for a in n.names}
    assert not names & {"Contraction", "isinstance", "ClosedLoop"}, names & {"Contraction", "isinstance", "ClosedLoop"}


def test_a_claim_needs_obligations_with_distinct_names_and_their_own_evidence():
    with pytest.raises(ValueError, match="share a name"):
        search([Parabola(0.3), Parabola(0.4)], SQUARE, BUDGET)
    with pytest.raises(ValueError, match="at least one"):
        search([], SQUARE, BUDGET)

    class Loud(Parabola):
        def summary(self):
            return {"leaves": 0}

    with pytest.raises(ValueError, match="states evidence the search states itself"):
        search([Loud(0.3)], SQUARE, BUDGET)
