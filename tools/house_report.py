"""The house-keeping figures of a checkout (issue 26's closing note: "before and after"), read from the source alone.

``python -m tools.house_report [--root PATH]`` prints, for the checkout at PATH (default: the one this file is in):

- the 15 longest functions and methods of ``wmr_rt`` (``file:qualname``, lines from ``def`` to the last line);
- the lines per unit: each sub-folder and top-level module of ``wmr_rt``, ``hil``, ``firmware_model`` and ``tools``
  (physical lines of the ``.py`` files, and how many files);
- the import graph of ``wmr_rt``, computed with :mod:`ast` (nothing of the checkout is imported, so an older
  checkout works as well): the module-level edges (an import in a function body, or under ``if TYPE_CHECKING:``,
  is not one: it does not run when the module loads; those are counted apart), the cycles (strongly connected
  components of more than one module, and of units: ``wmr_rt.law``, ``wmr_rt.flightlog``, ...) and the back edges
  of a depth-first walk in sorted order (each closes a cycle: the edges to cut or defer to break them);
- the ``duplicates`` tool's pair count for the checkout, if ``duplicates`` is on PATH.

An edge goes to the module an import names: ``from wmr_rt.law import adaptive`` to ``wmr_rt.law.adaptive`` when that
is a module, else to ``wmr_rt.law``; relative imports are resolved against the importing module. The package an
imported module sits in (its ``__init__``, which Python runs first) is not drawn as an edge.
"""

from __future__ import annotations

import argparse
import ast
import shutil
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

PACKAGES = ("wmr_rt", "hil", "firmware_model", "tools")
LONGEST = 15


@dataclass(frozen=True)
class Function:
    """One ``def`` in a file: its qualified name (``Class.method``, ``outer.<locals>.inner``) and its length."""

    path: str
    qualname: str
    lines: int


@dataclass
class ImportGraph:
    """The module-level import edges among one package's modules, and the imports that are not module-level."""

    modules: list[str]
    edges: dict[str, set[str]] = field(default_factory=dict)
    deferred: int = 0  # imports of the package's modules in a function body
    type_only: int = 0  # ... under ``if TYPE_CHECKING:``
    #: every import, module-level, in a function or under TYPE_CHECKING alike (what tests/test_layout.py checks)
    all_edges: dict[str, set[str]] = field(default_factory=dict)


def python_files(folder: Path) -> list[Path]:
    """Every ``.py`` file below ``folder``, in sorted order, without caches and build output."""
    skip = {"__pycache__", "build", ".venv"}
    return sorted(p for p in folder.rglob("*.py") if not skip.intersection(p.relative_to(folder).parts))


def parse(path: Path) -> ast.Module:
    return ast.parse(path.read_text(encoding="utf-8"), filename=str(path))


def _functions(body: list[ast.stmt], prefix: str) -> Iterator[tuple[str, ast.FunctionDef | ast.AsyncFunctionDef]]:
    for node in body:
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            yield prefix + node.name, node
            yield from _functions(node.body, f"{prefix}{node.name}.<locals>.")
        elif isinstance(node, ast.ClassDef):
            yield from _functions(node.body, f"{prefix}{node.name}.")
        elif isinstance(node, ast.If | ast.Try | ast.With):
            for block in _blocks(node):
                yield from _functions(block, prefix)


def _blocks(node: ast.If | ast.Try | ast.With) -> list[list[ast.stmt]]:
    if isinstance(node, ast.If):
        return [node.body, node.orelse]
    if isinstance(node, ast.With):
        return [node.body]
    return [node.body, node.orelse, node.finalbody, *(h.body for h in node.handlers)]


def longest_functions(root: Path, package: str = "wmr_rt", count: int = LONGEST) -> list[Function]:
    """The ``count`` longest functions and methods of ``package`` (decorators not counted), longest first."""
    found: list[Function] = []
    for path in python_files(root / package):
        rel = path.relative_to(root).as_posix()
        for qualname, node in _functions(parse(path).body, ""):
            end = node.end_lineno if node.end_lineno is not None else node.lineno
            found.append(Function(rel, qualname, end - node.lineno + 1))
    found.sort(key=lambda f: (-f.lines, f.path, f.qualname))
    return found[:count]


def unit_of(rel: Path) -> str:
    """The unit a file below a package belongs to: its first folder, or the module itself."""
    return rel.parts[0] if len(rel.parts) > 1 else rel.name


def lines_per_unit(root: Path, package: str) -> dict[str, tuple[int, int]]:
    """``{unit: (lines, files)}`` for one package, in sorted order of unit."""
    units: dict[str, tuple[int, int]] = {}
    base = root / package
    for path in python_files(base):
        unit = unit_of(path.relative_to(base))
        lines, files = units.get(unit, (0, 0))
        units[unit] = (lines + len(path.read_bytes().splitlines()), files + 1)
    return dict(sorted(units.items()))


def module_name(root: Path, path: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _resolve(importer: str, is_package: bool, node: ast.ImportFrom) -> str:
    """The absolute module a ``from ... import`` names."""
    if node.level == 0:
        return node.module or ""
    base = importer.split(".")
    base = base if is_package else base[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join([*base, node.module] if node.module else base)


def _targets(importer: str, is_package: bool, node: ast.Import | ast.ImportFrom, modules: set[str]) -> set[str]:
    """The package's modules one import statement names."""
    if isinstance(node, ast.Import):
        return {alias.name for alias in node.names if alias.name in modules}
    source = _resolve(importer, is_package, node)
    found = {f"{source}.{alias.name}" for alias in node.names if f"{source}.{alias.name}" in modules}
    if len(found) < len(node.names) and source in modules:
        found.add(source)
    return found


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _imports(body: list[ast.stmt], runtime: bool) -> Iterator[tuple[ast.Import | ast.ImportFrom, str]]:
    """Each import statement with where it stands: ``module``, ``deferred`` (in a def) or ``type`` (TYPE_CHECKING)."""
    for node in body:
        if isinstance(node, ast.Import | ast.ImportFrom):
            yield node, "module" if runtime else "type"
        elif isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            for inner in ast.walk(node):
                if isinstance(inner, ast.Import | ast.ImportFrom):
                    yield inner, "deferred"
        elif isinstance(node, ast.ClassDef):
            yield from _imports(node.body, runtime)
        elif isinstance(node, ast.If):
            yield from _imports(node.body, runtime and not _is_type_checking(node))
            yield from _imports(node.orelse, runtime)
        elif isinstance(node, ast.Try | ast.With):
            for block in _blocks(node):
                yield from _imports(block, runtime)


def import_graph(root: Path, package: str = "wmr_rt") -> ImportGraph:
    """The import graph of ``package``'s modules, from their source."""
    paths = {module_name(root, p): p for p in python_files(root / package)}
    modules = set(paths)
    graph = ImportGraph(sorted(modules), {m: set() for m in modules}, all_edges={m: set() for m in modules})
    for name, path in paths.items():
        is_package = path.name == "__init__.py"
        for node, where in _imports(parse(path).body, True):
            targets = _targets(name, is_package, node, modules) - {name}
            graph.all_edges[name] |= targets
            if where == "module":
                graph.edges[name] |= targets
            elif targets and where == "deferred":
                graph.deferred += len(targets)
            elif targets:
                graph.type_only += len(targets)
    return graph


def strongly_connected(edges: dict[str, set[str]]) -> list[list[str]]:
    """Tarjan's strongly connected components of more than one node, each sorted, largest first."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(node: str) -> None:  # recursion depth: the longest import chain, a few dozen at most
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for succ in sorted(edges.get(node, ())):
            if succ not in index:
                visit(succ)
                low[node] = min(low[node], low[succ])
            elif succ in on_stack:
                low[node] = min(low[node], index[succ])
        if low[node] == index[node]:
            component = []
            while True:
                top = stack.pop()
                on_stack.discard(top)
                component.append(top)
                if top == node:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for node in sorted(edges):
        if node not in index:
            visit(node)
    return sorted(found, key=lambda c: (-len(c), c))


def back_edges(edges: dict[str, set[str]]) -> list[tuple[str, str]]:
    """The edges of a depth-first walk (nodes and successors in sorted order) that point to a node on its stack."""
    state: dict[str, int] = {}  # 1 on the stack, 2 done
    found: list[tuple[str, str]] = []

    def visit(node: str) -> None:
        state[node] = 1
        for succ in sorted(edges.get(node, ())):
            if state.get(succ) == 1:
                found.append((node, succ))
            elif succ not in state:
                visit(succ)
        state[node] = 2

    for node in sorted(edges):
        if node not in state:
            visit(node)
    return found


def unit_edges(graph: ImportGraph, package: str = "wmr_rt") -> dict[str, set[str]]:
    """The module edges folded onto units (``wmr_rt.law``, ``wmr_rt.session``, ...), without a unit's own edges."""

    def unit(module: str) -> str:
        return ".".join(module.split(".")[:2]) if module != package else package

    folded: dict[str, set[str]] = {unit(m): set() for m in graph.modules}
    for source, targets in graph.edges.items():
        folded[unit(source)] |= {unit(t) for t in targets} - {unit(source)}
    return folded


def duplicates_line(root: Path) -> str:
    """The first line of ``duplicates --repo ROOT`` (the pair count), or why there is none."""
    exe = shutil.which("duplicates")
    if exe is None:
        return "duplicates: not on PATH"
    done = subprocess.run([exe, "--repo", str(root), "--seconds", "120"], capture_output=True, text=True, check=False)
    lines = [line for line in done.stdout.splitlines() if line.strip()]
    tail = [line for line in lines if line.startswith(("incomplete:", "left out:"))]
    return "; ".join(lines[:1] + tail) if lines else f"duplicates: no output (exit {done.returncode})"


def report(root: Path) -> list[str]:
    """The report's lines for the checkout at ``root``."""
    out = [f"house report: {root}", "", f"the {LONGEST} longest functions of wmr_rt (lines):"]
    out += [f"  {f.lines:5d}  {f.path}:{f.qualname}" for f in longest_functions(root)]
    out += ["", "lines per unit (lines, files):"]
    for package in PACKAGES:
        if not (root / package).is_dir():
            out.append(f"  {package}/: absent")
            continue
        units = lines_per_unit(root, package)
        total = sum(lines for lines, _ in units.values())
        out.append(f"  {package}/: {total} lines in {sum(files for _, files in units.values())} files")
        out += [f"    {lines:6d} {files:3d}  {unit}" for unit, (lines, files) in units.items()]
    graph = import_graph(root)
    out += _graph_lines(graph)
    out += ["", duplicates_line(root)]
    return out


def _graph_lines(graph: ImportGraph) -> list[str]:
    count = sum(len(t) for t in graph.edges.values())
    out = [
        "",
        f"import graph of wmr_rt: {len(graph.modules)} modules, {count} module-level edges "
        f"(besides: {graph.deferred} imports in function bodies, {graph.type_only} under TYPE_CHECKING)",
    ]
    cycles = strongly_connected(graph.edges)
    out.append(f"  cycles (strongly connected components > 1): {len(cycles)}")
    out += [f"    {len(c)}: {', '.join(c)}" for c in cycles]
    back = back_edges(graph.edges)
    out.append(f"  back edges (depth-first, sorted order): {len(back)}")
    out += [f"    {a} -> {b}" for a, b in back]
    units = unit_edges(graph)
    unit_cycles = strongly_connected(units)
    out.append(f"  cycles among units: {len(unit_cycles)}")
    out += [f"    {len(c)}: {', '.join(c)}" for c in unit_cycles]
    out.append(f"  back edges among units: {', '.join(f'{a} -> {b}' for a, b in back_edges(units)) or 'none'}")
    out.append("  module-level edges:")
    out += [f"    {m} -> {', '.join(sorted(graph.edges[m]))}" for m in graph.modules if graph.edges[m]]
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tools.house_report", description=__doc__.split("\n\n")[0])
    parser.add_argument("--root", type=Path, default=Path(__file__).resolve().parents[1], help="the checkout")
    args = parser.parse_args(argv)
    root: Path = args.root.resolve()
    if not (root / "wmr_rt").is_dir():
        parser.error(f"--root {root}: no wmr_rt/ folder there")
    try:
        print("\n".join(report(root)))
    except SyntaxError as exc:
        print(f"house_report: cannot parse {exc.filename}:{exc.lineno}: {exc.msg}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
