"""Verdicts and reports: what every check returns (frozen, built once; `dataclasses.replace`
where a later step adds to them), and the progress protocol the library reports through."""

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


class NullProgress:
    """Progress is passed in; the default does nothing."""

    def start(self, total: float | None = None, description: str = "") -> None: ...
    def update(self, completed: float | None = None, **fields) -> None: ...
    def stop(self) -> None: ...


@dataclass(frozen=True)
class Report:
    verdict: Verdict
    method: str
    rho: float
    reason: str
    evidence: dict = field(default_factory=dict)
    counterexample: list | None = None
    counterexample_lambda: float | None = None
    proof: object | None = None          # a ccmcert.proof.Proof where one was built or checked
    roa: dict | None = None
    seconds: float = 0.0
    open_boxes: torch.Tensor | None = None  # the boxes a search left open, worst first (for the learner)

    def __post_init__(self):
        object.__setattr__(self, "verdict", Verdict(self.verdict))

    @property
    def certified(self) -> bool:
        return self.verdict is CERTIFIED

    def to_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name not in ("proof", "open_boxes")}
        d["verdict"] = self.verdict.value
        if self.proof is not None:
            d["proof"] = self.proof.summary()
        return d
