"""SIGINT / SIGTERM during a real `ccmcert train` process: the previous certificate file
stays intact, a resumable checkpoint is written, and `--resume` continues from it."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]


def _slow_system(tmp: Path) -> Path:
    text = (ROOT / "systems/manchester3d.yaml").read_text().replace("[-2, 2]", "[-3.5, 3.5]")
    p = tmp / "m3wide.yaml"
    p.write_text(text + "train: {steps: 100, checkpoint_every: 1000}\n")
    return p


def _start(args, cwd):
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "COLUMNS": "120"}
    return subprocess.Popen([sys.executable, "-m", "ccmcert.cli", *map(str, args)], cwd=cwd, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _wait_for_training(proc, seconds=8.0):
    time.sleep(seconds)
    assert proc.poll() is None, proc.communicate()[0]


def test_interrupt_keeps_old_file_and_resumes(tmp_path):
    system = _slow_system(tmp_path)
    out = tmp_path / "m3.pt"
    out.write_bytes(b"previous certificate")
    ckpt = tmp_path / "m3.ckpt.pt"

    proc = _start(["train", system, "-o", out, "--time-limit", 600], tmp_path)
    _wait_for_training(proc)
    proc.send_signal(signal.SIGINT)
    text, _ = proc.communicate(timeout=120)
    assert proc.returncode == 1, text
    assert "interrupted" in text and "--resume" in text
    assert out.read_bytes() == b"previous certificate"
    assert not list(tmp_path.glob(".m3.pt.*.tmp"))  # no half-written file
    state = torch.load(ckpt, weights_only=True)
    first_round = state["round"]
    assert {"controller", "metric", "optimizer", "round", "elapsed"} <= set(state)

    proc = _start(["train", system, "-o", out, "--resume", "--time-limit", 600], tmp_path)
    _wait_for_training(proc, 5.0)
    proc.send_signal(signal.SIGTERM)
    text, _ = proc.communicate(timeout=120)
    assert proc.returncode == 1, text
    assert out.read_bytes() == b"previous certificate"
    state2 = torch.load(ckpt, weights_only=True)
    assert state2["round"] >= first_round
    assert state2["elapsed"] > state["elapsed"]

    proc = _start(["train", system, "-o", out, "--resume", "--time-limit", 1], tmp_path)
    text, _ = proc.communicate(timeout=300)
    assert proc.returncode in (0, 1), text
    assert out.read_bytes() != b"previous certificate"
    rec = torch.load(out, weights_only=True)
    assert rec["format"] == "ccmcert-certificate"
    assert rec["training"]["rounds"] >= state2["round"]
    assert not ckpt.exists()
