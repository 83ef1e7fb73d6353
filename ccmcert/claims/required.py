"""Which obligations a certificate needs: the one place that decides it (`obligations_for`),
and `region_search`, the branch and bound on those of a closed loop.

Today a region certificate needs contraction on X (ccmcert.claims.contraction). A new obligation is a
module that registers its kind (ccmcert.claims.obligations.register) and one line here; the search,
the re-check, the proof and the worker processes take it as they are.
"""

from __future__ import annotations

from typing import Callable

from ccmcert.claims.contraction import Contraction
from ccmcert.model.loop import ClosedLoop
from ccmcert.claims.obligations import Obligation
from ccmcert.claims.search import Budget, search


def obligations_for(spec, loop: ClosedLoop, delta: float | None = None) -> list[Obligation]:
    """The obligations a region certificate of `loop` for the system `spec` must discharge on
    every leaf, with the leaf margin `delta` (the file's certificate.delta unless a record
    states its own)."""
    return [Contraction(loop, spec.certificate.delta if delta is None else delta)]


def region_search(loop: ClosedLoop, domain, delta: float, max_boxes: int, max_depth: int,
                  progress=None, time_limit: float | None = None, keep_failed: int = 4096,
                  should_stop: Callable[[], bool] = lambda: False, max_memory: int | None = None,
                  split_rule: str = "best", evaluator=None, backend=None):
    """The branch and bound on `obligations_for` the loop's system with leaf margin `delta`, over
    `domain`, with the budget's settings as arguments; on the workers of `backend` (a
    ccmcert.parallel.parallel.Backend) where one is given and no `evaluator`."""
    obligations = obligations_for(loop.plant.spec, loop, delta)
    if evaluator is None and backend is not None:
        evaluator = backend.evaluator(obligations, domain.shape[0], max_boxes, max_memory)
    budget = Budget(max_boxes, max_depth, time_limit, max_memory, keep_failed, split_rule)
    return search(obligations, domain, budget, loop.rho, evaluator, progress, should_stop)
