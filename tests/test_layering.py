"""The layering the README's table declares: each package imports only what its row names.

Every import is read from the source (`ast`), those inside functions and under
TYPE_CHECKING too: a lazy import still ties the packages together."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PROJECT = frozenset({"contract", "server", "control", "learning", "migrations", "robocopilot"})


def declared_layering(readme: str) -> dict[str, frozenset[str]]:
    """The README's "Layering" table: package -> the project packages it may import."""
    section = readme.split("### Layering", 1)[1].split("\n## ", 1)[0]
    rows = re.findall(r"^\| `(\w+)` \| (.+?) \|$", section, re.M)
    allowed = {}
    for package, names in rows:
        mentioned = set(re.findall(r"`(\w+)`", names))
        allowed[package] = frozenset(PROJECT if "every package" in names else mentioned)
    return allowed


def imported_packages(source: str, package: str) -> set[str]:
    """Top-level project packages a module imports (relative imports stay in ``package``)."""
    found = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            found.add(package if node.level else (node.module or "").split(".")[0])
    return found & PROJECT


def violations(root: Path, allowed: dict[str, frozenset[str]]) -> list[str]:
    out = []
    for package, may in sorted(allowed.items()):
        for file in sorted((root / package).rglob("*.py")):
            bad = imported_packages(file.read_text(), package) - may - {package}
            out += [f"{file.relative_to(root)} imports {name}" for name in sorted(bad)]
    return out


def test_the_readme_declares_a_row_for_every_package() -> None:
    allowed = declared_layering((ROOT / "README.md").read_text())
    assert set(allowed) == PROJECT
    assert allowed["contract"] == frozenset()
    assert allowed["server"] == {"contract"}
    assert allowed["learning"] == {"contract", "control"}


def test_no_module_imports_across_a_boundary_the_readme_forbids() -> None:
    allowed = declared_layering((ROOT / "README.md").read_text())
    assert violations(ROOT, allowed) == []


@pytest.mark.parametrize("line", [
    "from server.models import Episode",
    "import control.robot.models as m",
    "def f():\n    from learning import train\n",
    "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    import robocopilot\n",
])
def test_a_forbidden_import_is_found_wherever_it_hides(tmp_path: Path, line: str) -> None:
    (tmp_path / "contract" / "sub").mkdir(parents=True)
    (tmp_path / "contract" / "sub" / "mod.py").write_text(
        f"from . import sibling\nfrom contract.episode import pack\nimport numpy\n{line}\n")
    found = violations(tmp_path, {"contract": frozenset()})
    assert len(found) == 1 and found[0].startswith("contract/sub/mod.py imports "), found


def test_no_class_in_control_outgrows_one_concern() -> None:
    """Classes in control/ stay at about 250 lines: past that, one holds several concerns
    (ControlSession was 419 lines, ControlCore 398, before they were split)."""
    too_long = []
    for file in sorted((ROOT / "control").rglob("*.py")):
        for node in ast.walk(ast.parse(file.read_text())):
            if isinstance(node, ast.ClassDef):
                lines = (node.end_lineno or node.lineno) - node.lineno + 1
                if lines > 260:
                    too_long.append(f"{file.relative_to(ROOT)}:{node.name} {lines} lines")
    assert too_long == []
