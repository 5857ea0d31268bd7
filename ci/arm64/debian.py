"""Debian archive metadata, pure: Release and Packages files, version order, relation fields, dependency closure.

Debian's own semantics come from python-debian (pinned in the harness's ``ci`` extra): the version order (dpkg's)
and the relation syntax. The deb822 paragraph reader stays here because it refuses what python-debian passes over
in silence (a line that is no ``Field: value``, a continuation before any field), and the closure because
python-debian has none (``apt-get`` would need a package manager state of its own for a foreign architecture).

Nothing here touches the network or the disk beyond what it is handed: ``ci.arm64.fetch`` downloads, this
module reads. The closure is close to what ``apt-get install --no-install-recommends`` picks on an empty system
for the same roots, simplified the way a sysroot allows (no package manager state, no maintainer scripts):
Depends and Pre-Depends only (Recommends and Suggests are not followed), the first alternative of an ``a | b``
group that the index can satisfy, the newest version that meets the relation, and no conflict handling (one
suite, one architecture: the archive is consistent by construction).
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field

from debian.deb822 import PkgRelation
from debian.debian_support import version_compare

# --- Debian version order: python-debian's, dpkg's algorithm ------------------------------------------------------


def compare_versions(a: str, b: str) -> int:
    """Negative, zero or positive as Debian version ``a`` sorts before, equal to or after ``b`` (python-debian's
    ``version_compare``, dpkg's verrevcmp; a string that is no Debian version raises ValueError)."""
    return int(version_compare(a, b))


_OPERATORS: dict[str, Callable[[int], bool]] = {
    "<<": lambda c: c < 0,
    "<=": lambda c: c <= 0,
    "=": lambda c: c == 0,
    ">=": lambda c: c >= 0,
    ">>": lambda c: c > 0,
    "<": lambda c: c <= 0,  # obsolete spellings: dpkg reads them as <= and >=
    ">": lambda c: c >= 0,
}


def version_satisfies(version: str, op: str, wanted: str) -> bool:
    """Whether ``version`` meets the relation ``(op wanted)``."""
    try:
        test = _OPERATORS[op]
    except KeyError:
        raise ValueError(f"unknown version relation {op!r}") from None
    return test(compare_versions(version, wanted))


# --- relation fields (Depends, Pre-Depends, Provides) -------------------------------------------------------------

_NAME = re.compile(r"[a-z0-9][a-z0-9+.\-]*")  # a package name (Debian policy 5.6.1)


@dataclass(frozen=True)
class Relation:
    """One ``name[:arch] [(op version)] [[arch list]]`` term of a relation field."""

    name: str
    op: str | None = None
    version: str | None = None
    arch: str | None = None  # the ``:any`` / ``:native`` / ``:arm64`` qualifier
    archs: tuple[str, ...] = ()  # a ``[amd64 !i386]`` restriction (build relations only; honoured when present)

    def applies_to(self, arch: str) -> bool:
        """Whether a ``[...]`` restriction lets this term count on ``arch`` (no restriction: always)."""
        if not self.archs:
            return True
        negated = [a[1:] for a in self.archs if a.startswith("!")]
        if negated:
            return arch not in negated
        return arch in self.archs

    def __str__(self) -> str:
        qual = f":{self.arch}" if self.arch else ""
        ver = f" ({self.op} {self.version})" if self.op else ""
        return f"{self.name}{qual}{ver}"


def parse_relations(text: str) -> list[list[Relation]]:
    """A relation field as groups of alternatives: ``a (>= 1), b | c`` -> ``[[a>=1], [b, c]]``, read by
    python-debian's ``PkgRelation.parse_relations``. It returns a term it cannot read raw, as a name (``libc6 (>=
    )``): such a name, no package name, is a ValueError here."""
    groups: list[list[Relation]] = []
    text = ",".join(g for g in text.split(",") if g.strip())  # no empty groups: python-debian warns of each
    for parsed in PkgRelation.parse_relations(text) if text else ():
        group: list[Relation] = []
        for alt in parsed:
            if not _NAME.fullmatch(alt["name"]):
                raise ValueError(f"cannot read the relation {alt['name'].strip()!r} in {text!r}")
            op, version = alt["version"] or (None, None)
            archs = tuple(("" if r.enabled else "!") + r.arch for r in alt["arch"] or ())
            group.append(Relation(alt["name"], op, version, alt["archqual"], archs))
        groups.append(group)
    return groups


# --- deb822 files (Packages, status, Release) ---------------------------------------------------------------------


def parse_deb822(text: str) -> Iterator[dict[str, str]]:
    """The paragraphs of a deb822 file as ``{field: value}``; continuation lines are joined with newlines."""
    para: dict[str, str] = {}
    last: str | None = None
    for line in text.splitlines():
        if not line.strip():
            if para:
                yield para
            para, last = {}, None
            continue
        if line[0] in " \t":
            if last is None:
                raise ValueError(f"a continuation line before any field: {line!r}")
            para[last] += "\n" + line.strip()
            continue
        key, colon, value = line.partition(":")
        if not colon:
            raise ValueError(f"not a 'Field: value' line: {line!r}")
        last = key.strip()
        para[last] = value.strip()
    if para:
        yield para


@dataclass(frozen=True)
class FileEntry:
    """One file named by a Release file: its SHA256 and size."""

    path: str
    sha256: str
    size: int


def parse_release(text: str) -> dict[str, FileEntry]:
    """The ``SHA256:`` section of a (verified, signature-stripped) Release file, by path."""
    paras = list(parse_deb822(text))
    if not paras or "SHA256" not in paras[0]:
        raise ValueError("the Release file has no SHA256 section")
    out: dict[str, FileEntry] = {}
    for line in paras[0]["SHA256"].splitlines():
        words = line.split()
        if not words:
            continue
        if len(words) != 3 or not re.fullmatch(r"[0-9a-f]{64}", words[0]):
            raise ValueError(f"bad SHA256 line in the Release file: {line!r}")
        out[words[2]] = FileEntry(words[2], words[0], int(words[1]))
    return out


@dataclass(frozen=True)
class Package:
    """One binary package of an index (or of the host's dpkg status)."""

    name: str
    version: str
    arch: str
    depends: tuple[tuple[Relation, ...], ...] = ()
    provides: tuple[Relation, ...] = ()
    filename: str = ""  # pool path, relative to the mirror's root
    sha256: str = ""
    size: int = 0
    essential: bool = False
    multi_arch: str = ""

    @classmethod
    def from_fields(cls, fields: Mapping[str, str]) -> Package:
        depends: list[tuple[Relation, ...]] = []
        for key in ("Pre-Depends", "Depends"):
            if key in fields:
                depends += [tuple(g) for g in parse_relations(fields[key])]
        provides = tuple(g[0] for g in parse_relations(fields.get("Provides", "")))
        return cls(
            name=fields["Package"],
            version=fields["Version"],
            arch=fields.get("Architecture", ""),
            depends=tuple(depends),
            provides=provides,
            filename=fields.get("Filename", ""),
            sha256=fields.get("SHA256", ""),
            size=int(fields.get("Size", "0") or 0),
            essential=fields.get("Essential", "") == "yes",
            multi_arch=fields.get("Multi-Arch", ""),
        )

    @property
    def deb_name(self) -> str:
        """The .deb's file name in the pool (its Filename's last part)."""
        return self.filename.rsplit("/", 1)[-1]

    def __str__(self) -> str:
        return f"{self.name}_{self.version}_{self.arch}"


def parse_packages(text: str) -> list[Package]:
    """Every package of a Packages file (``Package`` and ``Version`` are required in each paragraph)."""
    out = []
    for fields in parse_deb822(text):
        if "Package" not in fields or "Version" not in fields:
            raise ValueError(f"a Packages paragraph without Package/Version: {sorted(fields)}")
        out.append(Package.from_fields(fields))
    return out


def parse_status(text: str) -> list[Package]:
    """The packages that dpkg's status file says are installed (``Status: install ok installed``)."""
    out = []
    for fields in parse_deb822(text):
        if fields.get("Status", "").split()[-1:] == ["installed"] and "Version" in fields:
            out.append(Package.from_fields(fields))
    return out


# --- an index and the dependency closure --------------------------------------------------------------------------


class ResolveError(RuntimeError):
    """A dependency that no package of the index (nor an installed one) satisfies; the message names the chain."""


@dataclass
class Index:
    """Packages by name and by what they provide, for one architecture (``all`` packages count for every one)."""

    arch: str
    by_name: dict[str, list[Package]] = field(default_factory=dict)
    providers: dict[str, list[tuple[Package, Relation]]] = field(default_factory=dict)

    @classmethod
    def build(cls, arch: str, packages: Iterable[Package]) -> Index:
        index = cls(arch)
        for pkg in packages:
            index.add(pkg)
        return index

    def add(self, pkg: Package) -> None:
        if pkg.arch not in (self.arch, "all"):
            return
        self.by_name.setdefault(pkg.name, []).append(pkg)
        self.by_name[pkg.name].sort(key=_VersionKey, reverse=True)
        for prov in pkg.provides:
            self.providers.setdefault(prov.name, []).append((pkg, prov))

    def candidates(self, rel: Relation) -> list[Package]:
        """Packages that satisfy ``rel``, newest real package first, then providers (a versioned relation is met
        by a provider only through a versioned Provides, as in dpkg)."""
        out = [p for p in self.by_name.get(rel.name, []) if _meets(p.version, rel)]
        for pkg, prov in self.providers.get(rel.name, []):
            if _provides(prov, rel) and pkg not in out:
                out.append(pkg)
        return out

    def satisfied_by(self, rel: Relation, chosen: Mapping[str, Package]) -> Package | None:
        """A package of ``chosen`` (by name) that already satisfies ``rel``, if any."""
        pkg = chosen.get(rel.name)
        if pkg is not None and _meets(pkg.version, rel):
            return pkg
        for provider, prov in self.providers.get(rel.name, []):
            have = chosen.get(provider.name)
            if have is not None and have.version == provider.version and _provides(prov, rel):
                return have
        return None


def _meets(version: str, rel: Relation) -> bool:
    return rel.op is None or version_satisfies(version, rel.op, rel.version or "")


def _provides(prov: Relation, rel: Relation) -> bool:
    """Whether a Provides term meets ``rel``: always when unversioned; a versioned one only through ``(= v)``."""
    if rel.op is None:
        return True
    return prov.op == "=" and prov.version is not None and version_satisfies(prov.version, rel.op, rel.version or "")


class _VersionKey:
    """Sort key for packages by Debian version order."""

    __slots__ = ("pkg",)

    def __init__(self, pkg: Package) -> None:
        self.pkg = pkg

    def __lt__(self, other: _VersionKey) -> bool:
        return compare_versions(self.pkg.version, other.pkg.version) < 0


def resolve(
    roots: Sequence[str],
    index: Index,
    installed: Index | None = None,
    skip: Mapping[str, str] | None = None,
) -> list[Package]:
    """The packages to unpack for ``roots`` and everything they depend on, roots first, then breadth-first.

    ``installed``: packages already present (the host's dpkg status, for host tools): a dependency they satisfy is
    not downloaded. ``skip``: names (real or virtual) deliberately left out, with the reason: a dependency group
    that names one of them is taken as met. Raises ResolveError when a dependency cannot be met.
    """
    skip = skip or {}
    chosen: dict[str, Package] = {}
    order: list[Package] = []
    queue: list[tuple[Package, tuple[str, ...]]] = []
    installed_pkgs: dict[str, Package] = {}
    if installed is not None:
        installed_pkgs = {name: pkgs[0] for name, pkgs in installed.by_name.items()}

    def take(pkg: Package, chain: tuple[str, ...]) -> None:
        chosen[pkg.name] = pkg
        order.append(pkg)
        queue.append((pkg, chain))

    for root in roots:
        rel = parse_relations(root)[0][0]
        found = index.candidates(rel)
        if not found:
            raise ResolveError(f"{root}: no such package in the {index.arch} index")
        if rel.name not in chosen:
            take(found[0], (str(found[0]),))
    while queue:
        pkg, chain = queue.pop(0)
        for group in pkg.depends:
            alts = [r for r in group if r.applies_to(index.arch)]
            if not alts or any(r.name in skip for r in alts):
                continue
            if any(index.satisfied_by(r, chosen) for r in alts):
                continue
            if installed is not None and any(installed.satisfied_by(r, installed_pkgs) for r in alts):
                continue
            pick = next((c for r in alts for c in index.candidates(r)), None)
            if pick is None:
                wanted = " | ".join(str(r) for r in alts)
                why = " <- ".join(reversed(chain))
                raise ResolveError(f"nothing in the {index.arch} index satisfies {wanted} (needed by {why})")
            if pick.name in chosen:  # an older/newer version was taken for another relation: the archive's one wins
                have = chosen[pick.name]
                raise ResolveError(f"{pkg} needs {' | '.join(str(r) for r in alts)} but {have} is already chosen")
            take(pick, (*chain, str(pick)))
    return order
