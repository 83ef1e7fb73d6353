"""certificate.region: grow: the largest certified sub-box of X, scaled about x* (docs/theory.md,
section 8.2). Training runs on x* + s (X - x*) for growing s and stops at the first scale it
cannot certify; the certificate is the last certified one, and its file records s (field
domain_scale), so that `verify` rebuilds the sub-box from the embedded system file and checks
the claim there, never trusting the box. Every scale starts fresh, from the linear designs
for its own sub-box (ccmcert.prestabilize): measured on quadrotor10_wide, the LMI designed for
each sub-box certifies up to 5/8 at once, and training from the design for 6/8 certified it,
where weights warm-started from the 5/8 certificate were FALSIFIED (docs/results.md).
"""

from __future__ import annotations

import dataclasses
import time

from .train import TrainResult, train

SCALES = (0.125, 0.25, 0.375, 0.5, 0.625, 0.75, 0.875, 1.0)


@dataclasses.dataclass(frozen=True)
class Grown:
    """The outcome: the last certified scale (None if even the smallest failed), its system (the
    file's on the sub-box), its training result, and what each scale gave."""

    scale: float | None
    spec: object
    result: TrainResult
    steps: tuple


def grow(spec, seed: int = 0, time_limit: float | None = None, progress=None, should_stop=lambda: False,
         max_memory: int | None = None, scales: tuple = SCALES, workers=None) -> Grown:
    """Train on growing sub-boxes of X (module docstring) within `time_limit` seconds in all."""
    limit = spec.train.time_limit if time_limit is None else time_limit
    t0, last, steps = time.time(), None, []
    train_cfg = dataclasses.replace(spec.train, region_rounds=0)  # the box is the objective here
    for s in scales:
        sub = dataclasses.replace(spec.grown(s), train=train_cfg)
        left = limit - (time.time() - t0)
        if left <= 0:
            break
        result = train(sub, seed=seed, time_limit=left, progress=progress, should_stop=should_stop,
                       max_memory=max_memory, workers=workers)
        verdict = "interrupted" if result.interrupted else result.report.verdict
        steps.append({"scale": s, "verdict": str(verdict), "seconds": result.seconds, "rounds": result.rounds})
        if not result.interrupted and "obstruction" in result.report.evidence:
            steps[-1]["why"] = "no constant metric can"  # ccmcert.obstruction: the larger scales cannot either
        if result.interrupted or not result.report.certified:
            if last is None:
                return Grown(None, sub, result, tuple(steps))
            break
        last = (s, sub, result)
    return Grown(last[0], last[1], last[2], tuple(steps))
