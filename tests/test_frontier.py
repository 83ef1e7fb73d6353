"""The search spends its cuts on the states the bound depends on (issue 14, item 2): for a
constant metric and a constant g, Q varies only with df/dx and du/dx, so a linear controller on
a plant whose df/dx reads a few states is never cut along the others, with the same verdict."""

from __future__ import annotations

import numpy as np
import torch

from ccmcert.obligations import Contraction
from ccmcert.search import split_sides
from ccmcert.spec import loads_system
from ccmcert.train import build_loop
from problems import linear_closed_loop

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
    from ccmcert.obligations import InProcess
    from ccmcert.search import choose_splits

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
