"""Shared helpers of the benchmark scripts (not part of the tool)."""

from __future__ import annotations

import json
import platform
import subprocess
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]


def machine() -> dict:
    import os
    return {"python": platform.python_version(), "torch": str(torch.__version__), "cpu": platform.processor() or platform.machine(),
            "cores": os.cpu_count(), "threads": torch.get_num_threads()}


def run_cli(*args, cwd=None) -> tuple[int, float, str]:
    t = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "ccmcert.cli.cli", *map(str, args)], cwd=cwd, capture_output=True, text=True)
    return p.returncode, time.perf_counter() - t, p.stdout + p.stderr


def write_json(name: str, data: dict) -> Path:
    out = ROOT / "bench" / "out"
    out.mkdir(exist_ok=True)
    p = out / f"{name}.json"
    p.write_text(json.dumps(data, indent=2, default=str))
    return p


def table(rows: list[dict], cols: list[str]) -> str:
    widths = [max(len(c), *(len(str(r.get(c, ""))) for r in rows)) for c in cols]
    line = lambda vals: "| " + " | ".join(str(v).ljust(w) for v, w in zip(vals, widths)) + " |"  # noqa: E731
    return "\n".join([line(cols), "|" + "|".join("-" * (w + 2) for w in widths) + "|"] +
                     [line([r.get(c, "") for c in cols]) for r in rows])
