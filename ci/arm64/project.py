"""The checkout's distributions as the aarch64 interpreter needs them: metadata and the requirements to fetch.

The aarch64 sysroot has no pip-installed copy of the project: the checkout itself is on its PYTHONPATH. What an
install would add is the *metadata*: ``wmr-rt`` finds its subcommands (``demo``, ``sim``, ``log`` ...) and
python-can its ``.mcap`` plug-in through entry points. :func:`dist_info_files` writes, for each pyproject of the
checkout (the root one and ``*/pyproject.toml`` one level down, e.g. ``harness/``), the ``METADATA`` and
``entry_points.txt`` that pip would install, straight from its ``[project]`` table, so the aarch64 run always sees
the entry points of the checkout as it is.

:func:`requirements` gathers what those distributions need from PyPI (dependencies and every extra, less the
checkout's own distributions and the host-only tools of :data:`HOST_ONLY`), and :func:`host_pins` pins each of them,
and everything they pull in, to the version installed in the running (host) environment, so the aarch64 run
tests the versions the host tests.
"""

from __future__ import annotations

import importlib.metadata
import re
import tomllib
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

from packaging.markers import Marker
from packaging.requirements import InvalidRequirement, Requirement
from packaging.utils import canonicalize_name

#: Requirements of the checkout that the aarch64 run does not fetch, with the reason.
HOST_ONLY: Mapping[str, str] = {
    "ruff": "lint: `make lint` runs it on the host; no test imports it",
    "mypy": "type check: `make lint` runs it on the host; no test imports it",
}


@dataclass(frozen=True)
class Distribution:
    """One pyproject's ``[project]``: name, version, requirements, entry points."""

    name: str
    version: str
    root: Path
    dependencies: tuple[str, ...] = ()
    extras: Mapping[str, tuple[str, ...]] = field(default_factory=dict)
    entry_points: Mapping[str, Mapping[str, str]] = field(default_factory=dict)

    @classmethod
    def from_pyproject(cls, path: Path) -> Distribution:
        data = tomllib.loads(path.read_text())
        project = data.get("project")
        if not isinstance(project, dict) or "name" not in project:
            raise ValueError(f"{path}: no [project] table with a name")
        if "version" not in project:
            raise ValueError(f"{path}: [project] has no static version (a dynamic one needs a build to read)")
        groups: dict[str, dict[str, str]] = {}
        if project.get("scripts"):
            groups["console_scripts"] = dict(project["scripts"])
        if project.get("gui-scripts"):
            groups["gui_scripts"] = dict(project["gui-scripts"])
        for group, entries in (project.get("entry-points") or {}).items():
            groups[group] = dict(entries)
        extras = {k: tuple(v) for k, v in (project.get("optional-dependencies") or {}).items()}
        return cls(
            name=str(project["name"]),
            version=str(project["version"]),
            root=path.parent,
            dependencies=tuple(project.get("dependencies") or ()),
            extras=extras,
            entry_points=groups,
        )

    @property
    def folder_name(self) -> str:
        """``wmr_rt``: the name as metadata folders spell it (runs of ``-_.`` as one ``_``)."""
        return re.sub(r"[-_.]+", "_", self.name)

    @property
    def dist_info_name(self) -> str:
        """``wmr_rt-0.1.0.dist-info``: the folder name pip gives the installed metadata."""
        return f"{self.folder_name}-{self.version}.dist-info"


def find_distributions(checkout: Path) -> list[Distribution]:
    """The root pyproject and any ``*/pyproject.toml`` one folder down (hidden folders and venvs skipped)."""
    checkout = checkout.resolve()
    paths = [checkout / "pyproject.toml"] if (checkout / "pyproject.toml").is_file() else []
    for sub in sorted(checkout.glob("*/pyproject.toml")):
        folder = sub.parent.name
        if folder.startswith(".") or (sub.parent / "pyvenv.cfg").exists():
            continue
        paths.append(sub)
    if not paths:
        raise ValueError(f"no pyproject.toml in {checkout}")
    return [Distribution.from_pyproject(p) for p in paths]


def entry_points_text(groups: Mapping[str, Mapping[str, str]]) -> str:
    """``entry_points.txt`` in the format pip writes (an INI file, one section per group)."""
    parts = []
    for group in sorted(groups):
        lines = "".join(f"{name} = {target}\n" for name, target in sorted(groups[group].items()))
        parts.append(f"[{group}]\n{lines}")
    return "\n".join(parts)


def dist_info_files(dist: Distribution) -> dict[str, str]:
    """The files of the distribution's dist-info folder, by name."""
    requires = "".join(f"Requires-Dist: {r}\n" for r in dist.dependencies)
    for extra, reqs in sorted(dist.extras.items()):
        requires += f"Provides-Extra: {extra}\n"
        requires += "".join(f"Requires-Dist: {_with_extra(r, extra)}\n" for r in reqs)
    metadata = f"Metadata-Version: 2.1\nName: {dist.name}\nVersion: {dist.version}\n{requires}"
    files = {"METADATA": metadata, "INSTALLER": "ci.arm64\n"}
    if dist.entry_points:
        files["entry_points.txt"] = entry_points_text(dist.entry_points)
    return files


def console_script(target: str, interpreter: Path) -> str:
    """The text pip writes for a ``console_scripts`` entry point ``module:attr`` (``module:obj.attr`` too)."""
    module, colon, attr = target.partition(":")
    if not colon or not module.strip() or not attr.strip():
        raise ValueError(f"a console script needs module:attribute, got {target!r}")
    module, attr = module.strip(), attr.strip().split()[0]
    head = attr.split(".")[0]
    return (
        f"#!{interpreter}\n"
        "# -*- coding: utf-8 -*-\n"
        "import re\n"
        "import sys\n"
        f"from {module} import {head}\n"
        "if __name__ == '__main__':\n"
        "    sys.argv[0] = re.sub(r'(-script\\.pyw|\\.exe)?$', '', sys.argv[0])\n"
        f"    sys.exit({attr}())\n"
    )


def console_scripts(dists: Iterable[Distribution], interpreter: Path) -> dict[str, str]:
    """``{name: text}`` of every console script of the distributions, run by ``interpreter``."""
    out: dict[str, str] = {}
    for dist in dists:
        for name, target in dist.entry_points.get("console_scripts", {}).items():
            out[name] = console_script(target, interpreter)
    return out


def _with_extra(req: str, extra: str) -> str:
    parsed = Requirement(req)
    marker = f"extra == {extra!r}"
    if parsed.marker is not None:
        marker = f"({parsed.marker}) and {marker}"
    parsed.marker = Marker(marker)
    return str(parsed)


def requirements(dists: Iterable[Distribution], target: Mapping[str, str]) -> tuple[list[str], dict[str, str]]:
    """What the distributions need from PyPI (all dependencies and extras, with markers evaluated for ``target``,
    one requirement a name with the specifiers merged), and what was left out and why."""
    dists = list(dists)
    local = {canonicalize_name(d.name): d for d in dists}
    keep: dict[str, Requirement] = {}
    left_out: dict[str, str] = {}
    for dist in dists:
        for req_text in (*dist.dependencies, *(r for reqs in dist.extras.values() for r in reqs)):
            req = Requirement(req_text)
            name = canonicalize_name(req.name)
            if name in local:
                where = local[name].root.name
                left_out[name] = f"a distribution of this checkout ({where}/pyproject.toml): run from the checkout"
                continue
            if name in HOST_ONLY:
                left_out[name] = HOST_ONLY[name]
                continue
            if req.marker is not None and not req.marker.evaluate({**target, "extra": ""}):
                left_out[name] = f"its marker ({req.marker}) is false on the target"
                continue
            req.marker = None
            have = keep.get(name)
            if have is None:
                req.name = name
                keep[name] = req
            else:
                have.specifier &= req.specifier
                have.extras |= req.extras
    return [str(keep[n]) for n in sorted(keep)], left_out


def target_environment(python_version: str, machine: str = "aarch64") -> dict[str, str]:
    """Marker variables of the target interpreter (CPython ``python_version`` on Linux/``machine``)."""
    major_minor = ".".join(python_version.split(".")[:2])
    return {
        "implementation_name": "cpython",
        "implementation_version": python_version,
        "os_name": "posix",
        "platform_machine": machine,
        "platform_python_implementation": "CPython",
        "platform_release": "",
        "platform_system": "Linux",
        "platform_version": "",
        "python_full_version": python_version,
        "python_version": major_minor,
        "sys_platform": "linux",
    }


def host_pins(
    reqs: Iterable[str],
    target: Mapping[str, str],
    version_of: Callable[[str], str | None] | None = None,
    requires_of: Callable[[str], list[str]] | None = None,
) -> dict[str, str]:
    """``{name: version}`` for each requirement and everything it requires, as installed in the running (host)
    environment (``version_of`` / ``requires_of``: the lookups, importlib.metadata by default). Requirements are
    followed with markers evaluated for ``target`` and the extras asked for; a name not installed here is left
    unpinned (pip then picks it) and not followed."""
    version_of = version_of or _installed_version
    requires_of = requires_of or _installed_requires
    pins: dict[str, str] = {}
    todo = [(Requirement(text).name, frozenset(Requirement(text).extras)) for text in reqs]
    seen: set[tuple[str, frozenset[str]]] = set()
    while todo:
        name, extras = todo.pop()
        key = (canonicalize_name(name), extras)
        if key in seen:
            continue
        seen.add(key)
        version = version_of(name)
        if version is None:
            continue
        pins[key[0]] = version
        for text in requires_of(name):
            try:
                req = Requirement(text)
            except InvalidRequirement:
                continue
            wanted = extras or frozenset({""})
            if req.marker is not None and not any(req.marker.evaluate({**target, "extra": e}) for e in wanted):
                continue
            todo.append((req.name, frozenset(req.extras)))
    return dict(sorted(pins.items()))


def _installed_version(name: str) -> str | None:
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return None


def _installed_requires(name: str) -> list[str]:
    try:
        return list(importlib.metadata.requires(name) or [])
    except importlib.metadata.PackageNotFoundError:
        return []
