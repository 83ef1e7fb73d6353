"""`certify(spec, run)`: the library's one entry from a system to a written, verified certificate.

It owns what `ccmcert train` does between parsing its options and rendering the result:

1. train on X, or on growing sub-boxes of X under `certificate.region: grow` (ccmcert.train.grow);
2. checkpoint while training (OUTPUT.ckpt.pt beside the output) and resume from it;
3. build the record from the training's last report and verify it by `ccmcert.artifact.verify`'s own
   checks, whose verdict is what the file holds (and what `ccmcert verify FILE` says);
4. write it atomically, and remove the checkpoint once the certificate is written.

An interruption (the run's `should_stop`) ends the run after its current step with the
checkpoint written and the old output untouched: `Certified.interrupted` is then True and
nothing is verified or written. The system file is parsed once for training (`--method` and
`--rho` are written into its text before that parse) and once more by the verification of the
record, which reads the embedded text as any reader of the file would.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from ccmcert.artifact import artifact
from ccmcert.errors import ConfigError
from ccmcert.train.grow import Grown, grow
from ccmcert.run import Run
from ccmcert.train.train import TrainResult, record_from_training, train


def checkpoint_path(output: Path) -> Path:
    """Where a run writing `output` keeps its checkpoint."""
    return output.with_name(output.stem + ".ckpt.pt")


def read_checkpoint(path: Path) -> dict:
    """A checkpoint's state, read without running code (weights_only), or a ConfigError naming it."""
    if not path.exists():
        raise ConfigError(f"{path}: no checkpoint to resume from")
    try:
        import torch
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001  (any unreadable file is the same refusal)
        raise ConfigError(f"{path}: unreadable checkpoint: {exc}") from None


@dataclass(frozen=True)
class Certified:
    """The outcome of `certify`: the certificate's record and its verification (None where the
    run was interrupted), the training that made it (`result`; for a grown run the certified
    scale's, None where that scale was certified before a resume) and, for a grown run, `grown`."""

    spec: object                 # the system as the file states it
    claim: object                # the system the certificate is about (the grown sub-box, or spec)
    record: object | None        # ccmcert.artifact.record.CertificateRecord
    verified: object | None      # ccmcert.artifact.verify.VerifyResult
    result: TrainResult | None
    grown: Grown | None
    output: Path | None
    checkpoint: Path | None
    checkpoints_written: int = 0
    interrupted: bool = False

    @property
    def report(self):
        """The verified report: the certificate's verdict (None where interrupted)."""
        return None if self.verified is None else self.verified.report

    @property
    def certified(self) -> bool:
        return self.verified is not None and self.verified.report.certified

    @property
    def scale(self) -> float | None:
        return None if self.grown is None else self.grown.scale


def certify(spec, run: Run | None = None, output: Path | None = None, resume: bool = False) -> Certified:
    """Train, verify and (with `output`) write the certificate of `spec` (module docstring).
    `resume` continues from `output`'s checkpoint."""
    run = run or Run()
    output = None if output is None else Path(output)
    ckpt = None if output is None else checkpoint_path(output)
    if resume and ckpt is None:
        raise ConfigError("resume needs the output file whose checkpoint it continues")
    state = read_checkpoint(ckpt) if resume else None
    written = []

    def save_checkpoint(st: dict) -> None:
        if ckpt is not None:
            artifact.save({**st, "system_yaml": spec.source}, ckpt)
            written.append(st.get("round"))

    grown = result = None
    if spec.certificate.region == "grow":
        grown = grow(spec, run, checkpoint=save_checkpoint, resume=state)
        result, claim, interrupted = grown.result, grown.spec, grown.interrupted
    else:
        result = train(spec, run, checkpoint=save_checkpoint, resume=state)
        claim, interrupted = spec, result.interrupted
    if interrupted:
        return Certified(spec, claim, None, None, result, grown, output, ckpt, len(written), True)
    rec, final = _verified_record(spec, run, result, grown)
    if output is not None:
        artifact.save(rec, output)
        if ckpt.exists():
            ckpt.unlink()
    return Certified(spec, claim, rec, final, result, grown, output, ckpt, len(written), False)


def _verified_record(spec, run: Run, result: TrainResult | None, grown: Grown | None):
    """(record, VerifyResult) of a finished run."""
    if grown is None:
        return record_from_training(spec, result, run)
    if grown.result is None and grown.record is None:
        raise ConfigError(f"{spec.path}: no scale of X could be trained within the time limit")
    return grown.certificate(run)
