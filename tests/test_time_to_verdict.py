"""Time to verdict (issue 28): the search asks for one bound call per level and the re-check one per
group of leaves, so batches are full; a stopped search says whether the clock stopped it; training
keeps a measured share of its time limit for the final verifier run, and a final run the clock
stops says how long the whole search would take."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import pytest
import torch
from toy_obligation import Parabola

from ccmcert.claims import search as search_mod
from ccmcert.claims.obligations import InProcess
from ccmcert.claims.report import CERTIFIED, UNKNOWN, Report
from ccmcert.claims.search import Budget, recheck, search
from ccmcert.run import Run
from ccmcert.train import train as train_mod

CUBE = torch.tensor([[-1.0, 1.0]] * 3, dtype=torch.float64)
CLAIM = [Parabola(0.3, k=0, n=3), Parabola(0.27, k=1, n=3, name="parabola_1")]


@dataclass
class Counting:
    """An evaluator that records the size of every call it gets."""

    inner: InProcess
    calls: list = field(default_factory=list)

    def bounds(self, obligations, boxes):
        self.calls.append(boxes.shape[0])
        return self.inner.bounds(obligations, boxes)


def test_the_search_makes_one_bound_call_per_level():
    ev = Counting(InProcess(7))
    rep = search(CLAIM, CUBE, Budget(20_000, 30), evaluator=ev)
    assert rep.verdict == CERTIFIED and rep.evidence["depth"] >= 4
    # the root, then one call per level that had boxes to split: every tried side's children at once
    assert len(ev.calls) == rep.evidence["depth"]  # the depth counts the last, all-leaf level too
    assert sum(ev.calls) == 1 + 2 * (rep.evidence["boxes"] - 1)  # two sides tried for each split box
    # the same proof as a search whose calls are cut into batches of one box
    one = search(CLAIM, CUBE, Budget(20_000, 30), evaluator=InProcess(1))
    assert one.proof.n_leaves == rep.proof.n_leaves and one.evidence == rep.evidence
    for ob in CLAIM:
        assert torch.equal(torch.as_tensor(one.proof.margins(ob.name)), torch.as_tensor(rep.proof.margins(ob.name)))


def test_the_recheck_makes_one_call_per_group_of_leaves(monkeypatch):
    rep = search(CLAIM, CUBE, Budget(20_000, 30))
    ev = Counting(InProcess(5))
    again = recheck(CLAIM, CUBE, rep.proof, math.nan, evaluator=ev)
    assert again.certified and len(ev.calls) == 1 and ev.calls[0] == rep.proof.n_leaves
    monkeypatch.setattr(search_mod, "RECHECK_GROUP", 3)  # levels gathered until they hold 3 leaves
    ev = Counting(InProcess(5))
    assert recheck(CLAIM, CUBE, rep.proof, math.nan, evaluator=ev).certified
    assert 1 < len(ev.calls) < rep.proof.n_leaves and sum(ev.calls) == rep.proof.n_leaves


def test_a_stopped_search_says_whether_the_clock_stopped_it():
    timed = search(CLAIM, CUBE, Budget(20_000, 30, time_limit=0.0))
    assert timed.verdict == UNKNOWN and timed.evidence["out_of_time"] is True
    boxed = search(CLAIM, CUBE, Budget(9, 30))
    assert boxed.verdict == UNKNOWN and boxed.evidence["out_of_time"] is False and "box budget" in boxed.reason


def _session(limit: float, searches: list) -> train_mod._Session:
    s = train_mod._Session(None, None, {}, None, None, Run(), limit, None)
    s.searches = list(searches)
    return s


@pytest.mark.parametrize("limit,searches,reserve", [
    (300.0, [], 30.0),            # nothing measured yet: the floor, a tenth of the limit
    (300.0, [5.0, 40.0], 80.0),   # twice the longest run so far
    (300.0, [400.0], 150.0),      # never more than half the limit
])
def test_training_keeps_a_measured_reserve_for_the_final_search(limit, searches, reserve):
    s = _session(limit, searches)
    assert s.reserve() == reserve
    s.t0 = train_mod.time.time() - (limit - reserve - 1.0)  # one second before training's share ends
    assert not s.out_of_time()
    s.t0 -= 2.0
    assert s.out_of_time() and s.final_seconds() >= reserve
    s.t0 -= limit  # far past the limit: the final run still gets the reserve (and at least FINAL_MIN)
    assert s.final_seconds() == max(reserve, train_mod.FINAL_MIN)
    assert _session(20.0, []).final_seconds() >= train_mod.FINAL_MIN  # a short limit keeps 0.3.0's floor


def test_a_final_search_the_clock_stopped_says_what_it_needs():
    s = _session(100.0, [])
    stopped = Report(UNKNOWN, "box", 0.1, "the time limit (or an interruption) was reached with boxes still open.",
                     evidence={"out_of_time": True, "certified_fraction": 0.25}, seconds=12.0)
    said = train_mod._timed_out(s, stopped)
    assert said.evidence["seconds_needed_estimate"] == pytest.approx(48.0)
    assert "about 48 s" in said.reason and "--time-limit 148" in said.reason and "verify --search" in said.reason
    boxed = Report(UNKNOWN, "box", 0.1, "the box budget", evidence={"out_of_time": False, "certified_fraction": 0.5})
    assert train_mod._timed_out(s, boxed) is boxed
    nothing = Report(UNKNOWN, "box", 0.1, "the time limit.", evidence={"out_of_time": True, "certified_fraction": 0.0},
                     seconds=12.0)
    said = train_mod._timed_out(s, nothing)
    assert said.evidence["seconds_needed_estimate"] is None and "no rate" in said.reason


def test_training_reuses_the_plants_enclosures_over_the_open_boxes(monkeypatch):
    from pathlib import Path

    from ccmcert.arith.interval import Interval
    from ccmcert.claims.bounds import q_upper_bound
    from ccmcert.model.spec import load_system

    spec = load_system(Path(__file__).resolve().parents[1] / "systems" / "two_link_arm.yaml")
    loop, _ = train_mod.build_loop(spec, 0)
    dom = loop.plant.domain
    gen = torch.Generator().manual_seed(1)
    c = dom[:, 0] + torch.rand(40, spec.n, generator=gen, dtype=torch.float64) * (dom[:, 1] - dom[:, 0])
    hard = torch.stack([c - 0.02, c + 0.02], -1)
    calls = []
    plant_type = type(loop.plant)
    original = plant_type.jacobian_box
    monkeypatch.setattr(plant_type, "jacobian_box", lambda self, *a, **k: calls.append(1) or original(self, *a, **k))
    cache = train_mod.PlantCache()
    rows = torch.tensor([3, 1, 3, 0, 39])
    box = Interval(hard[rows][:, :, 0], hard[rows][:, :, 1])
    params = list(loop.controller.parameters())
    got = q_upper_bound(loop, box, cache.rows(loop, hard, rows), train=True)
    g_got = torch.autograd.grad(got.sum(), params)
    first = len(calls)
    want = q_upper_bound(loop, box, train=True)
    g_want = torch.autograd.grad(want.sum(), params)
    assert torch.equal(got, want) and all(torch.equal(a, b) for a, b in zip(g_got, g_want))
    calls.clear()
    cache.rows(loop, hard, torch.tensor([5, 6]))  # the same open boxes: nothing recomputed
    assert not calls
    cache.rows(loop, hard.clone(), torch.tensor([5, 6]))  # new open boxes (a new round): recomputed
    assert calls and first >= 1


def test_the_plant_enclosures_of_other_boxes_are_refused():
    """A PlantBoxes is the plant's enclosure of its own boxes only: given other boxes (a row out of
    place, or fewer rows broadcast), q_upper_bound refuses it instead of bounding with it."""
    from pathlib import Path

    from ccmcert.arith.interval import Interval
    from ccmcert.claims.bounds import plant_boxes, q_upper_bound
    from ccmcert.model.spec import load_system

    spec = load_system(Path(__file__).resolve().parents[1] / "systems" / "two_link_arm.yaml")
    loop, _ = train_mod.build_loop(spec, 0)
    c = loop.plant.x_star + 0.05 * torch.arange(6, dtype=torch.float64)[:, None]
    box = Interval(c - 0.01, c + 0.01)
    enc = plant_boxes(loop, box)
    with torch.no_grad():
        assert torch.equal(q_upper_bound(loop, box, enc), q_upper_bound(loop, box))
        for other in (enc.rows(torch.tensor([1, 0, 2, 3, 4, 5])), enc.rows(torch.tensor([0]))):
            with pytest.raises(ValueError, match="other boxes"):
                q_upper_bound(loop, box, other)


def test_theorem2_training_keeps_no_reserve():
    s = _session(100.0, [])
    s.reserve_share = 0.0
    assert s.reserve() == 0.0 and s.out_of_time() is (s.elapsed() > 100.0)
