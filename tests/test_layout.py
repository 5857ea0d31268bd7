"""The dependency rule (the controller package imports nothing from hil, firmware_model or tools) and the layout by
unit (D75)."""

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
    # D75: one folder per unit; at the top only the package's own file, the status codes and the session.
    top = sorted(p.name for p in (ROOT / "wmr_rt").glob("*.py"))
    assert top == ["__init__.py", "session.py", "status.py"]
    units = sorted(p.parent.name for p in (ROOT / "wmr_rt").glob("*/__init__.py"))
    assert units == ["cli", "config", "doctor", "drive", "flightlog", "law", "loop", "path"]


def _docstring_only(path: Path) -> bool:
    body = ast.parse(path.read_text(), filename=str(path)).body
    return len(body) == 1 and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant)


def test_unit_folders_hold_nothing_but_their_docstring() -> None:
    # Every import names the module that defines what it imports: a unit's __init__ (and a sub-folder's) is its
    # docstring alone.
    inits = sorted((ROOT / "wmr_rt").glob("*/**/__init__.py"))
    assert len(inits) > 8
    for init in inits:
        assert _docstring_only(init), f"{init.relative_to(ROOT)}: more than a docstring"


def test_the_layout_check_sees_code(tmp_path: Path) -> None:
    p = tmp_path / "__init__.py"
    p.write_text('"""A unit."""\n')
    assert _docstring_only(p)
    p.write_text('"""A unit."""\n\nfrom .wheels import DriveIO\n')
    assert not _docstring_only(p)
