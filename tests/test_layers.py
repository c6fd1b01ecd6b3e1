"""The package's layering (README "Architecture"): every import of a ptsf_torch module, at module
level or inside a function, points to the same or a lower layer, and the module import graph has
no cycle. Parsed from the source (nothing is imported)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "ptsf_torch"

#: lowest first; a module may import its own layer and the ones before it
LAYERS = ("core", "dynamics", "learning", "safety", "control", "sim", "study", "app", "testing")
#: modules outside the layer folders: the version (a leaf) and the entry points above app
TOP = {"ptsf_torch._version": -1}
ENTRY = (
    "ptsf_torch",
    "ptsf_torch.__main__",
    "ptsf_torch.train",
    "ptsf_torch.bench",
    "ptsf_torch.report",
    "ptsf_torch.feasibility",
    "ptsf_torch.collect",
)


#: (importer, imported) edges allowed against the order, each with its reason
ALLOWED_UPWARD = {
    # the spelling ptsf_torch.study.build(cfg): a lazy re-export of app.compose.build
    ("ptsf_torch.study", "ptsf_torch.app.compose"),
}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _layer(module: str) -> int:
    if module in TOP:
        return TOP[module]
    if module in ENTRY:
        return len(LAYERS)
    head = module.split(".")[1]
    if head not in LAYERS:
        raise AssertionError(f"{module}: not in a layer folder {LAYERS} (add it to one)")
    return LAYERS.index(head)


def _imports(path: Path, module: str) -> set[str]:
    """Every ptsf_torch module ``module`` imports (resolving relative imports)."""
    out = set()
    is_pkg = path.name == "__init__.py"
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".") if is_pkg else module.split(".")[:-1]
                base = base[: len(base) - node.level + 1]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            names = [name] + [f"{name}.{a.name}" for a in node.names]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        else:
            continue
        out |= {n for n in names if n.split(".")[0] == "ptsf_torch" and n in MODULES}
    return out - {module}


MODULES = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
GRAPH = {m: _imports(p, m) for m, p in MODULES.items()}


def test_every_module_is_in_a_layer():
    for module in MODULES:
        _layer(module)


@pytest.mark.parametrize("module", sorted(MODULES))
def test_imports_point_down(module):
    up = [
        m for m in GRAPH[module] if _layer(m) > _layer(module) and (module, m) not in ALLOWED_UPWARD
    ]
    assert not up, f"{module} (layer {_layer(module)}) imports higher layers: {sorted(up)}"


def test_no_import_cycles():
    """Depth-first search over the import graph of the package's modules (a package's
    ``__init__`` counts as a module)."""
    state, stack = {}, []

    def visit(m):
        state[m] = "open"
        stack.append(m)
        for n in sorted(GRAPH[m] - {b for a, b in ALLOWED_UPWARD if a == m}):
            if state.get(n) == "open":
                cycle = stack[stack.index(n) :] + [n]
                raise AssertionError("import cycle: " + " -> ".join(cycle))
            if n not in state:
                visit(n)
        stack.pop()
        state[m] = "done"

    for m in sorted(GRAPH):
        if m not in state:
            visit(m)


def test_checker_catches_a_cycle_and_an_upward_import():
    """The two checks can fail: an upward import and a cycle in a made-up graph."""
    assert _layer("ptsf_torch.core.settings") < _layer("ptsf_torch.app.train")
    saved = dict(GRAPH)
    try:
        GRAPH["ptsf_torch.core.settings"] = {"ptsf_torch.core.io"}
        GRAPH["ptsf_torch.core.io"] = {"ptsf_torch.core.settings"}
        with pytest.raises(AssertionError, match="import cycle"):
            test_no_import_cycles()
        GRAPH["ptsf_torch.core.io"] = {"ptsf_torch.app.train"}
        with pytest.raises(AssertionError, match="imports higher layers"):
            test_imports_point_down("ptsf_torch.core.io")
    finally:
        GRAPH.clear()
        GRAPH.update(saved)
