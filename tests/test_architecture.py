"""The architecture of docs/architecture.md holds in the code: one subpackage per floor
(ccmcert.LAYERS, from the rules up to the command line), imports that flow one way with no
cycle, no call of another module's private name, and no function longer than 80 lines."""

from __future__ import annotations

import ast
import graphlib
from pathlib import Path

import pytest

from ccmcert import LAYERS as FLOORS

PKG = Path(__file__).resolve().parents[1] / "ccmcert"
GROUND = ("_version", "errors", "run", "_interrupt")   # beside __init__.py, below every floor
ENTRY = ("__init__", "__main__")                       # above every floor


def module_name(p: Path) -> str:
    """'claims.search' for ccmcert/claims/search.py, 'errors' for ccmcert/errors.py."""
    return ".".join(p.relative_to(PKG).with_suffix("").parts)


def floor_of(name: str) -> int:
    head = name.split(".")[0]
    if head in GROUND:
        return -1
    if head in ENTRY:
        return len(FLOORS)
    return FLOORS.index(head)


MODULES = sorted(module_name(p) for p in PKG.rglob("*.py") if p.name != "__init__.py" or p.parent == PKG)
LAYERS = {f: [m.split(".")[1] for m in MODULES if m.startswith(f + ".")] for f in FLOORS}
RANK = {m.split(".")[-1]: floor_of(m) for m in MODULES}


def _targets(node: ast.ImportFrom, here: str) -> set[str]:
    """The ccmcert modules an import names (dotted, relative to the package)."""
    if node.level:
        raise AssertionError(f"{here}: relative import (ccmcert imports absolutely: from ccmcert.FLOOR.MODULE import)")
    mod = node.module or ""
    if mod != "ccmcert" and not mod.startswith("ccmcert."):
        return set()
    rest = mod[len("ccmcert."):] if mod != "ccmcert" else ""
    parts = rest.split(".") if rest else []
    if len(parts) >= 2 or (len(parts) == 1 and parts[0] in GROUND):
        return {".".join(parts[:2]) if parts[0] in FLOORS else parts[0]}
    prefix = f"{parts[0]}." if parts else ""
    return {prefix + a.name for a in node.names if prefix + a.name in MODULES}


def imports() -> dict[str, set[str]]:
    """Every module's imports of other ccmcert modules, at module level or inside functions."""
    out = {}
    for p in PKG.rglob("*.py"):
        here = module_name(p)
        if p.name == "__init__.py" and p.parent != PKG:
            continue
        deps = set()
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, ast.ImportFrom):
                deps |= _targets(node, here)
        out[here] = deps - {here}
    return out


def test_every_module_lies_on_a_floor():
    assert {m.split(".")[0] for m in MODULES} <= set(FLOORS) | set(GROUND) | set(ENTRY)
    assert all((PKG / f / "__init__.py").read_text().strip() for f in FLOORS)  # each room says what it holds


def test_imports_flow_one_way_without_cycles():
    graph = imports()
    list(graphlib.TopologicalSorter(graph).static_order())  # raises CycleError on a cycle
    upward = [(m, d) for m, deps in graph.items() for d in deps if floor_of(d) > floor_of(m)]
    assert not upward, f"imports against the floors: {upward}"


def test_no_call_of_another_modules_private_name():
    bad = []
    for p in PKG.rglob("*.py"):
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and not node.module.endswith("_rounding"):
                bad += [f"{p.stem}: {a.name}" for a in node.names if a.name.startswith("_") and not a.name.endswith("__")]
            if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.attr.startswith("_") \
                    and node.value.id in {"iv", "af", "act", "lqr", "equilibrium", "sim", "figures", "render"}:
                bad.append(f"{p.stem}: {node.value.id}.{node.attr}")
    assert not bad, bad


@pytest.mark.parametrize("path", sorted(PKG.rglob("*.py")), ids=module_name)
def test_functions_read_as_named_steps(path):
    long = [(n.name, n.end_lineno - n.lineno + 1) for n in ast.walk(ast.parse(path.read_text()))
            if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)) and n.end_lineno - n.lineno + 1 > 80]
    assert not long, long


def _doc_layers() -> dict[str, list[str]]:
    """docs/architecture.md's table: layer -> its modules, in order."""
    text = (PKG.parent / "docs/architecture.md").read_text()
    rows = {}
    for line in text.splitlines():
        cells = [c.strip() for c in line.split("|")]
        if len(cells) > 3 and cells[1] in LAYERS:
            rows[cells[1]] = [m.strip(" `") for m in cells[2].split(",")]
    return rows


def test_the_architecture_page_lists_the_floors_of_the_code():
    doc = _doc_layers()
    assert list(doc) == list(FLOORS), list(doc)
    assert {k: sorted(v) for k, v in doc.items()} == {k: sorted(v) for k, v in LAYERS.items()}


def test_the_readme_layout_lists_every_module_in_layer_order():
    text = (PKG.parent / "README.md").read_text()
    block = text[text.index("## Layout"):]
    block = block[block.index("```") + 3:]
    block = block[:block.index("```")]
    named = []
    for line in block.splitlines():
        head = line.strip().split("  ")[0]
        named += [w.strip(",")[:-3] for w in head.split() if w.strip(",").endswith(".py")]
    assert sorted(named) == sorted(RANK), set(named) ^ set(RANK)
    ranks = [RANK[m] for m in named]
    assert ranks == sorted(ranks), [m for m, r, s in zip(named, ranks, sorted(ranks)) if r != s]
