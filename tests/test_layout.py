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
