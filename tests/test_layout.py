"""The dependency rule (the controller package imports nothing from hil, firmware_model or tools) and the layout by
unit (D75)."""

from __future__ import annotations

import ast
from pathlib import Path

from tools import house_report

ROOT = Path(__file__).parent.parent
FORBIDDEN = {"hil", "firmware_model", "tools", "ci", "tests"}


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
    # D75: one folder per unit; at the top only the package's own file, the exception tree, the status codes and
    # the session.
    top = sorted(p.name for p in (ROOT / "wmr_rt").glob("*.py"))
    assert top == ["__init__.py", "errors.py", "session.py", "status.py"]
    units = sorted(p.parent.name for p in (ROOT / "wmr_rt").glob("*/__init__.py"))
    assert units == ["cli", "config", "doctor", "drive", "flightlog", "ident", "law", "loop", "path"]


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


# The layers of wmr_rt, bottom first: a module may import from its own layer or from one below, never from one above
# (a unit is a layer; the most specific prefix names a module's). config.loader (TOML reading, ConfigError) is the
# foundation every unit's configuration is read with; the trajectories (path) are below the configuration's classes
# (which check a file's spline fit and an excitation's peaks with path's code); the flight log is above the law
# whose step it records and below the loop that writes it; the commands are on top.
LAYERS: tuple[tuple[str, ...], ...] = (
    ("wmr_rt", "wmr_rt.errors", "wmr_rt.status", "wmr_rt.config.loader"),
    ("wmr_rt.path",),
    ("wmr_rt.config",),
    ("wmr_rt.law",),
    ("wmr_rt.drive",),
    ("wmr_rt.flightlog",),
    ("wmr_rt.ident",),  # identification reads logs and runs the law's filter
    ("wmr_rt.loop",),
    ("wmr_rt.session",),
    ("wmr_rt.doctor",),
    ("wmr_rt.cli",),
)


def layer_of(module: str) -> int:
    best, level = "", -1
    for i, prefixes in enumerate(LAYERS):
        for p in prefixes:
            if (module == p or module.startswith(p + ".")) and len(p) > len(best):
                best, level = p, i
    assert level >= 0, f"{module}: in no layer of LAYERS"
    return level


def import_graph(root: Path) -> dict[str, set[str]]:
    """Module -> the package's modules it imports: every import statement, at the top, in a function or under
    ``TYPE_CHECKING`` alike (tools.house_report's graph, one reading of the imports for both)."""
    return house_report.import_graph(root.parent, root.name).all_edges


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module, each sorted."""
    return sorted(house_report.strongly_connected(graph))


def back_edges(graph: dict[str, set[str]]) -> list[tuple[str, str]]:
    """The imports that point up the layer order."""
    return sorted((a, b) for a, outs in graph.items() for b in outs if layer_of(b) > layer_of(a))


def test_wmr_rt_has_no_import_cycle() -> None:
    graph = import_graph(ROOT / "wmr_rt")
    assert len(graph) > 60 and graph["wmr_rt.session"]  # the graph is the package's, imports seen
    assert cycles(graph) == []


def test_no_import_in_wmr_rt_points_up_the_layers() -> None:
    graph = import_graph(ROOT / "wmr_rt")
    assert sum(map(len, graph.values())) > 100
    assert back_edges(graph) == []


def test_the_flight_log_producer_imports_nothing_of_the_other_rooms() -> None:
    # The producer (the step record, the rings) is the flight log's one room in the control loop: it needs neither
    # the writer process, nor the reader, nor the plugin, nor the recorder.
    graph = import_graph(ROOT / "wmr_rt")
    producer = [m for m in graph if m.startswith("wmr_rt.flightlog.producer.")]
    assert sorted(producer) == ["wmr_rt.flightlog.producer.step_record", "wmr_rt.flightlog.producer.telemetry"]
    for m in producer:
        others = {
            d for d in graph[m] if d.startswith("wmr_rt.flightlog.") and not d.startswith("wmr_rt.flightlog.producer")
        }
        assert not others, f"{m} imports {sorted(others)}"


def test_the_recorder_is_the_controllers_side_and_the_sink_the_writer_processes() -> None:
    # The recorder runs in the controller's process and starts the writer process; what that process does with the
    # rings (the sink: CDR, MCAP blocks) lives in the writer room, and the recorder imports none of it.
    graph = import_graph(ROOT / "wmr_rt")
    assert "wmr_rt.flightlog.writer.sink" in graph["wmr_rt.flightlog.writer.__main__"]
    recorder = graph["wmr_rt.flightlog.recorder"]
    assert recorder and not {d for d in recorder if d.startswith("wmr_rt.flightlog.writer")}, sorted(recorder)


def test_the_graph_checks_see_cycles_and_back_edges(tmp_path: Path) -> None:
    pkg = tmp_path / "wmr_rt"
    for sub in ("path", "config", "cli"):
        (pkg / sub).mkdir(parents=True)
        (pkg / sub / "__init__.py").write_text('"""A unit."""\n')
    (pkg / "__init__.py").write_text("")
    (pkg / "path" / "a.py").write_text("from wmr_rt.config import b\n")  # up: path is below config
    (pkg / "config" / "b.py").write_text("def f() -> None:\n    from wmr_rt.path.a import X\n")  # in a function
    (pkg / "cli" / "c.py").write_text("import wmr_rt.config.b\nfrom wmr_rt.path import a\n")  # down: allowed
    graph = import_graph(pkg)
    assert graph["wmr_rt.path.a"] == {"wmr_rt.config.b"} and graph["wmr_rt.cli.c"] == {
        "wmr_rt.config.b",
        "wmr_rt.path.a",
    }
    assert cycles(graph) == [["wmr_rt.config.b", "wmr_rt.path.a"]]
    assert back_edges(graph) == [("wmr_rt.path.a", "wmr_rt.config.b")]
    assert layer_of("wmr_rt.config.loader") < layer_of("wmr_rt.path.spline") < layer_of("wmr_rt.config.robot")
