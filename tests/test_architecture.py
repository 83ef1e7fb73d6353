"""The architecture of docs/architecture.md holds in the code: imports flow one way (from the
rules up to the command line) with no cycle, and no function is longer than 80 lines."""

from __future__ import annotations

import ast
import graphlib
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "ccmcert"

# docs/architecture.md, "Layers": a module imports only modules of its own layer or below.
LAYERS = {
    "rules": ["_version", "errors", "_rounding", "interval", "affine", "activation", "compile", "expressions", "exact", "equilibrium",
              "definiteness", "stated", "run"],
    "model": ["spec", "plant", "nets", "metrics", "metric_identity", "metric_constant", "metric_neural", "metric_kinds", "enclosures", "loop"],
    "bounds": ["bounds", "gridbound"],
    "claims": ["obligations", "contraction", "claims", "proof", "report", "globality", "search", "falsify", "theorem2", "limits", "tube", "region", "parallel"],
    "design": ["lqr", "synthesis", "obstruction", "prestabilize"],
    "file": ["record", "artifact", "verify"],
    "use": ["objective", "train", "grow", "pipeline", "simulate", "figures", "codegen", "export_casadi", "export_c", "export_onnx", "export_formats", "export"],
    "interface": ["_interrupt", "render", "cli", "__init__", "__main__"],
}
RANK = {m: i for i, mods in enumerate(LAYERS.values()) for m in mods}


def imports() -> dict[str, set[str]]:
    """Every module's imports of other ccmcert modules, at module level or inside functions."""
    out = {}
    for p in PKG.glob("*.py"):
        deps = set()
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level == 1:
                deps |= {node.module.split(".")[0]} if node.module else {a.name for a in node.names}
        out[p.stem] = deps - {p.stem}
    return out


def test_every_module_has_a_layer():
    assert set(imports()) == set(RANK), set(imports()) ^ set(RANK)


def test_imports_flow_one_way_without_cycles():
    graph = imports()
    list(graphlib.TopologicalSorter(graph).static_order())  # raises CycleError on a cycle
    upward = [(m, d) for m, deps in graph.items() for d in deps if RANK[d] > RANK[m]]
    assert not upward, f"imports against the layers: {upward}"


def test_no_call_of_another_modules_private_name():
    bad = []
    for p in PKG.glob("*.py"):
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level == 1 and node.module != "_rounding":
                bad += [f"{p.stem}: {a.name}" for a in node.names if a.name.startswith("_") and not a.name.endswith("__")]
            if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.attr.startswith("_") \
                    and node.value.id in {"iv", "af", "act", "lqr", "equilibrium", "sim", "figures", "render"}:
                bad.append(f"{p.stem}: {node.value.id}.{node.attr}")
    assert not bad, bad


@pytest.mark.parametrize("path", sorted(PKG.glob("*.py")), ids=lambda p: p.stem)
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


def test_the_architecture_page_lists_the_layers_of_the_code():
    assert _doc_layers() == LAYERS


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
