"""The package's layout rules (docs/architecture.md): imports only go down the
layers, modules and functions stay small, and no private name is used
outside the module that defines it."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "stgjax"
# layer of each top-level part of stgjax; a module may import its own layer and below
LAYERS = {
    "core": 0,
    "baselines": 0,  # one layer with the core: the core's optional pull calls MFP
    "extras": 0,
    "worlds": 2,
    "scenarios": 2,
    "bench": 3,
    "train": 3,
    "viz": 3,
    "commonroad": 3,  # a reader of CommonRoad files and its command line
}


def _modules() -> list[Path]:
    return sorted(PACKAGE.rglob("*.py"))


def _part(name: str) -> str:
    """The top-level part of ``stgjax.a.b`` (``a``), or '' for stgjax itself."""
    parts = name.split(".")
    return parts[1] if len(parts) > 1 else ""


def _imports(path: Path) -> list[tuple[str, int]]:
    """(stgjax module imported, line) for every import of ``path``, nested ones too."""
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("stgjax"):
            names = [f"{node.module}.{a.name}" for a in node.names]
            out += [(n if node.module == "stgjax" else node.module, node.lineno) for n in names]
        elif isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names if a.name.startswith("stgjax")]
    return out


def test_imports_only_go_down_the_layers():
    bad = []
    for path in _modules():
        rel = path.relative_to(ROOT).with_suffix("")
        mine = _part(".".join(rel.parts))
        if mine not in LAYERS:  # stgjax/__init__.py: the public API re-exports the core
            continue
        for name, line in _imports(path):
            theirs = _part(name)
            if theirs in LAYERS and LAYERS[theirs] > LAYERS[mine]:
                bad.append(f"{rel}:{line} imports {name}")
    assert not bad, bad


def test_the_core_imports_nothing_but_its_dependencies():
    allowed = {"jax", "flax", "optax", "jraph", "numpy", "msgpack", "stgjax"}
    bad = []
    for path in sorted((PACKAGE / "core").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            for name in names:
                top = name.split(".")[0]
                if top not in allowed and top not in _stdlib():
                    bad.append(f"{path.name}: {name}")
    assert not bad, bad


def _stdlib() -> set[str]:
    import sys

    return set(sys.stdlib_module_names) | {"__future__"}


def test_modules_and_functions_are_small():
    bad = []
    for path in _modules():
        src = path.read_text()
        if (n := len(src.splitlines())) > 400:
            bad.append(f"{path.name}: {n} lines")
        for node in ast.walk(ast.parse(src)):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                if (n := node.end_lineno - node.lineno + 1) > 100:
                    bad.append(f"{path.name}:{node.lineno} {node.name}: {n} lines")
    assert not bad, bad


def test_no_private_name_is_used_across_modules():
    stems = {p.stem for p in _modules()} - {"__init__", "__main__"}
    bad = []
    for path in [*_modules(), *sorted((ROOT / "tests").glob("*.py"))]:
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            # module._name, where module is one of stgjax's
            if isinstance(node, ast.Attribute) and node.attr.startswith("_"):
                base = node.value
                if (
                    isinstance(base, ast.Name)
                    and base.id in stems
                    and not node.attr.startswith("__")
                ):
                    bad.append(f"{path.name}:{node.lineno} {base.id}.{node.attr}")
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("stgjax"):
                for a in node.names:
                    if a.name.startswith("_") and not a.name.startswith("__"):
                        bad.append(f"{path.name}:{node.lineno} imports {a.name}")
    assert not bad, bad
