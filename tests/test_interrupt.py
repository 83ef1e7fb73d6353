"""SIGINT / SIGTERM during a real `ccmcert train` process: the previous certificate file
stays intact, a resumable checkpoint is written, and `--resume` continues from it; a signal
during the start-up ends the process cleanly. The tests wait for the process to say that
training is under way (a "training round" line), never for a fixed time, so that they hold on
a loaded machine."""

import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]


def _slow_system(tmp: Path) -> Path:
    text = (ROOT / "systems/manchester3d.yaml").read_text().replace("[-2, 2]", "[-3.5, 3.5]")
    p = tmp / "m3wide.yaml"
    p.write_text(text + "train: {steps: 100, checkpoint_every: 1000}\n")
    return p


WAIT = 600.0  # the most seconds a line may take to come, on the most loaded machine


def _default_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)


class _Run:
    """A `python -m ccmcert` process whose output a thread reads line by line."""

    def __init__(self, args, cwd):
        env = {**os.environ, "PYTHONUNBUFFERED": "1", "COLUMNS": "120"}
        # SIGINT as a terminal would deliver it: a test run started in the background of a script
        # has it ignored, which the child would inherit (and Python then keeps ignoring it)
        self.proc = subprocess.Popen([sys.executable, "-m", "ccmcert", *map(str, args)], cwd=cwd, env=env,
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                     preexec_fn=_default_sigint)
        self.lines: queue.Queue = queue.Queue()
        self.seen: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self):
        for line in self.proc.stdout:
            self.lines.put(line)
        self.lines.put(None)

    def wait_for(self, text: str) -> None:
        """Until a line containing `text` comes (the process must not end first)."""
        deadline = time.monotonic() + WAIT
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                break
            if line is None:
                raise AssertionError(f"the process ended before saying {text!r}:\n{''.join(self.seen)}")
            self.seen.append(line)
            if text in line:
                return
        raise AssertionError(f"no line with {text!r} within {WAIT} s:\n{''.join(self.seen)}")

    def finish(self) -> str:
        """All the output, once the process has ended."""
        self.proc.wait(timeout=WAIT)
        self._reader.join(timeout=WAIT)
        while True:
            line = self.lines.get()
            if line is None:
                return "".join(self.seen)
            self.seen.append(line)


def _start(args, cwd) -> _Run:
    return _Run(args, cwd)


@pytest.mark.slow
def test_interrupt_keeps_old_file_and_resumes(tmp_path):
    system = _slow_system(tmp_path)
    out = tmp_path / "m3.pt"
    out.write_bytes(b"previous certificate")
    ckpt = tmp_path / "m3.ckpt.pt"

    run = _start(["train", system, "-o", out, "--time-limit", 600], tmp_path)
    run.wait_for("training round")
    run.proc.send_signal(signal.SIGINT)
    text = run.finish()
    assert run.proc.returncode == 1, text
    assert "interrupted" in text and "--resume" in text
    assert out.read_bytes() == b"previous certificate"
    assert not list(tmp_path.glob(".m3.pt.*.tmp"))  # no half-written file
    state = torch.load(ckpt, weights_only=True)
    first_round = state["round"]
    assert {"controller", "metric", "optimizer", "round", "elapsed"} <= set(state)

    run = _start(["train", system, "-o", out, "--resume", "--time-limit", 600], tmp_path)
    run.wait_for("training round")
    run.proc.send_signal(signal.SIGTERM)
    text = run.finish()
    assert run.proc.returncode == 1, text
    assert out.read_bytes() == b"previous certificate"
    state2 = torch.load(ckpt, weights_only=True)
    assert state2["round"] >= first_round
    assert state2["elapsed"] > state["elapsed"]

    run = _start(["train", system, "-o", out, "--resume", "--time-limit", 1], tmp_path)
    text = run.finish()
    assert run.proc.returncode in (0, 1), text
    assert out.read_bytes() != b"previous certificate"
    rec = torch.load(out, weights_only=True)
    assert rec["format"] == "ccmcert-certificate"
    assert rec["training"]["rounds"] >= state2["round"]
    assert not ckpt.exists()


def _catches(pid: int, signum: int) -> bool:
    """Whether the process has a handler for the signal (Linux: /proc/PID/status, SigCgt)."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False
    caught = next(int(line.split()[1], 16) for line in status.splitlines() if line.startswith("SigCgt:"))
    return bool(caught >> (signum - 1) & 1)


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="reads a process's signal handlers from /proc")
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_during_the_start_up_ends_cleanly(tmp_path, signum):
    system = _slow_system(tmp_path)
    run = _start(["train", system, "-o", tmp_path / "m3.pt"], tmp_path)
    deadline = time.monotonic() + WAIT
    while not _catches(run.proc.pid, signal.SIGTERM) and run.proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.005)  # polls until the handler is there (the first lines of ccmcert.__main__)
    run.proc.send_signal(signum)
    text = run.finish()
    assert run.proc.returncode == 1, (run.proc.returncode, text)
    assert "interrupted" in text and "Traceback" not in text, text
    assert not (tmp_path / "m3.pt").exists()
