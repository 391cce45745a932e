"""The package's layout rules: imports point down the rooms, no cycles, no oversized module."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "tdlm_lightning"
MAX_LINES = 400
# The rooms each room may import from (besides itself); the top-level module run.py assembles a
# run and may import anything. config reads the choice lists of the rooms that implement them.
ALLOWED = {
    "kernels": set(),
    "physics": {"kernels"},
    "md": {"kernels"},
    "io": set(),
    "data": {"physics"},
    "config": {"kernels", "physics", "md", "data", "simulation"},
    "analysis": {"io", "physics"},
    "simulation": {"kernels", "physics", "md", "io", "analysis"},
    "lightning": {"kernels", "physics", "md", "io", "analysis", "simulation"},
}


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def imports_of(path: Path) -> set[str]:
    """The package's modules that ``path`` imports (at any depth of its code)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            submodules = {f"{node.module}.{alias.name}" for alias in node.names} & MODULES.keys()
            found.update(submodules or {node.module})  # `from package import module` imports the module
    return {name for name in found if name.split(".")[0] == "tdlm_lightning"}


def room(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 2 or (len(parts) == 2 and parts[1] in ALLOWED) else "top"


@pytest.mark.parametrize("module", sorted(MODULES))
def test_a_module_imports_only_from_the_rooms_below_it(module):
    own = room(module)
    if own == "top":
        return
    for target in imports_of(MODULES[module]):
        other = room(target)
        assert other == own or other in ALLOWED[own], f"{module} ({own}) imports {target} ({other})"


def test_there_is_no_import_cycle():
    graph = {m: {t for t in imports_of(p) if t in MODULES and t != m} for m, p in MODULES.items()}
    state: dict[str, int] = {}

    def visit(node: str, path: list[str]) -> None:
        state[node] = 1
        for nxt in graph[node]:
            if state.get(nxt) == 1:
                raise AssertionError("import cycle: " + " -> ".join(path[path.index(nxt):] + [nxt]))
            if nxt not in state:
                visit(nxt, path + [nxt])
        state[node] = 2

    for module in graph:
        if module not in state:
            visit(module, [module])


@pytest.mark.parametrize("module", sorted(MODULES))
def test_no_module_is_over_400_lines(module):
    lines = len(MODULES[module].read_text().splitlines())
    assert lines <= MAX_LINES, f"{module} has {lines} lines"


def test_every_kernel_source_is_package_data():
    """A non-editable install ships what the build compiles and includes."""
    import fnmatch
    import tomllib

    patterns = tomllib.loads((PACKAGE.parent / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    kernels = PACKAGE / "kernels"
    sources = [p.relative_to(kernels).as_posix() for p in (kernels / "csrc").iterdir() if p.is_file()]
    assert sources
    for source in sources:
        assert any(fnmatch.fnmatch(source, pattern) for pattern in patterns["tdlm_lightning.kernels"]), source
