"""The search spends its cuts on the states the bound depends on (issue 14, item 2): for a
constant metric and a constant g, Q varies only with df/dx and du/dx, so a linear controller on
a plant whose df/dx reads a few states is never cut along the others, with the same verdict."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from ccmcert.claims.contraction import Contraction
from ccmcert.claims.search import split_sides
from ccmcert.model.spec import loads_system
from ccmcert.train.train import build_loop
from problems import linear_closed_loop

ROOT = Path(__file__).resolve().parents[1]

SYSTEM = """
name: four
states: [a, b, c, d]
inputs: [u1, u2]
f: [b, -sin(a) - b + 0.2*c, d, -c - 0.5*d]
g: [[0, 0], [1, 0], [0, 0], [0, 1]]
equilibrium: {x: [0, 0, 0, 0]}
domain: {a: [-2, 2], b: [-2, 2], c: [-2, 2], d: [-2, 2]}
certificate: {method: box, rho: 0.1, metric: constant}
"""


def test_the_split_sides_are_the_states_q_depends_on():
    spec = loads_system(SYSTEM)
    K = np.array([[1.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 1.0]])
    loop = linear_closed_loop(spec, K, np.eye(4), 0.1)
    assert loop.plant.jacobian_varies_along.tolist() == [True, False, False, False]  # only sin(a)
    assert split_sides([Contraction(loop, 1e-6)], 4).tolist() == [True, False, False, False]
    net, _ = build_loop(spec)
    with torch.no_grad():
        net.controller.W_o.normal_(0.0, 0.1, generator=torch.Generator().manual_seed(0))
    assert net.varies_along().all()  # the network reads every state


def test_the_split_choice_cuts_only_those_sides_and_reports_the_bounds_of_its_cuts():
    from ccmcert.claims.obligations import InProcess
    from ccmcert.claims.search import choose_splits

    spec = loads_system(SYSTEM)
    K = np.array([[1.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 1.0]])
    loop = linear_closed_loop(spec, K, np.eye(4), 0.1)
    obs, ev = [Contraction(loop, 1e-6)], InProcess(256)
    gen = torch.Generator().manual_seed(0)
    lo = -2.0 + 3.0 * torch.rand(64, 4, generator=gen, dtype=torch.float64)
    boxes = torch.stack([lo, lo + torch.rand(64, 4, generator=gen, dtype=torch.float64)], -1)
    dims, kids, b = choose_splits(obs, ev, boxes, loop.plant.domain, "best", split_sides(obs, 4))
    assert bool((dims == 0).all())
    assert torch.equal(b, ev.bounds(obs, kids))
    wide, _, _ = choose_splits(obs, ev, boxes, loop.plant.domain, "widest", split_sides(obs, 4))
    assert bool((wide == 0).all())
    every, _, _ = choose_splits(obs, ev, boxes, loop.plant.domain, "widest")  # all sides: the widest
    assert bool((every != 0).any())


class _Clock:
    """A stand-in for the time module whose clock moves `per_box` seconds for each box bounded."""

    def __init__(self, real, per_box: float):
        self.real, self.per_box, self.offset = real, per_box, 0.0

    def time(self) -> float:
        return self.real() + self.offset


class _SlowEvaluator:
    def __init__(self, inner, clock: _Clock):
        self.inner, self.clock = inner, clock

    def bounds(self, obligations, boxes):
        self.clock.offset += self.clock.per_box * boxes.shape[0]
        return self.inner.bounds(obligations, boxes)


def test_the_time_limit_counts_the_split_choice_ahead(monkeypatch):
    """A level's split choice costs 2 bounds per box and side; the search reads the clock only
    between levels, so it must stop before a choice that would end past the limit (a 10-state
    training round overran its verifier's limit by minutes)."""
    import time as real_time

    from ccmcert.claims import search as search_mod
    from ccmcert.claims.obligations import InProcess
    from ccmcert.claims.search import Budget, search

    text = (ROOT / "systems" / "pendulum.yaml").read_text().replace("omega: [-4, 4]", "omega: [-32, 32]")
    spec = loads_system(text.replace("theta: [pi/4 - 1.5, pi/4 + 1.5]", "theta: [pi/4 - pi, pi/4 + pi]"))
    loop, _ = build_loop(spec)
    obs = [Contraction(loop, 1e-6)]
    free = search(obs, loop.plant.domain, Budget(100_000, 30), loop.rho)
    assert free.certified and free.evidence["depth"] >= 4  # several levels of splits without a limit

    clock = _Clock(real_time.time, per_box=1.0)
    monkeypatch.setattr(search_mod, "time", clock)
    limit = 12.0
    rep = search(obs, loop.plant.domain, Budget(100_000, 30, time_limit=limit), loop.rho,
                 evaluator=_SlowEvaluator(InProcess(256), clock))
    assert not rep.certified and "next split choice" in rep.reason
    assert rep.evidence["open_boxes"] > 0 and rep.evidence["certified_fraction"] < 1.0
    assert rep.seconds <= limit  # on the moved clock: no split choice began that would end past it
    assert rep.evidence["depth"] >= 1  # it did split while the next choice fitted (1 + 4 s of 12)


TWO_SIDES = """
name: two_sides
states: [a, b, c]
inputs: [u]
f: [b, -sin(a) - b + 0.3*cos(c), -c]
g: [[0], [1], [0]]
equilibrium: {x: [0, 0, 0]}
domain: {a: [-2, 2], b: [-2, 2], c: [-2, 2]}
certificate: {method: box, rho: 0.1, metric: constant}
"""


def test_best_cuts_no_side_far_thinner_than_the_widest(monkeypatch):
    """`best` looks one cut ahead, so it can thin one side without end while another never
    bounds better halved; past search.MAX_ASPECT the thin side is not cut again, and the
    greedy choice without the cap does cut it on the same boxes (the test can fail)."""
    from ccmcert.claims import search
    from ccmcert.claims.obligations import InProcess

    spec = loads_system(TWO_SIDES)
    loop = linear_closed_loop(spec, np.array([[1.0, 2.0, 0.0]]), np.eye(3), 0.1)
    obs, ev = [Contraction(loop, 1e-6)], InProcess(256)
    sides = split_sides(obs, 3)
    assert sides.tolist() == [True, False, True]  # sin(a) and cos(c)
    gen = torch.Generator().manual_seed(1)
    centre = -1.5 + 3.0 * torch.rand(64, 3, generator=gen, dtype=torch.float64)
    half = torch.tensor([1.0 / (4 * search.MAX_ASPECT), 0.5, 0.5], dtype=torch.float64)  # a: 1/128 of c
    boxes = torch.stack([centre - half, centre + half], -1)
    monkeypatch.setattr(search, "MAX_ASPECT", math.inf)
    greedy, _, _ = search.choose_splits(obs, ev, boxes, loop.plant.domain, "best", sides)
    assert bool((greedy == 0).any())  # the thin side still scores best somewhere
    monkeypatch.undo()
    capped, kids, b = search.choose_splits(obs, ev, boxes, loop.plant.domain, "best", sides)
    assert bool((capped == 2).all())  # the cap: only c, the wide side the bound reads
    assert torch.equal(b, ev.bounds(obs, kids))
