"""What a box of a region certificate must satisfy, and who evaluates it.

An `Obligation` gives, for each box, an upper bound of one quantity (`bounds`), a threshold the
bound must reach for the box to discharge it (a leaf), a sound lower bound of the quantity at
points with the level above which a point refutes the claim (`refute`, `refuted_above`), and how
it is named in reports (`claim`, `summary`). The branch and bound (ccmcert.claims.search) asks a list of
them, takes the worst, and knows none of them by type; the proof records each obligation's bound
on every leaf under its name. Which obligations a certificate needs is decided in one place,
ccmcert.claims.required.obligations_for.

A kind of obligation is one module that defines the class and registers it (`@register("kind")`):
`describe` turns an instance into plain data (its loop as an index into the description's
loops), `from_description` rebuilds it, so that worker processes and cluster workers
(ccmcert.parallel.parallel) compute any registered obligation. ccmcert.claims.contraction is the first kind.

An evaluator computes the bounds of a list of obligations over many boxes. `InProcess` runs
them here in batches; a process pool or a cluster backend is another evaluator with the same
`bounds` method and the same batches, so the results do not depend on which one ran.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Callable, Protocol, Sequence

import torch

from ccmcert.errors import ConfigError
from ccmcert.arith.interval import Interval

Tensor = torch.Tensor
DTYPE = torch.float64


class Obligation(Protocol):
    kind: str               # the registered kind (set by `register`)
    name: str               # the proof's key of its margins: unique within a certificate
    threshold: float        # a box whose bound is <= threshold discharges the obligation
    refuted_above: float    # a point whose sound lower bound is > this refutes the claim
    quantity: str           # what the bound bounds, for reports ("lambda_max(Q)")

    def claim(self) -> str: ...                 # the discharged condition, for reports
    def summary(self) -> dict: ...              # the plain fields a report's evidence states
    def bounds(self, box: Interval) -> Tensor: ...
    def refute(self, x: Tensor) -> Tensor: ...
    def violation(self, x: Tensor, low: float) -> tuple[str, float]: ...
    def bytes_per_box(self) -> int: ...
    def varies_along(self) -> Tensor: ...
    def describe(self, loop_index: Callable) -> dict: ...   # plain data (loop_index(loop) -> int)


KINDS: dict[str, type] = {}


def register(kind: str):
    """Class decorator: make an obligation class describable and rebuildable under `kind`."""
    def add(cls):
        if kind in KINDS and KINDS[kind] is not cls:
            raise ValueError(f"obligation kind {kind!r} is registered twice")
        cls.kind = kind
        KINDS[kind] = cls
        return cls
    return add


def describe_obligation(ob: Obligation, loop_index: Callable) -> dict:
    """An obligation as plain data, with its kind and the module that registers it."""
    if getattr(ob, "kind", None) not in KINDS or KINDS[ob.kind] is not type(ob):
        raise NotRegistered(f"the obligation {ob.name!r} ({type(ob).__name__}) is not a registered kind "
                            "(ccmcert.claims.obligations.register), so it cannot be sent to worker processes: run with "
                            "--workers 1")
    return {"kind": ob.kind, "module": type(ob).__module__, **ob.describe(loop_index)}


def rebuild_obligation(d: dict, loops: Sequence) -> Obligation:
    """The obligation `describe_obligation` described; its module is imported where its kind is not yet
    registered here (a worker process starts with none)."""
    if d["kind"] not in KINDS:
        importlib.import_module(d["module"])
    cls = KINDS.get(d["kind"])
    if cls is None:
        raise ConfigError(f"the module {d['module']!r} does not register the obligation kind {d['kind']!r}")
    return cls.from_description(d, loops)


class NotRegistered(ConfigError):
    """An obligation that is not a registered kind (the pool then computes it in the caller)."""


def boxes_interval(boxes: Tensor) -> Interval:
    """(N, n, 2) -> Interval of (N, n)."""
    return Interval(boxes[:, :, 0], boxes[:, :, 1])


@dataclass(frozen=True)
class InProcess:
    """Evaluates obligations here, `batch` boxes per torch call."""

    batch: int

    def bounds(self, obligations: Sequence[Obligation], boxes: Tensor) -> Tensor:
        """(N, n, 2) -> (N, K): each obligation's bound on each box."""
        out = []
        for s in range(0, boxes.shape[0], self.batch):
            box = boxes_interval(boxes[s:s + self.batch])
            out.append(torch.stack([ob.bounds(box) for ob in obligations], dim=-1))
        return torch.cat(out) if out else torch.zeros(0, len(obligations), dtype=DTYPE)
