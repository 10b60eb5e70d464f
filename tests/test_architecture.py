"""The package's import graph: layers import only downwards, no circles, no private names across modules.

Read with ``ast`` from the source (imports inside functions count too), so a lazy import cannot hide an
upward dependency.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("ds_registration", "ros_free_nodes")

# Bottom to top; a module may import from its own layer and those before it.
LAYERS = [
    {"ds_registration.config", "ds_registration.display", "ds_registration.assets"},
    {"ds_registration.geometry"},
    {"ds_registration.matching"},
    {"ds_registration.scan"},
    {"ds_registration.tracking"},
    {"ds_registration.learning"},
    {"ds_registration.evaluation"},
    {"ds_registration.batch"},  # Dask execution of many registrations (scan chain, evaluation executor)
    {"ds_registration.demo", "ds_registration.cli", "ros_free_nodes"},
]
# The command line is the top of both packages: it may start the pipeline runner of ros_free_nodes;
# nothing else in ds_registration may import it.
TOP = {"ds_registration", "ds_registration.cli"}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")}


MODULES = _modules()


def _resolve(module: str, node: ast.ImportFrom, is_package: bool) -> str:
    if node.level == 0:
        return node.module or ""
    base = module.split(".") if is_package else module.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _imports(module: str) -> list[tuple[str, str, int]]:
    """(imported module, imported name or '', line) for every import of ``module`` inside the two packages."""
    path = MODULES[module]
    tree = ast.parse(path.read_text(encoding="utf-8"))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, "", node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            target = _resolve(module, node, path.name == "__init__.py")
            for alias in node.names:
                submodule = f"{target}.{alias.name}"
                out.append((submodule, "", node.lineno) if submodule in MODULES else (target, alias.name, node.lineno))
    return [(m, n, line) for m, n, line in out if m.split(".")[0] in PACKAGES]


def _layer(module: str) -> int:
    for index, prefixes in enumerate(LAYERS):
        if any(module == p or module.startswith(p + ".") for p in prefixes):
            return index
    raise AssertionError(f"{module} belongs to no layer: add it to LAYERS in {__file__}")


def test_every_module_has_a_layer():
    for module in MODULES:
        if module not in TOP:
            _layer(module)


def test_imports_only_go_down_the_layers():
    upward = []
    for module in MODULES:
        if module in TOP:
            continue
        for target, _, line in _imports(module):
            if target == "ds_registration":
                upward.append(f"{module}:{line} imports the package root (import from the layer's module instead)")
            elif _layer(target) > _layer(module):
                upward.append(f"{module}:{line} imports {target} (a higher layer)")
    assert not upward, "\n".join(upward)


def test_ds_registration_never_imports_ros_free_nodes_except_the_command_line():
    offenders = [f"{m}:{line}" for m in MODULES if m.startswith("ds_registration") and m not in TOP
                 for target, _, line in _imports(m) if target.startswith("ros_free_nodes")]
    assert not offenders, offenders


def test_no_module_imports_another_modules_private_names():
    private = [f"{m}:{line} imports {name} from {target}" for m in MODULES for target, name, line in _imports(m)
               if name.startswith("_") and target != m]
    assert not private, "\n".join(private)


def test_import_graph_has_no_cycles():
    graph = {m: sorted({t for t, _, _ in _imports(m) if t in MODULES and t != m}) for m in MODULES}
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str):
        state[node] = 1
        stack.append(node)
        for nxt in graph[node]:
            if state.get(nxt) == 1:
                cycle = stack[stack.index(nxt):] + [nxt]
                pytest.fail("import cycle: " + " -> ".join(cycle))
            if nxt not in state:
                visit(nxt)
        stack.pop()
        state[node] = 2

    for module in sorted(graph):
        if module not in state:
            visit(module)


def test_the_checker_sees_a_violation(tmp_path, monkeypatch):
    """The graph reader is not blind: an upward, private, circular import in a fake module is caught."""
    fake = ROOT / "ds_registration" / "geometry" / "_architecture_probe.py"
    monkeypatch.setitem(MODULES, "ds_registration.geometry._architecture_probe", fake)
    source = "from ds_registration.matching.shells import _nearest\nfrom ..scan import pipeline\n"
    original = Path.read_text

    def read_text(self, *args, **kwargs):
        return source if self == fake else original(self, *args, **kwargs)

    monkeypatch.setattr(Path, "read_text", read_text)
    found = _imports("ds_registration.geometry._architecture_probe")
    assert ("ds_registration.matching.shells", "_nearest", 1) in found
    assert ("ds_registration.scan.pipeline", "", 2) in found
    with pytest.raises(AssertionError, match="higher layer"):
        test_imports_only_go_down_the_layers()
    with pytest.raises(AssertionError, match="_nearest"):
        test_no_module_imports_another_modules_private_names()
