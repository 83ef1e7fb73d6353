"""What one run may use and how it reports: the run-wide settings that every long step shares.

A `Run` is passed to `ccmcert.certify`, `train`, `grow` and `verify` instead of five loose
arguments: the time limit, the verifier's memory cap, the processes or cluster its batches go
to, where progress is reported, and the flag that asks it to stop. None of them changes what
is claimed, only how long and where it is computed (a certificate's content comes from the
system file; the same file gives the same certificate under any `Run`, within the time).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Callable, Protocol

from ccmcert.errors import ConfigError

DEFAULT_MAX_MEMORY = 4 << 30  # bytes the verifier may use (--max-memory)


class Progress(Protocol):
    """Where a long step says how far it is (the CLI's bar, a test's recorder, nothing)."""

    def start(self, total: float | None = None, description: str = "") -> None: ...
    def update(self, completed: float | None = None, **fields) -> None: ...
    def stop(self) -> None: ...


class NullProgress:
    """Progress is passed in; the default does nothing."""

    def start(self, total: float | None = None, description: str = "") -> None: ...
    def update(self, completed: float | None = None, **fields) -> None: ...
    def stop(self) -> None: ...


def never() -> bool:
    return False


@dataclass(frozen=True)
class Run:
    """The run-wide settings (module docstring).

    time_limit   seconds of training before the final verification (None: the file's train.time_limit)
    max_memory   bytes the verifier may use (None: DEFAULT_MAX_MEMORY); it plans batches that fit
    workers      a ccmcert.parallel.parallel.Workers, where the verifier's batches go (None: this process)
    progress     a Progress
    should_stop  called between steps; True stops the run at the next safe point (Ctrl-C, SIGTERM)
    seed         the random seed of weights and samples
    """

    time_limit: float | None = None
    max_memory: int | None = None
    workers: Any = None
    progress: Progress = field(default_factory=NullProgress)
    should_stop: Callable[[], bool] = never
    seed: int = 0

    def __post_init__(self):
        if self.time_limit is not None and not (float(self.time_limit) > 0 and float(self.time_limit) < float("inf")):
            raise ConfigError(f"time limit {self.time_limit!r}: must be a positive number of seconds")
        if self.max_memory is not None and not (isinstance(self.max_memory, int) and self.max_memory > 0):
            raise ConfigError(f"memory cap {self.max_memory!r}: must be a positive number of bytes")

    @property
    def memory(self) -> int:
        """The memory cap in bytes, the default where none was given."""
        return self.max_memory or DEFAULT_MAX_MEMORY

    def limit(self, default: float) -> float:
        """The time limit, or `default` (the file's) where the run gives none."""
        return default if self.time_limit is None else float(self.time_limit)

    def replace(self, **changes) -> "Run":
        return dataclasses.replace(self, **changes)
