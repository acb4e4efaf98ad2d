"""No import cycles among a package's modules, counting the imports inside functions too: a cycle
that only lazy imports hide still ties the modules together and breaks as soon as one moves up."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _imports(path: Path, package: str) -> set[str]:
    tree = ast.parse(path.read_text())
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith(package + "."):
            found.add(node.module)
        elif isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.startswith(package + ".")}
    return found


def _cycle(folder: Path, package: str) -> list[str] | None:
    modules = {f"{package}.{p.stem}": p for p in folder.glob("*.py") if p.stem != "__init__"}
    graph = {m: {i for i in _imports(p, package) if i in modules and i != m} for m, p in modules.items()}
    state: dict[str, int] = {}

    def visit(m: str, path: list[str]) -> list[str] | None:
        state[m] = 1
        for n in sorted(graph[m]):
            if state.get(n) == 1:
                return path[path.index(n):] + [n] if n in path else [m, n]
            if n not in state:
                found = visit(n, path + [n])
                if found:
                    return found
        state[m] = 2
        return None

    for m in sorted(graph):
        if m not in state:
            found = visit(m, [m])
            if found:
                return found
    return None


@pytest.mark.parametrize("folder, package", [("plugins/vrkit_nuscenes", "vrkit_nuscenes")])
def test_no_import_cycle(folder, package):
    assert _cycle(REPO / folder, package) is None


def test_the_cycle_finder_finds_one(tmp_path):
    (tmp_path / "a.py").write_text("from pkg.b import x\n")
    (tmp_path / "b.py").write_text("def f():\n    from pkg.a import y\n")
    assert _cycle(tmp_path, "pkg") == ["pkg.a", "pkg.b", "pkg.a"]


def test_the_report_reads_the_store_without_the_runner():
    """The runner writes the report; the report reads finished stages through vrkit.store and
    vrkit.prepared, below both, so the two packages do not import each other."""
    for path in (REPO / "vrkit" / "report").glob("*.py"):
        assert not {m for m in _imports(path, "vrkit") if m == "vrkit.runner" or m.startswith("vrkit.runner.")}, path
    assert "vrkit.runner" not in " ".join(_imports(REPO / "vrkit" / "store.py", "vrkit") | _imports(REPO / "vrkit" / "prepared.py", "vrkit"))
