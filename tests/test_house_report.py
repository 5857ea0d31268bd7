"""tools.house_report on a tiny fake checkout: the cycle it has, its longest function, its units and edges."""

from __future__ import annotations

from pathlib import Path

import pytest

from tools import house_report


def write(root: Path, rel: str, text: str) -> None:
    path = root / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text, encoding="utf-8")


@pytest.fixture
def tree(tmp_path: Path) -> Path:
    """wmr_rt with a cycle a -> b -> c -> a (one of them relative), a deferred and a TYPE_CHECKING import that
    would close other cycles if they counted, and a 12-line method as the longest function."""
    write(tmp_path, "wmr_rt/__init__.py", '"""The package."""\n')
    write(tmp_path, "wmr_rt/law/__init__.py", "")
    write(tmp_path, "wmr_rt/law/a.py", "from wmr_rt.law import b\n\n\ndef short():\n    return b\n")
    write(tmp_path, "wmr_rt/law/b.py", "from .c import thing\n")
    write(
        tmp_path,
        "wmr_rt/law/c.py",
        "import wmr_rt.law.a\nthing = 1\n\n\nclass Law:\n    def step(self):\n"
        + "".join(f"        x{i} = {i}\n" for i in range(10))
        + "        return x9\n",
    )
    write(
        tmp_path,
        "wmr_rt/path/trajectory.py",
        "from typing import TYPE_CHECKING\n\nif TYPE_CHECKING:\n    from wmr_rt.session import S\n\n\n"
        "def make():\n    from wmr_rt import session\n    return session\n",
    )
    write(tmp_path, "wmr_rt/session.py", "from wmr_rt.path import trajectory\nfrom wmr_rt.law.a import short\n")
    write(tmp_path, "tools/bench.py", "print(1)\nprint(2)\nprint(3)\n")
    return tmp_path


def test_the_cycle_is_found_and_only_it(tree: Path) -> None:
    graph = house_report.import_graph(tree)
    assert graph.edges["wmr_rt.law.a"] == {"wmr_rt.law.b"}
    assert graph.edges["wmr_rt.law.b"] == {"wmr_rt.law.c"}  # relative, resolved
    assert graph.edges["wmr_rt.law.c"] == {"wmr_rt.law.a"}
    assert graph.edges["wmr_rt.path.trajectory"] == set()  # neither the deferred nor the TYPE_CHECKING import
    assert (graph.deferred, graph.type_only) == (1, 1)
    assert house_report.strongly_connected(graph.edges) == [["wmr_rt.law.a", "wmr_rt.law.b", "wmr_rt.law.c"]]
    assert house_report.back_edges(graph.edges) == [("wmr_rt.law.c", "wmr_rt.law.a")]
    units = house_report.unit_edges(graph)
    assert units["wmr_rt.session"] == {"wmr_rt.path", "wmr_rt.law"}
    assert house_report.strongly_connected(units) == []


def test_the_longest_function_and_the_units(tree: Path) -> None:
    longest = house_report.longest_functions(tree)
    assert longest[0] == house_report.Function("wmr_rt/law/c.py", "Law.step", 12)
    assert [f.qualname for f in longest[1:]] == ["make", "short"]
    assert house_report.lines_per_unit(tree, "wmr_rt") == {
        "__init__.py": (1, 1),
        "law": (23, 4),  # 0 + 5 + 1 + 17
        "path": (9, 1),
        "session.py": (2, 1),
    }


def test_the_report_names_them(tree: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert house_report.main(["--root", str(tree)]) == 0
    out = capsys.readouterr().out
    assert "     12  wmr_rt/law/c.py:Law.step" in out
    assert "    3: wmr_rt.law.a, wmr_rt.law.b, wmr_rt.law.c" in out
    assert "    wmr_rt.law.c -> wmr_rt.law.a" in out
    assert "  tools/: 3 lines in 1 files" in out
    assert "  hil/: absent" in out


def test_a_root_without_wmr_rt_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_:
        house_report.main(["--root", str(tmp_path)])
    assert exit_.value.code == 2
    assert "no wmr_rt/ folder there" in capsys.readouterr().err
