"""The counts behind docs/reliability.md: runs the soundness and hardening tests, counts
their cases by kind, and runs a dense sampling sweep of every shipped system's compiled
expressions and of the verifier's per-box bound. Prints a markdown table.

    python bench/reliability.py
"""

from __future__ import annotations

import collections
import subprocess
import sys
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path

import torch

from _common import ROOT, machine, write_json
from ccmcert.claims.bounds import q_upper_bound
from ccmcert.arith.interval import Interval
from ccmcert.model.spec import load_system
from ccmcert.train.train import build_loop

KINDS = {
    "broken system files and options refused (exit 2, one line, no traceback)": ("test_bad_inputs.py", None),
    "hostile certificate files refused, payloads never run": ("test_hostile_artifacts.py", lambda n: "altered" not in n),
    "mutated certificates never CERTIFIED": ("test_hostile_artifacts.py", lambda n: "altered" in n or "bit_flip" in n),
    "interval rules vs sampled points (hypothesis)": ("test_interval.py", None),
    "compiled expressions vs CasADi and sampled boxes": ("test_compile.py", None),
    "parser and YAML loader fuzz and errors": ("test_spec.py", None),
    "known-answer verdicts (linear systems, M = I pendulum, Theorem 2)": ("test_certify.py", None),
    "per-box enclosures and Algorithm 1 vs samples": ("test_bounds.py", None),
    "end-to-end train/verify with an independent autograd check": ("test_end_to_end.py", None),
    "interruption of a real train process": ("test_interrupt.py", None),
}


def run_tests() -> dict:
    files = sorted({f for f, _ in KINDS.values()})
    with tempfile.TemporaryDirectory() as tmp:
        xml = Path(tmp) / "junit.xml"
        subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", f"--junitxml={xml}",
                        *[f"tests/{f}" for f in files]], cwd=ROOT, capture_output=True, text=True)
        cases = ET.parse(xml).getroot().iter("testcase")
        res = collections.defaultdict(lambda: collections.Counter())
        for c in cases:
            f = c.get("classname", "").split(".")[-1] + ".py"
            outcome = "failed" if c.find("failure") is not None or c.find("error") is not None else \
                "skipped" if c.find("skipped") is not None else "passed"
            for kind, (file, pred) in KINDS.items():
                if f == file and (pred is None or pred(c.get("name", ""))):
                    res[kind][outcome] += 1
    return res


def sampling_sweep(boxes: int = 200, per_box: int = 100) -> dict:
    """Sample points inside random boxes (and zero-width boxes) of every shipped system:
    f, df/dx must lie in their enclosures, lambda_max(Q) under the verifier's bound."""
    gen = torch.Generator().manual_seed(0)
    points, violations = 0, 0
    for path in sorted((ROOT / "systems").glob("*.yaml")):
        spec = load_system(path)
        dyn, n = spec.plant, spec.n
        dom = dyn.domain.clamp(-10.0, 10.0)
        loop, _ = build_loop(spec)
        for width in (0.0, 0.01, 0.1):
            c = dom[:, 0] + torch.rand(boxes, n, generator=gen, dtype=torch.float64) * (dom[:, 1] - dom[:, 0])
            w = width * (dom[:, 1] - dom[:, 0])
            box = Interval(c - w, c + w)
            x = (box.lo[:, None] + torch.rand(boxes, per_box, n, generator=gen, dtype=torch.float64)
                 * (box.hi - box.lo)[:, None]).reshape(-1, n)
            with torch.no_grad():
                f_box, J_box = dyn.f_box(box), dyn.jacobian_box(box)
                f, J = dyn.f(x).reshape(boxes, per_box, n), dyn.jacobian(x).reshape(boxes, per_box, n, n)
                violations += int(((f < f_box.lo[:, None]) | (f > f_box.hi[:, None])).sum())
                violations += int(((J < J_box.lo[:, None]) | (J > J_box.hi[:, None])).sum())
                if spec.bounded:
                    ub = q_upper_bound(loop, box)
                    lam = loop.lambda_max(x).reshape(boxes, per_box)
                    violations += int((lam > ub[:, None]).sum())
            points += boxes * per_box
    return {"points": points, "violations": violations}


def main() -> None:
    res = run_tests()
    sweep = sampling_sweep()
    print("| what | cases | passed | failed |")
    print("|---|---|---|---|")
    for kind in KINDS:
        c = res.get(kind, {})
        print(f"| {kind} | {sum(c.values())} | {c.get('passed', 0)} | {c.get('failed', 0)} |")
    print(f"| sampling sweep: points of every shipped system checked against the f, df/dx and Q(B) enclosures "
          f"| {sweep['points']} | {sweep['points'] - sweep['violations']} | {sweep['violations']} |")
    print("machine:", machine())
    write_json("reliability", {"tests": {k: dict(v) for k, v in res.items()}, "sweep": sweep, "machine": machine()})


if __name__ == "__main__":
    main()
