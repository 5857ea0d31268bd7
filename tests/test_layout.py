"""The dependency rule: the controller package imports nothing from hil, firmware_model or tools."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).parent.parent
FORBIDDEN = {"hil", "firmware_model", "tools", "tests"}


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


def test_wmr_rt_imports_only_itself_and_its_dependencies() -> None:
    files = sorted((ROOT / "wmr_rt").rglob("*.py"))
    assert files
    for f in files:
        bad = _imports(f) & FORBIDDEN
        assert not bad, f"{f.relative_to(ROOT)} imports {sorted(bad)}"


def test_the_checker_sees_imports(tmp_path: Path) -> None:
    p = tmp_path / "m.py"
    p.write_text("import hil.plant\nfrom tools import x\nfrom . import y\n")
    assert _imports(p) == {"hil", "tools"}


def test_wmr_rt_is_laid_out_by_unit() -> None:
    # D75: one folder per unit; at the top only the package's own file and the session (the one wiring of a run).
    top = sorted(p.name for p in (ROOT / "wmr_rt").glob("*.py"))
    assert top == ["__init__.py", "session.py"]
    units = sorted(p.parent.name for p in (ROOT / "wmr_rt").glob("*/__init__.py"))
    assert units == ["cli", "config", "doctor", "drive", "flightlog", "law", "loop", "path"]


def test_unit_folders_re_export_nothing() -> None:
    # Every import names the module that defines what it imports: a unit's __init__ imports nothing (doctor's holds
    # its command, and imports its own checks).
    for init in sorted((ROOT / "wmr_rt").glob("*/__init__.py")):
        if init.parent.name == "doctor":
            continue
        assert _imports(init) == set(), f"{init.relative_to(ROOT)} imports {sorted(_imports(init))}"
