"""The package map of the README's layout table, held: which folder may import which."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("runtime", "model", "export", "sim", "evaluation", "cli")
# what each folder may import of the others (itself always); runtime is what the vehicle runs
ALLOWED = {
    "runtime": set(),
    "model": {"runtime"},
    "export": {"runtime", "model", "sim"},  # sim: the analytic example scene the graphs are traced on
    "sim": {"runtime"},
    "evaluation": {"runtime", "model", "export", "sim"},
    "cli": {"runtime", "model", "export", "sim", "evaluation"},
}
NEVER = {"runtime": {"torch", "matplotlib"}, "sim": {"torch"}}  # third-party modules a folder must not use


def imported(package: str) -> dict[str, set[str]]:
    """file -> the top-level names it imports: snowlo subpackages as their folder name, others as is."""
    found = {}
    for path in sorted((ROOT / package).rglob("*.py")):
        here = ["snowlo", package, *path.relative_to(ROOT / package).parent.parts]  # the module's package
        names = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names |= {alias.name for alias in node.names}
            elif isinstance(node, ast.ImportFrom):
                if node.level == 0:
                    names.add(node.module or "")
                else:  # from ..runtime.x import y: resolved against the module's own package
                    names.add(".".join(here[: len(here) - node.level + 1] + ([node.module] if node.module else [])))
        found[str(path.relative_to(ROOT / package))] = {_top(n) for n in names}
    return found


def _top(name: str) -> str:
    parts = name.split(".")
    return parts[1] if parts[0] == "snowlo" and len(parts) > 1 else parts[0]  # a package's own modules count as itself


@pytest.mark.parametrize("package", PACKAGES)
def test_folders_import_only_what_the_layout_allows(package):
    for file, names in imported(package).items():
        others = (names & set(PACKAGES)) - {package}
        assert others <= ALLOWED[package], f"{package}/{file} imports {sorted(others - ALLOWED[package])}"
        assert not names & NEVER.get(package, set()), f"{package}/{file} imports {sorted(names & NEVER[package])}"


def test_the_literal_checker_sees_a_forbidden_import(tmp_path, monkeypatch):
    # the checker itself: a runtime module importing the simulator is caught
    (tmp_path / "runtime").mkdir()
    (tmp_path / "runtime" / "bad.py").write_text("from ..sim.simulator import Simulator\nimport torch\n")
    (tmp_path / "runtime" / "sources").mkdir()  # and one in a subpackage, one level further down
    (tmp_path / "runtime" / "sources" / "deep.py").write_text("from ..errors import X\nfrom ...sim import recordings\n")
    monkeypatch.setattr(__import__(__name__, fromlist=["ROOT"]), "ROOT", tmp_path)
    assert imported("runtime") == {"bad.py": {"sim", "torch"}, "sources/deep.py": {"runtime", "sim"}}


def module_graph(root: Path = ROOT) -> dict[str, set[str]]:
    """snowlo module -> the snowlo modules it imports (anywhere in the file, lazy imports too)."""
    folders = {"snowlo": root / "snowlo", **{f"snowlo.{p}": root / p for p in PACKAGES}}
    modules: dict[str, Path] = {}
    for package, folder in folders.items():
        for path in folder.rglob("*.py"):
            parts = path.relative_to(folder).with_suffix("").parts
            modules[".".join([package, *parts[:-1]] + ([] if parts[-1] == "__init__" else [parts[-1]]))] = path
    graph = {}
    for name, path in modules.items():
        package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
        edges = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level == 0:
                    base = node.module or ""
                else:  # relative: against the module's own package
                    keep = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join(keep + ([node.module] if node.module else []))
                # from . import x: the module x where there is one (its package's __init__ is not what it uses)
                targets = [f"{base}.{alias.name}" if f"{base}.{alias.name}" in modules else base for alias in node.names]
            else:
                continue
            edges |= {t for t in targets if t in modules and t != name}
        graph[name] = edges
    return graph


def import_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Every cycle's members (strongly connected components of more than one module), by Tarjan's algorithm."""
    index, low, stack, on_stack, found = {}, {}, [], set(), []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_no_module_imports_itself_through_others():
    graph = module_graph()
    assert "snowlo.runtime.preprocess" in graph and "snowlo.runtime.normals" in graph["snowlo.runtime.preprocess"]
    assert import_cycles(graph) == []


def test_the_cycle_finder_sees_a_circle_through_a_lazy_import(tmp_path):
    (tmp_path / "snowlo").mkdir()
    for p in PACKAGES:
        (tmp_path / p).mkdir()
    (tmp_path / "runtime" / "a.py").write_text("from .b import x\n")
    (tmp_path / "runtime" / "b.py").write_text("def f():\n    from .c import y\n")
    (tmp_path / "runtime" / "c.py").write_text("from . import a\n")
    (tmp_path / "runtime" / "d.py").write_text("from .a import z\n")
    assert import_cycles(module_graph(tmp_path)) == [["snowlo.runtime.a", "snowlo.runtime.b", "snowlo.runtime.c"]]


def test_scripts_hold_the_set_up_and_tools_the_development_tools_which_the_package_never_imports():
    assert sorted(p.name for p in (ROOT / "scripts").iterdir()) == ["setup.sh"]
    graph = module_graph()
    for path in sorted((ROOT / "tools").glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                assert node.level == 0, f"tools/{path.name}: a tool runs as a file and imports snowlo by its name"
                if (node.module or "").startswith("snowlo"):
                    assert node.module in graph, f"tools/{path.name} imports {node.module}, which is not a snowlo module"
    for package in PACKAGES:
        for file, names in imported(package).items():
            assert "tools" not in names, f"{package}/{file} imports tools/"


def test_module_docstrings_say_what_and_why_in_ten_lines_at_most():
    long = {}
    for package in (*PACKAGES, "tools"):
        for path in sorted((ROOT / package).rglob("*.py")):
            text = ast.get_docstring(ast.parse(path.read_text())) or ""
            if len(text.strip().splitlines()) > 10:
                long[str(path.relative_to(ROOT))] = len(text.strip().splitlines())
    assert not long, f"module docstrings over 10 lines: {long}"
