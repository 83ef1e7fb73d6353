"""certificate.region: grow: the largest certified sub-box of X, scaled about x* (docs/theory.md,
section 8.2). Training runs on x* + s (X - x*) for growing s and stops at the first scale it
cannot certify; the certificate is the last certified one, and its file records s (field
domain_scale), so that `verify` rebuilds the sub-box from the embedded system file and checks
the claim there, never trusting the box. Every scale starts fresh, from the linear designs
for its own sub-box (ccmcert.prestabilize): measured on quadrotor10_wide, the LMI designed for
each sub-box certifies up to 5/8 at once, and training from the design for 6/8 certified it,
where weights warm-started from the 5/8 certificate were FALSIFIED (docs/results.md).

A grown run is interruptible and resumable like a single one: its checkpoint is the training
state of the scale in progress with the run's own state under the key "grow" (the scale, the
steps so far, the time spent on earlier scales, and the record of the last certified scale,
which a later scale's failure falls back to).
"""

from __future__ import annotations

import copy
import dataclasses
import time

from .errors import ConfigError
from .train import TrainResult, record_from_training, train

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

    def certificate(self, seed: int, workers=None):
        """(record, VerifyResult) of the run's certificate: the last certified scale's, or where
        none was certified, the first scale's uncertified one; verified afresh either way."""
        if self.result is not None:
            return record_from_training(self.spec, self.result, seed, domain_scale=self.scale, workers=workers)
        from .artifact import certificate_from_record
        from .record import CertificateRecord
        from .verify import verify_certificate

        rec = CertificateRecord.from_plain(copy.deepcopy(self.record), self.spec.path)
        return rec, verify_certificate(certificate_from_record(rec, self.spec.path), workers=workers)


@dataclasses.dataclass
class _Run:
    """A grown run's state between scales (what its checkpoint holds under "grow")."""

    index: int = 0            # the scale in progress
    steps: list = dataclasses.field(default_factory=list)
    before: float = 0.0       # seconds spent on the scales before it
    rounds: int = 0           # training rounds of the scales before it
    last: tuple | None = None  # (scale, sub, TrainResult) of the last certified scale
    record: dict | None = None  # its plain record, once a checkpoint needed it (or from a resumed one)

    def state(self, seed: int, workers) -> dict:
        if self.record is None and self.last is not None:
            s, sub, result = self.last
            self.record = record_from_training(sub, result, seed, domain_scale=s, workers=workers)[0].to_plain()
        return {"index": self.index, "steps": list(self.steps), "before": self.before, "rounds": self.rounds,
                "record": self.record}


def _resumed(spec, resume: dict | None, scales: tuple) -> tuple[_Run, dict | None]:
    """The run's state and the scale in progress's training state from a checkpoint (or fresh).
    A checkpoint of another version of the system file, or one whose grow state is malformed, is
    refused (the record it holds is verified afresh anyway before it is written)."""
    if resume is None or "grow" not in resume:
        return _Run(), None
    if resume.get("system_yaml", spec.source) != spec.source:
        raise ConfigError(f"{spec.path}: the checkpoint was made for another version of this system file; "
                          "delete it or train without --resume")
    try:
        g = resume["grow"]
        run = _Run(int(g["index"]), list(g["steps"]), float(g["before"]), int(g["rounds"]), None, g.get("record"))
        if not 0 <= run.index < len(scales) or not (run.record is None or isinstance(run.record, dict)):
            raise ValueError(f"scale index {run.index} of {len(scales)} scales")
    except (KeyError, TypeError, ValueError) as exc:
        raise ConfigError(f"{spec.path}: the checkpoint's grow state is malformed ({exc}); delete it or train "
                          "without --resume") from None
    state = {k: v for k, v in resume.items() if k != "grow"}
    return run, (state if all(k in state for k in TRAIN_KEYS) else None)


def grow(spec, seed: int = 0, time_limit: float | None = None, progress=None, should_stop=lambda: False,
         max_memory: int | None = None, scales: tuple = SCALES, workers=None, checkpoint=None,
         resume: dict | None = None) -> Grown:
    """Train on growing sub-boxes of X (module docstring) within `time_limit` seconds in all.
    `checkpoint(state)` and `resume` as for `train`, the state also holding the run's own."""
    limit = spec.train.time_limit if time_limit is None else time_limit
    run, state = _resumed(spec, resume, scales)
    t0 = time.time() - run.before - (float(state["elapsed"]) if state else 0.0)
    train_cfg = dataclasses.replace(spec.train, region_rounds=0)  # the box is the objective here

    def save(st: dict) -> None:
        if checkpoint is not None:
            checkpoint({**st, "grow": run.state(seed, workers)})

    for j in range(run.index, len(scales)):
        s, run.index = scales[j], j
        sub = dataclasses.replace(spec.grown(s), train=train_cfg)
        if should_stop():
            save({})
            return _outcome(spec, run, time.time() - t0, at=s)
        left = limit - run.before  # train counts a resumed scale's own elapsed time against it
        if left - (time.time() - t0 - run.before) <= 0:
            break
        result = train(sub, seed=seed, time_limit=left, progress=_AtScale(progress, s), should_stop=should_stop,
                       max_memory=max_memory, workers=workers, checkpoint=save, resume=state)
        state = None
        if result.interrupted:
            return _outcome(spec, run, time.time() - t0, at=s)
        run.steps.append({"scale": s, "verdict": str(result.report.verdict), "seconds": result.seconds,
                          "rounds": result.rounds})
        if "obstruction" in result.report.evidence:
            run.steps[-1]["why"] = "no constant metric can"  # ccmcert.obstruction: the larger scales cannot either
        run.before, run.rounds = run.before + result.seconds, run.rounds + result.rounds
        if not result.report.certified:
            if run.last is None and run.record is None:
                return Grown(None, sub, result, tuple(run.steps), time.time() - t0, run.rounds)
            break
        run.last, run.record = (s, sub, result), None
    return _outcome(spec, run, time.time() - t0)


def _outcome(spec, run: _Run, seconds: float, at: float | None = None) -> Grown:
    """The run's result from its state: the last certified scale, from this run or a checkpoint
    (`at`: the scale in progress when the run was interrupted)."""
    stopped = {"interrupted": at is not None, "at": at}
    if run.last is not None:
        s, sub, result = run.last
        return Grown(s, sub, result, tuple(run.steps), seconds, run.rounds, **stopped)
    if run.record is not None:
        s = float(run.record["domain_scale"])
        return Grown(s, spec.grown(s), None, tuple(run.steps), seconds, run.rounds, record=run.record, **stopped)
    return Grown(None, spec, None, tuple(run.steps), seconds, run.rounds, **stopped)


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
