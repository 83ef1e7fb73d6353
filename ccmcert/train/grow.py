"""certificate.region: grow: the largest certified sub-box of X, scaled about x* (docs/theory.md,
section 8.2). Training runs on x* + s (X - x*) for growing s and stops at the first scale it
cannot certify; the certificate is the last certified one, and its file records s (field
domain_scale), so that `verify` rebuilds the sub-box from the embedded system file and checks
the claim there, never trusting the box. Every scale starts fresh, from the linear designs
for its own sub-box (ccmcert.design.prestabilize), not from the last scale's weights (the measurement
that chose this is in docs/results.md).

A grown run is interruptible and resumable like a single one: its checkpoint is the training
state of the scale in progress with the run's own state under the key "grow" (the scale, the
steps so far, the time spent on earlier scales, and the record of the last certified scale,
which a later scale's failure falls back to).
"""

from __future__ import annotations

import copy
import dataclasses
import time

from ccmcert.errors import ConfigError
from ccmcert.run import Run
from ccmcert.train.train import TrainResult, check_checkpoint_source, record_from_training, train

SCALES = (0.125, 0.25, 0.375, 0.5, 0.625, 0.75, 0.875, 1.0)
TRAIN_KEYS = ("controller", "metric", "optimizer", "round", "elapsed")  # a checkpoint's training state


@dataclasses.dataclass(frozen=True)
class Grown:
    """The outcome: the last certified scale (None if even the smallest failed), its system (the
    file's on the sub-box), its training result (None where that scale was certified before a
    resume: `record` then holds its record), what each scale gave, and the whole run's effort."""

    scale: float | None
    spec: object
    result: TrainResult | None
    steps: tuple
    seconds: float = 0.0
    rounds: int = 0
    interrupted: bool = False
    record: dict | None = None  # the plain record of the last certified scale, from a checkpoint
    at: float | None = None     # interrupted: the scale that was in progress

    def certificate(self, run: Run | None = None):
        """(record, VerifyResult) of the run's certificate: the last certified scale's, or where
        none was certified, the first scale's uncertified one; verified afresh either way."""
        run = run or Run()
        if self.result is not None:
            return record_from_training(self.spec, self.result, run, domain_scale=self.scale)
        from ccmcert.artifact.artifact import certificate_from_record, verdict_record
        from ccmcert.artifact.record import CertificateRecord
        from ccmcert.artifact.verify import verify_certificate

        rec = CertificateRecord.from_plain(copy.deepcopy(self.record), self.spec.path)
        final = verify_certificate(certificate_from_record(rec, self.spec.path), run=run)
        # the checkpoint's record is re-verified, and what the file states is this verification's
        # verdict (a checkpoint is a file too: its recorded verdict is never trusted)
        return rec.replace(verdict=verdict_record(final.report), roa=rec.roa if final.report.certified else None), final


@dataclasses.dataclass
class _GrowState:
    """A grown run's state between scales (what its checkpoint holds under "grow")."""

    index: int = 0            # the scale in progress
    steps: list = dataclasses.field(default_factory=list)
    before: float = 0.0       # seconds spent on the scales before it
    rounds: int = 0           # training rounds of the scales before it
    last: tuple | None = None  # (scale, sub, TrainResult) of the last certified scale
    record: dict | None = None  # its plain record, once a checkpoint needed it (or from a resumed one)

    def state(self, run: Run) -> dict:
        if self.record is None and self.last is not None:
            s, sub, result = self.last
            self.record = record_from_training(sub, result, run, domain_scale=s)[0].to_plain()
        return {"index": self.index, "steps": list(self.steps), "before": self.before, "rounds": self.rounds,
                "record": self.record}


def _resumed(spec, resume: dict | None, scales: tuple) -> tuple[_GrowState, dict | None]:
    """The run's state and the scale in progress's training state from a checkpoint (or fresh).
    A checkpoint of another version of the system file, or one whose grow state is malformed, is
    refused (the record it holds is verified afresh anyway before it is written)."""
    if resume is None or "grow" not in resume:
        return _GrowState(), None
    check_checkpoint_source(spec, resume)
    try:
        g = resume["grow"]
        st = _GrowState(int(g["index"]), list(g["steps"]), float(g["before"]), int(g["rounds"]), None, g.get("record"))
        if not 0 <= st.index < len(scales) or not (st.record is None or isinstance(st.record, dict)):
            raise ValueError(f"scale index {st.index} of {len(scales)} scales")
    except (KeyError, TypeError, ValueError) as exc:
        raise ConfigError(f"{spec.path}: the checkpoint's grow state is malformed ({exc}); delete it or train "
                          "without --resume") from None
    state = {k: v for k, v in resume.items() if k != "grow"}
    return st, (state if all(k in state for k in TRAIN_KEYS) else None)


def grow(spec, run: Run | None = None, checkpoint=None, resume: dict | None = None, scales: tuple = SCALES) -> Grown:
    """Train on growing sub-boxes of X (module docstring) within the run's time limit in all.
    `checkpoint(state)` and `resume` as for `train`, the state also holding the grown run's own."""
    run = run or Run()
    limit = run.limit(spec.train.time_limit)
    gs, state = _resumed(spec, resume, scales)
    t0 = time.time() - gs.before - (float(state["elapsed"]) if state else 0.0)
    train_cfg = dataclasses.replace(spec.train, region_rounds=0)  # the box is the objective here

    def save(st: dict) -> None:
        if checkpoint is not None:
            checkpoint({**st, "system_yaml": spec.source, "grow": gs.state(run)})

    for j in range(gs.index, len(scales)):
        s, gs.index = scales[j], j
        sub = dataclasses.replace(spec.grown(s), train=train_cfg)
        if run.should_stop():
            save({})
            return _outcome(spec, gs, time.time() - t0, at=s)
        left = limit - gs.before  # train counts a resumed scale's own elapsed time against it
        if left - (time.time() - t0 - gs.before) <= 0:
            break
        result = train(sub, run.replace(time_limit=left, progress=_AtScale(run.progress, s)), checkpoint=save,
                       resume=state)
        state = None
        if result.interrupted:
            return _outcome(spec, gs, time.time() - t0, at=s)
        gs.steps.append({"scale": s, "verdict": str(result.report.verdict), "seconds": result.seconds,
                         "rounds": result.rounds})
        if result.report.obstruction is not None:
            gs.steps[-1]["why"] = "no constant metric can"  # ccmcert.design.obstruction: the larger scales cannot either
        gs.before, gs.rounds = gs.before + result.seconds, gs.rounds + result.rounds
        if not result.report.certified:
            if gs.last is None and gs.record is None:
                return Grown(None, sub, result, tuple(gs.steps), time.time() - t0, gs.rounds)
            break
        gs.last, gs.record = (s, sub, result), None
    return _outcome(spec, gs, time.time() - t0)


def _outcome(spec, gs: _GrowState, seconds: float, at: float | None = None) -> Grown:
    """The run's result from its state: the last certified scale, from this run or a checkpoint
    (`at`: the scale in progress when the run was interrupted)."""
    stopped = {"interrupted": at is not None, "at": at}
    if gs.last is not None:
        s, sub, result = gs.last
        return Grown(s, sub, result, tuple(gs.steps), seconds, gs.rounds, **stopped)
    if gs.record is not None:
        s = float(gs.record["domain_scale"])
        return Grown(s, spec.grown(s), None, tuple(gs.steps), seconds, gs.rounds, record=gs.record, **stopped)
    return Grown(None, spec, None, tuple(gs.steps), seconds, gs.rounds, **stopped)


class _AtScale:
    """The progress of one scale's training, its description naming the scale."""

    def __init__(self, progress, scale: float):
        self.progress, self.scale = progress, scale

    def start(self, total=None, description: str = "") -> None:
        if self.progress is not None:
            self.progress.start(total, f"{description} at scale {self.scale:g}")

    def update(self, completed=None, **fields) -> None:
        if self.progress is not None:
            self.progress.update(completed, **fields)

    def stop(self) -> None:
        if self.progress is not None:
            self.progress.stop()
