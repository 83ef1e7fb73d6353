"""Verdicts and reports: what every check returns (frozen, built once; `dataclasses.replace`
where a later step adds to them). What later steps act on is a typed field (`unbounded_failure`,
`obstruction`), never the text of `reason` or a key of `evidence`, which are for people and for
the JSON output."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from enum import Enum

import torch


class Verdict(str, Enum):
    """CERTIFIED (a proof was checked), FALSIFIED (a counterexample, proven), UNKNOWN."""

    CERTIFIED = "CERTIFIED"
    FALSIFIED = "FALSIFIED"
    UNKNOWN = "UNKNOWN"

    def __str__(self) -> str:
        return self.value


CERTIFIED, FALSIFIED, UNKNOWN = Verdict.CERTIFIED, Verdict.FALSIFIED, Verdict.UNKNOWN


@dataclass(frozen=True)
class Obstruction:
    """No constant metric contracts at the rate with any controller of the class: on a box X
    (ccmcert.design.obstruction, with the conditioning bound `kappa` it proved and the dual's size) or
    along a line of an unbounded X (ccmcert.claims.globality, `message` only). No training can make such
    a certificate true, so a run stops instead of spending its budget."""

    message: str
    kappa: float | None = None
    margin: float | None = None
    states: int | None = None
    heaviest: tuple | None = None
    seconds: float | None = None

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class Report:
    verdict: Verdict
    method: str
    rho: float
    reason: str
    evidence: dict = field(default_factory=dict)
    counterexample: list | None = None
    counterexample_lambda: float | None = None
    proof: object | None = None          # a ccmcert.claims.proof.Proof where one was built or checked
    roa: dict | None = None
    seconds: float = 0.0
    open_boxes: torch.Tensor | None = None  # the boxes a search left open, worst first (for the learner)
    unbounded_failure: bool = False  # an unbounded box no split can finish, for any weights (ccmcert.claims.globality)
    obstruction: Obstruction | None = None  # no constant metric can, whatever the controller

    def __post_init__(self):
        object.__setattr__(self, "verdict", Verdict(self.verdict))

    @property
    def certified(self) -> bool:
        return self.verdict is CERTIFIED

    def to_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name not in ("proof", "open_boxes")}
        d["verdict"] = self.verdict.value
        d["obstruction"] = None if self.obstruction is None else self.obstruction.to_dict()
        if self.proof is not None:
            d["proof"] = self.proof.summary()
        return d
