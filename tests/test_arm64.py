"""The aarch64 route's pure parts (ci/arm64): Debian metadata, dependency closure, cache, wheels, metadata.

No network: archives are made here, downloads are file:// URLs, pip is never run. The route itself (qemu-user,
the arm64 sysroot) is exercised by ``make test-aarch64``.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
from pathlib import Path
from typing import Any

import pytest

from ci.arm64 import cache, debian, fetch, project, route, wheels
from ci.arm64.debian import Index, Relation, ResolveError, compare_versions, parse_relations, resolve

# --- versions -----------------------------------------------------------------------------------------------------

# Each pair sorts a < b in dpkg's order (dpkg --compare-versions a lt b).
ORDERED = [
    ("1.0", "1.1"),
    ("1.0", "1.0.1"),
    ("1.0~rc1", "1.0"),
    ("1.0~~", "1.0~"),
    ("1.0~", "1.0"),
    ("1.0", "1.0a"),
    ("1.0a", "1.0+"),
    ("1.0", "1:0.1"),
    ("2.36-9+deb12u4", "2.36-9+deb12u14"),
    ("1.0-1", "1.0-1+b1"),
    ("1.0-1", "1.0-2"),
    ("1.0-9", "1.0-10"),
    ("3.11.2-6", "3.11.2-6+deb12u8"),
    ("7.2+dfsg-7+deb12u18", "7.2+dfsg-7+deb12u18+b3"),
    ("1.0009", "1.10"),
    ("0.9", "1.0~beta"),
    ("1.2.13.dfsg-1", "1:1.2.13.dfsg-1"),
    # A digit against a non-digit run weighs 0 (dpkg's order()): pairs of versions in bookworm's arm64 index, each
    # checked with dpkg --compare-versions (the comparator once got them backwards: 48 of 200,000 random pairs).
    ("0.5.1+~cs7.1.5-5", "0.5.ds-5"),
    ("0.25-3", "0.F-3-9"),
    ("0.2.3-5", "0.2.dfsg1-9+b4"),
    ("0.0~20191115+da2db41-1.1", "0.0~git20150311-3"),
]


@pytest.mark.parametrize(("a", "b"), ORDERED)
def test_versions_sort_as_dpkg_does(a: str, b: str) -> None:
    assert compare_versions(a, b) < 0
    assert compare_versions(b, a) > 0
    assert compare_versions(a, a) == 0


def test_equal_versions_with_leading_zeros_and_zero_epoch() -> None:
    assert compare_versions("1.01", "1.1") == 0
    assert compare_versions("0:1.0-1", "1.0-1") == 0


@pytest.mark.parametrize(
    ("version", "op", "wanted", "ok"),
    [
        ("2.36-9", ">=", "2.34", True),
        ("2.33", ">=", "2.34", False),
        ("1.0", "<<", "1.0", False),
        ("1.0~rc1", "<<", "1.0", True),
        ("1.0", "=", "1.0", True),
        ("1.0", ">>", "1.0", False),
        ("1.1", ">>", "1.0", True),
        ("1.0", "<=", "1.0", True),
        ("1.0", "<", "1.0", True),  # obsolete spelling of <=
        ("1.0", ">", "1.0", True),  # obsolete spelling of >=
    ],
)
def test_version_relations(version: str, op: str, wanted: str, ok: bool) -> None:
    assert debian.version_satisfies(version, op, wanted) is ok


def test_an_unknown_relation_operator_is_an_error() -> None:
    with pytest.raises(ValueError, match="unknown version relation"):
        debian.version_satisfies("1", "~=", "1")


# --- relation fields ----------------------------------------------------------------------------------------------


def test_relations_parse_groups_alternatives_versions_and_qualifiers() -> None:
    groups = parse_relations(
        "libc6 (>= 2.34), media-types | mime-support, python3:any (>= 3.11~), foo [amd64 arm64] <!nocheck>, bar(<<2)"
    )
    assert groups == [
        [Relation("libc6", ">=", "2.34")],
        [Relation("media-types"), Relation("mime-support")],
        [Relation("python3", ">=", "3.11~", arch="any")],
        [Relation("foo", archs=("amd64", "arm64"))],
        [Relation("bar", "<<", "2")],
    ]
    assert str(groups[2][0]) == "python3:any (>= 3.11~)"


def test_architecture_restrictions() -> None:
    only = Relation("x", archs=("amd64",))
    not_i386 = Relation("x", archs=("!i386",))
    assert only.applies_to("amd64") and not only.applies_to("arm64")
    assert not_i386.applies_to("arm64") and not not_i386.applies_to("i386")
    assert Relation("x").applies_to("anything")


@pytest.mark.parametrize("text", ["libc6 (>= )", "Bad_Name", "a (>= 1) junk", "(>= 1)"])
def test_unreadable_relations_are_errors(text: str) -> None:
    with pytest.raises(ValueError, match="cannot read the relation"):
        parse_relations(text)


def test_empty_relation_fields_and_trailing_commas() -> None:
    assert parse_relations("") == []
    assert parse_relations("a, ") == [[Relation("a")]]


# --- deb822 files -------------------------------------------------------------------------------------------------

PACKAGES = """\
Package: python3.11
Version: 3.11.2-6+deb12u8
Architecture: arm64
Depends: python3.11-minimal (= 3.11.2-6+deb12u8), media-types | mime-support
Recommends: ca-certificates
Description: Interactive high-level object-oriented language (version 3.11)
 A second line of the description,
 and a third.
Filename: pool/main/p/python3.11/python3.11_3.11.2-6+deb12u8_arm64.deb
Size: 574236
SHA256: 76b445c9428db92fb8f17a322a99e3e54b3f8d0eeac76d80d5d6fff95f5dd526

Package: python3.11-minimal
Version: 3.11.2-6+deb12u8
Architecture: arm64
Pre-Depends: libc6 (>= 2.35)
Depends: zlib1g (>= 1:1.2.0)
Filename: pool/main/p/python3.11/python3.11-minimal_3.11.2-6+deb12u8_arm64.deb
Size: 1861304
SHA256: 1111111111111111111111111111111111111111111111111111111111111111

Package: mime-support
Version: 3.66
Architecture: all
Filename: pool/main/m/mime-support/mime-support_3.66_all.deb
Size: 1000
SHA256: 2222222222222222222222222222222222222222222222222222222222222222

Package: libc6
Version: 2.36-9+deb12u14
Architecture: arm64
Depends: libgcc-s1
Filename: pool/main/g/glibc/libc6_2.36-9+deb12u14_arm64.deb
Size: 2324660
SHA256: 3333333333333333333333333333333333333333333333333333333333333333

Package: libc6
Version: 2.36-9+deb12u4
Architecture: arm64
Depends: libgcc-s1
Filename: pool/main/g/glibc/libc6_2.36-9+deb12u4_arm64.deb
Size: 2324000
SHA256: 4444444444444444444444444444444444444444444444444444444444444444

Package: libgcc-s1
Version: 12.2.0-14
Architecture: arm64
Depends: gcc-12-base (= 12.2.0-14), libc6 (>= 2.35)
Filename: pool/main/g/gcc-12/libgcc-s1_12.2.0-14_arm64.deb
Size: 34816
SHA256: 5555555555555555555555555555555555555555555555555555555555555555

Package: gcc-12-base
Version: 12.2.0-14
Architecture: arm64
Filename: pool/main/g/gcc-12/gcc-12-base_12.2.0-14_arm64.deb
Size: 37624
SHA256: 6666666666666666666666666666666666666666666666666666666666666666

Package: zlib-ng-compat
Version: 2.0-1
Architecture: arm64
Provides: zlib1g (= 1:1.3), libz-virtual
Filename: pool/main/z/zlib-ng/zlib-ng-compat_2.0-1_arm64.deb
Size: 9000
SHA256: 7777777777777777777777777777777777777777777777777777777777777777

Package: python3.11-minimal
Version: 3.11.2-6+deb12u8
Architecture: amd64
Depends: never-there
Filename: pool/main/p/python3.11/python3.11-minimal_3.11.2-6+deb12u8_amd64.deb
Size: 1
SHA256: 8888888888888888888888888888888888888888888888888888888888888888
"""


def _index(text: str = PACKAGES, arch: str = "arm64") -> Index:
    return Index.build(arch, debian.parse_packages(text))


def test_deb822_paragraphs_fields_and_continuation_lines() -> None:
    paras = list(debian.parse_deb822(PACKAGES))
    assert len(paras) == 9
    assert paras[0]["Description"].splitlines() == [
        "Interactive high-level object-oriented language (version 3.11)",
        "A second line of the description,",
        "and a third.",
    ]
    assert paras[1]["Pre-Depends"] == "libc6 (>= 2.35)"


@pytest.mark.parametrize("text", [" starts with a continuation", "Package: a\nno colon here\n"])
def test_malformed_deb822_is_an_error(text: str) -> None:
    with pytest.raises(ValueError, match=r"continuation|Field: value"):
        list(debian.parse_deb822(text))


def test_packages_carry_pre_depends_first_then_depends_and_their_pool_file() -> None:
    pkgs = {(p.name, p.arch, p.version): p for p in debian.parse_packages(PACKAGES)}
    minimal = pkgs[("python3.11-minimal", "arm64", "3.11.2-6+deb12u8")]
    assert [g[0].name for g in minimal.depends] == ["libc6", "zlib1g"]
    assert minimal.deb_name == "python3.11-minimal_3.11.2-6+deb12u8_arm64.deb"
    assert minimal.size == 1861304 and minimal.sha256 == "1" * 64
    assert str(minimal) == "python3.11-minimal_3.11.2-6+deb12u8_arm64"


def test_a_packages_paragraph_without_a_version_is_an_error() -> None:
    with pytest.raises(ValueError, match="without Package/Version"):
        debian.parse_packages("Package: x\nArchitecture: all\n")


def test_status_keeps_only_installed_packages() -> None:
    status = (
        "Package: libisl23\nStatus: install ok installed\nArchitecture: amd64\nVersion: 0.25-1.1\n\n"
        "Package: old\nStatus: deinstall ok config-files\nArchitecture: amd64\nVersion: 1.0\n\n"
        "Package: half\nStatus: install ok half-installed\nArchitecture: amd64\nVersion: 1.0\n"
    )
    assert [p.name for p in debian.parse_status(status)] == ["libisl23"]


RELEASE = """\
Origin: Debian
Suite: oldstable
Codename: bookworm
MD5Sum:
 0ed6d4c8891eb86358b94bb35d9e4da4  1484322 contrib/Contents-all
SHA256:
 9e0b5aabb2465b3d2e7a7fe27f9913846277833f7a2826e7767acccff5b588c5  8790396 main/binary-amd64/Packages.xz
 c7c883a61f348283050d3a754e7c8119117c4019bf65da804c78fdae315866f1 49434864 main/binary-arm64/Packages
"""


def test_release_sha256_section() -> None:
    entries = debian.parse_release(RELEASE)
    assert set(entries) == {"main/binary-amd64/Packages.xz", "main/binary-arm64/Packages"}
    xz = entries["main/binary-amd64/Packages.xz"]
    assert xz.size == 8790396 and xz.sha256.startswith("9e0b5aab")


@pytest.mark.parametrize(
    ("text", "error"),
    [("Origin: Debian\n", "no SHA256"), ("SHA256:\n deadbeef 12 main/x\n", "bad SHA256 line")],
)
def test_bad_release_files_are_errors(text: str, error: str) -> None:
    with pytest.raises(ValueError, match=error):
        debian.parse_release(text)


# --- the index and the closure ------------------------------------------------------------------------------------


def test_the_index_keeps_its_architecture_and_all_and_sorts_newest_first() -> None:
    index = _index()
    assert [p.version for p in index.by_name["libc6"]] == ["2.36-9+deb12u14", "2.36-9+deb12u4"]
    assert [p.arch for p in index.by_name["python3.11-minimal"]] == ["arm64"]
    assert index.by_name["mime-support"][0].arch == "all"
    assert "python3.11-minimal" not in _index(arch="i386").by_name


def test_candidates_meet_the_version_and_versioned_provides() -> None:
    index = _index()
    assert [p.version for p in index.candidates(Relation("libc6", "<<", "2.36-9+deb12u10"))] == ["2.36-9+deb12u4"]
    # zlib1g exists only as zlib-ng-compat's "Provides: zlib1g (= 1:1.3)": it meets >= 1:1.2.0, not >= 1:2.
    assert [p.name for p in index.candidates(Relation("zlib1g", ">=", "1:1.2.0"))] == ["zlib-ng-compat"]
    assert index.candidates(Relation("zlib1g", ">=", "1:2")) == []
    # An unversioned Provides meets only an unversioned relation.
    assert [p.name for p in index.candidates(Relation("libz-virtual"))] == ["zlib-ng-compat"]
    assert index.candidates(Relation("libz-virtual", ">=", "1")) == []


def test_closure_roots_first_then_breadth_first_newest_versions() -> None:
    order = resolve(["python3.11"], _index())
    assert [str(p) for p in order] == [
        "python3.11_3.11.2-6+deb12u8_arm64",
        "python3.11-minimal_3.11.2-6+deb12u8_arm64",
        "mime-support_3.66_all",  # media-types is not in the index: the second alternative is taken
        "libc6_2.36-9+deb12u14_arm64",
        "zlib-ng-compat_2.0-1_arm64",  # zlib1g through its provider
        "libgcc-s1_12.2.0-14_arm64",
        "gcc-12-base_12.2.0-14_arm64",
    ]


def test_a_dependency_already_chosen_is_not_taken_twice_and_cycles_end() -> None:
    # libc6 -> libgcc-s1 -> libc6 (>= 2.35): the chosen libc6 meets it.
    order = resolve(["libc6", "libgcc-s1"], _index())
    assert [p.name for p in order] == ["libc6", "libgcc-s1", "gcc-12-base"]


def test_skipped_names_are_taken_as_met() -> None:
    order = resolve(["python3.11"], _index(), skip={"mime-support": "test", "zlib1g": "test"})
    assert "mime-support" not in [p.name for p in order]
    assert "zlib-ng-compat" not in [p.name for p in order]


def test_installed_packages_satisfy_dependencies_and_are_not_fetched() -> None:
    host = Index.build(
        "arm64",
        debian.parse_status(
            "Package: libc6\nStatus: install ok installed\nArchitecture: arm64\nVersion: 2.36-9+deb12u10\n"
            "Provides: libc6-virtual\n"
        ),
    )
    names = [p.name for p in resolve(["python3.11-minimal"], _index(), installed=host)]
    assert names == ["python3.11-minimal", "zlib-ng-compat"]
    # An installed version too old for the relation does not count: the index's is fetched.
    old = Index.build(
        "arm64",
        debian.parse_status("Package: libc6\nStatus: install ok installed\nArchitecture: arm64\nVersion: 2.31-1\n"),
    )
    assert "libc6" in [p.name for p in resolve(["python3.11-minimal"], _index(), installed=old)]


def test_an_unmet_dependency_names_the_chain() -> None:
    text = PACKAGES + "\nPackage: needs-ghost\nVersion: 1\nArchitecture: arm64\nDepends: python3.11, ghost (>= 2)\n"
    with pytest.raises(ResolveError, match=r"ghost \(>= 2\) \(needed by needs-ghost_1_arm64\)"):
        resolve(["needs-ghost"], _index(text))
    with pytest.raises(ResolveError, match="no such package"):
        resolve(["nothing-like-it"], _index())


def test_two_relations_wanting_different_versions_are_reported() -> None:
    text = PACKAGES + (
        "\nPackage: wants-old-libc\nVersion: 1\nArchitecture: arm64\nDepends: libc6, libc6 (<< 2.36-9+deb12u10)\n"
    )
    with pytest.raises(ResolveError, match="already chosen"):
        resolve(["wants-old-libc"], _index(text))


def test_a_versioned_root() -> None:
    assert str(resolve(["libc6 (<< 2.36-9+deb12u10)"], _index())[0]) == "libc6_2.36-9+deb12u4_arm64"


# --- downloads (file:// URLs) -------------------------------------------------------------------------------------


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def test_download_checks_sha256_and_size_and_leaves_nothing_on_a_mismatch(tmp_path: Path) -> None:
    src = tmp_path / "src" / "a.deb"
    src.parent.mkdir()
    src.write_bytes(b"payload")
    dest = tmp_path / "cache" / "a.deb"
    with pytest.raises(fetch.FetchError, match="SHA256"):
        fetch.download(src.as_uri(), dest, _sha(b"other"), 7)
    with pytest.raises(fetch.FetchError, match="bytes"):
        fetch.download(src.as_uri(), dest, _sha(b"payload"), 8)
    assert not dest.exists() and list(dest.parent.iterdir()) == []
    assert fetch.download(src.as_uri(), dest, _sha(b"payload"), 7).read_bytes() == b"payload"


def test_a_cached_file_with_the_right_checksum_is_not_fetched_again(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    dest = tmp_path / "a.deb"
    dest.write_bytes(b"payload")

    def no_network(url: str, to: Path) -> None:
        raise AssertionError(f"fetched {url}")

    monkeypatch.setattr(fetch, "_get", no_network)
    assert fetch.download("http://mirror.invalid/a.deb", dest, _sha(b"payload"), 7) == dest
    dest.write_bytes(b"damaged")  # a damaged copy is fetched again
    with pytest.raises(AssertionError, match="fetched"):
        fetch.download("http://mirror.invalid/a.deb", dest, _sha(b"payload"), 7)


def test_a_deb_without_a_checksum_in_the_index_is_refused(tmp_path: Path) -> None:
    pkg = debian.Package("x", "1", "arm64", filename="pool/x.deb")
    with pytest.raises(fetch.FetchError, match="no Filename/SHA256"):
        fetch.fetch_deb("http://mirror.invalid", pkg, tmp_path)


def test_packages_index_is_checked_against_the_release_file(tmp_path: Path) -> None:
    import lzma

    mirror = tmp_path / "mirror"
    data = lzma.compress(PACKAGES.encode())
    path = mirror / "dists" / "bookworm" / "main" / "binary-arm64" / "Packages.xz"
    path.parent.mkdir(parents=True)
    path.write_bytes(data)
    good = {"main/binary-arm64/Packages.xz": debian.FileEntry("main/binary-arm64/Packages.xz", _sha(data), len(data))}
    text = fetch.packages_index(mirror.as_uri(), "bookworm", "arm64", good, tmp_path / "c")
    assert text == PACKAGES
    bad = {"main/binary-arm64/Packages.xz": debian.FileEntry("main/binary-arm64/Packages.xz", "0" * 64, len(data))}
    with pytest.raises(fetch.FetchError, match="SHA256"):
        fetch.packages_index(mirror.as_uri(), "bookworm", "arm64", bad, tmp_path / "d")
    with pytest.raises(fetch.FetchError, match="names no"):
        fetch.packages_index(mirror.as_uri(), "bookworm", "amd64", good, tmp_path / "d")


@pytest.mark.skipif(not fetch.KEYRING.is_file(), reason="no Debian archive keyring here")
def test_an_unsigned_release_file_is_refused(tmp_path: Path) -> None:
    mirror = tmp_path / "mirror"
    (mirror / "dists" / "bookworm").mkdir(parents=True)
    (mirror / "dists" / "bookworm" / "InRelease").write_text(RELEASE)
    with pytest.raises(fetch.FetchError, match="bad signature"):
        fetch.verified_release(mirror.as_uri(), "bookworm", tmp_path / "Release")
    assert not (tmp_path / "Release").exists()


# --- the cache ----------------------------------------------------------------------------------------------------


def test_spec_keys_are_stable_and_depend_on_content_and_layout(monkeypatch: pytest.MonkeyPatch) -> None:
    a = cache.spec_key({"x": [1, 2], "y": "z"})
    assert a == cache.spec_key({"y": "z", "x": [1, 2]})
    assert a != cache.spec_key({"x": [2, 1], "y": "z"})
    monkeypatch.setattr(cache, "LAYOUT", cache.LAYOUT + 1)
    assert a != cache.spec_key({"x": [1, 2], "y": "z"})


def test_an_entry_is_ready_only_with_its_own_stamp(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    entry = cache.Entry(tmp_path, "site", cache.spec_key({"pins": {"numpy": "2"}}))
    assert not entry.ready() and entry.stamp() is None
    folder = entry.start()
    (folder / "lib").mkdir()
    assert not entry.ready()  # built half-way: no stamp yet
    entry.finish({"wheels": ["numpy"]})
    stamp = entry.stamp()
    assert stamp is not None and stamp["wheels"] == ["numpy"] and stamp["kind"] == "site"
    other = cache.Entry(tmp_path, "site", cache.spec_key({"pins": {"numpy": "3"}}))
    assert not other.ready()
    entry.stamp_path.write_text("{not json")
    assert not entry.ready()
    entry.finish({})
    monkeypatch.setattr(cache, "LAYOUT", cache.LAYOUT + 1)  # an older layout's stamp does not count
    assert not entry.ready()


def test_start_clears_what_a_dead_build_left(tmp_path: Path) -> None:
    entry = cache.Entry(tmp_path, "system", "k" * 64)
    entry.path.mkdir(parents=True)
    (entry.path / "leftover").write_text("x")
    assert list(entry.start().iterdir()) == []


def test_prune_keeps_the_newest_folders_of_a_kind(tmp_path: Path) -> None:
    entries = [cache.Entry(tmp_path, "site", str(i) * 64) for i in range(4)]
    for age, entry in enumerate(entries):
        entry.start()
        entry.finish({})
        data = json.loads(entry.stamp_path.read_text())
        data["built"] = 1000.0 + age
        entry.stamp_path.write_text(json.dumps(data))
    (tmp_path / "system-0").mkdir()
    gone = entries[0].prune(keep=2)  # the oldest is the one in use: it stays, with the newest other one
    assert sorted(p.name for p in gone) == sorted([entries[1].path.name, entries[2].path.name])
    assert entries[0].path.is_dir() and entries[3].path.is_dir() and (tmp_path / "system-0").is_dir()


def test_the_default_cache_folder(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("WMR_RT_ARM64_CACHE", str(tmp_path / "x"))
    assert cache.default_root() == tmp_path / "x"
    monkeypatch.delenv("WMR_RT_ARM64_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert cache.default_root() == tmp_path / "wmr-rt" / "aarch64"


# --- a second run: no network -------------------------------------------------------------------------------------


def _checkout(tmp_path: Path) -> Path:
    root = tmp_path / "checkout"
    root.mkdir()
    (root / "pyproject.toml").write_text(
        '[project]\nname = "demo-proj"\nversion = "1.2"\ndependencies = ["pyserial>=3.5,<4"]\n'
        '[project.scripts]\ndemo-proj = "demo_proj.cli:main"\n'
        '[project.entry-points."demo.commands"]\nrun = "demo_proj.run:register"\n'
    )
    return root


def _built_cache(tmp_path: Path, checkout: Path) -> Path:
    """A cache whose stamps match this checkout, as a first run leaves it (files stand in for the binaries)."""
    root = tmp_path / "cache"
    system = cache.Entry(root, "system", cache.spec_key(route.system_spec()))
    system.start()
    route.write_wrappers(system.path)
    system.finish({"python_version": "3.11.2", "glibc": [2, 36], "qemu_version": "7.2"})
    dists = project.find_distributions(checkout)
    target = project.target_environment("3.11.2")
    reqs, _ = project.requirements(dists, target)
    pins = project.host_pins(reqs, target)
    options = wheels.target_options("3.11.2", (2, 36))
    site = cache.Entry(
        root, "site", cache.spec_key({"kind": "site", "requirements": reqs, "pins": pins, "options": options})
    )
    (site.start() / "lib").mkdir()
    site.finish({})
    return root


def _no_network(monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(*args: Any, **kwargs: Any) -> Any:
        raise AssertionError(f"network or pip used: {args}")

    monkeypatch.setattr(fetch, "_get", refuse)
    monkeypatch.setattr(wheels, "_pip", refuse)
    monkeypatch.setattr(route, "build_system", refuse)
    monkeypatch.setattr(route, "build_site", refuse)


def test_a_cached_run_uses_no_network_and_writes_the_checkouts_metadata(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    checkout = _checkout(tmp_path)
    root = _built_cache(tmp_path, checkout)
    _no_network(monkeypatch)
    logs: list[str] = []
    runtime = route.prepare(root, logs.append, checkout=checkout)
    assert runtime.checkout == checkout.resolve()
    meta = runtime.meta / "demo_proj-1.2.dist-info"
    assert "[demo.commands]\nrun = demo_proj.run:register\n" in (meta / "entry_points.txt").read_text()
    assert "Name: demo-proj\nVersion: 1.2\nRequires-Dist: pyserial>=3.5,<4\n" in (meta / "METADATA").read_text()
    # The same again (offline too) finds every folder ready; a changed pyproject gets new metadata, no network.
    assert route.prepare(root, logs.append, offline=True, checkout=checkout).meta == runtime.meta
    text = (checkout / "pyproject.toml").read_text().replace("register", "register2")
    (checkout / "pyproject.toml").write_text(text)
    again = route.prepare(root, logs.append, offline=True, checkout=checkout)
    assert again.meta != runtime.meta
    assert "register2" in (again.meta / "demo_proj-1.2.dist-info" / "entry_points.txt").read_text()
    assert logs == []


def test_offline_refuses_to_build(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    checkout = _checkout(tmp_path)
    _no_network(monkeypatch)
    with pytest.raises(route.SetupError, match=r"--offline: .*system-"):
        route.prepare(tmp_path / "empty", print, offline=True, checkout=checkout)
    root = _built_cache(tmp_path, checkout)
    (checkout / "pyproject.toml").write_text((checkout / "pyproject.toml").read_text().replace("<4", "<5"))
    with pytest.raises(route.SetupError, match=r"--offline: .*site-.*for these pins"):
        route.prepare(root, print, offline=True, checkout=checkout)


# --- the runtime: wrappers, environment, command --------------------------------------------------------------------


def test_wrappers_run_the_sysroot_python_under_qemu_as_their_own_argv0(tmp_path: Path) -> None:
    route.write_wrappers(tmp_path)
    bin_dir = tmp_path / "sysroot" / "usr" / "local" / "bin"
    text = (bin_dir / "python").read_text()
    qemu = tmp_path / "qemu" / "usr" / "bin" / "qemu-aarch64-static"
    assert f"exec {qemu} -L {tmp_path / 'sysroot'} -0 {bin_dir / 'python'} " in text
    assert text.rstrip().endswith(f'{tmp_path / "sysroot" / "usr" / "bin" / "python3.11"} "$@"')
    assert os.readlink(bin_dir / "python3") == "python" and os.readlink(bin_dir / "python3.11") == "python"
    gcc = (bin_dir / "gcc").read_text()
    assert f"--sysroot={tmp_path / 'cross'}" in gcc and "aarch64-linux-gnu-gcc" in gcc
    assert os.access(bin_dir / "gcc", os.X_OK) and os.readlink(bin_dir / "cc") == "gcc"
    # The interpreter's own site folders exist in the sysroot, so qemu never falls back to the host's.
    assert (tmp_path / "sysroot" / "usr" / "lib" / "python3" / "dist-packages").is_dir()


def _runtime(tmp_path: Path) -> route.Runtime:
    system = route.System(tmp_path / "system", {"python_version": "3.11.2", "glibc": [2, 36], "qemu_version": "7.2"})
    return route.Runtime(system, tmp_path / "site", tmp_path / "meta", tmp_path / "checkout")


def test_the_commands_environment(tmp_path: Path) -> None:
    rt = _runtime(tmp_path)
    venv_bin = str(Path(sys.prefix) / "bin")
    base = {
        "PATH": f"/venv/bin:{venv_bin}:/usr/bin:/bin",
        "VIRTUAL_ENV": "/venv",
        "PYTHONHOME": "/x",
        "PYTHONPATH": "/host/only",
        "HOME": "/root",
    }
    env = rt.env(base)
    assert env["PATH"] == f"{rt.system.bin}:/usr/bin:/bin"
    assert env["PYTHONPATH"] == f"{tmp_path / 'meta'}:{tmp_path / 'site'}:{tmp_path / 'checkout'}"
    assert "VIRTUAL_ENV" not in env and "PYTHONHOME" not in env
    assert env["PYTHONNOUSERSITE"] == "1" and env["HOME"] == "/root"
    assert env[route.MARK_ENV].startswith("qemu-user 7.2")


@pytest.mark.parametrize(
    ("command", "replaced"),
    [
        (["python", "-m", "pytest"], True),
        (["python3", "-c", "pass"], True),
        (["python3.11"], True),
        ([".venv/bin/python", "-m", "x"], True),
        (["/usr/bin/python3.12"], True),
        (["pythonista"], False),
        (["make", "python"], False),
        (["sh", "-c", "python -V"], False),
    ],
)
def test_a_leading_python_means_the_aarch64_one(tmp_path: Path, command: list[str], replaced: bool) -> None:
    rt = _runtime(tmp_path)
    out = rt.argv(command)
    assert (out[0] == str(rt.system.python)) is replaced
    assert out[1:] == command[1:]


def test_elf_machine(tmp_path: Path) -> None:
    elf = tmp_path / "x.so"
    elf.write_bytes(b"\x7fELF" + bytes(14) + (183).to_bytes(2, "little") + bytes(40))
    assert route.elf_machine(elf) == route.EM_AARCH64
    elf.write_bytes(b"#!/bin/sh\n" + bytes(20))
    with pytest.raises(ValueError, match="not an ELF"):
        route.elf_machine(elf)


def test_upstream_versions() -> None:
    assert route._upstream("3.11.2-6+deb12u8") == "3.11.2"
    assert route._upstream("1:7.2+dfsg-7+deb12u18+b3") == "7.2"
    assert route._upstream("2.36-9+deb12u14") == "2.36"


def test_system_spec_names_every_root_and_skip() -> None:
    spec = route.system_spec()
    assert spec["sysroot"] == sorted(route.SYSROOT_ROOTS) and "python3.11" in spec["sysroot"]
    assert spec["skip"] == sorted(route.SKIP)


# --- wheels -------------------------------------------------------------------------------------------------------


def test_platform_tags_cover_the_targets_glibc_down_to_manylinux2014() -> None:
    tags = wheels.platform_tags((2, 36))
    assert tags[0] == "manylinux_2_36_aarch64" and tags[-2] == "manylinux_2_17_aarch64"
    assert tags[-1] == "manylinux2014_aarch64" and len(tags) == 21
    with pytest.raises(ValueError, match="no manylinux"):
        wheels.platform_tags((2, 16))


def test_target_options() -> None:
    opts = wheels.target_options("3.11.2", (2, 17))
    assert opts[:8] == [
        "--only-binary=:all:",
        "--python-version",
        "3.11",
        "--implementation",
        "cp",
        "--abi",
        "cp311",
        "--platform",
    ]
    assert opts[8:] == ["manylinux_2_17_aarch64", "--platform", "manylinux2014_aarch64"]


def test_the_pip_report_becomes_hash_pinned_requirements() -> None:
    report = {
        "version": "1",
        "install": [
            {
                "metadata": {"name": "numpy", "version": "2.4.6"},
                "download_info": {
                    "url": "https://files.example/packages/numpy-2.4.6-cp311-cp311-manylinux_2_28_aarch64.whl",
                    "archive_info": {"hashes": {"sha256": "ab" * 32}},
                },
            },
            {
                "metadata": {"name": "Cycler", "version": "0.12.1"},
                "download_info": {
                    "url": "file:///opt/pypi/files/cycler-0.12.1-py3-none-any.whl#sha256=cd",
                    "archive_info": {"hashes": {"sha256": "cd" * 32}},
                },
            },
        ],
    }
    got = wheels.parse_report(report)
    assert [w.filename for w in got] == [
        "cycler-0.12.1-py3-none-any.whl",
        "numpy-2.4.6-cp311-cp311-manylinux_2_28_aarch64.whl",
    ]
    assert got[1].requirement() == f"numpy==2.4.6 --hash=sha256:{'ab' * 32}"
    del report["install"][0]["download_info"]["archive_info"]  # type: ignore[index]
    with pytest.raises(wheels.WheelError, match="no SHA-256"):
        wheels.parse_report(report)


def test_an_sdist_in_the_report_is_refused() -> None:
    item = {
        "metadata": {"name": "x", "version": "1"},
        "download_info": {"url": "https://e/x-1.tar.gz", "archive_info": {"hashes": {"sha256": "0" * 64}}},
    }
    with pytest.raises(wheels.WheelError, match="not a wheel"):
        wheels.parse_report({"install": [item]})


def test_constraints_text() -> None:
    assert wheels.constraints_text({"numpy": "2.4.6", "can": "1"}) == "can==1\nnumpy==2.4.6\n"


def test_download_uses_the_wheels_already_there(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    whl = tmp_path / "x-1-py3-none-any.whl"
    whl.write_bytes(b"wheel")
    monkeypatch.setattr(wheels, "_pip", lambda *a, **k: (_ for _ in ()).throw(AssertionError("pip ran")))
    w = wheels.Wheel("x", "1", whl.name, _sha(b"wheel"))
    assert wheels.download([w], tmp_path, []) == [whl]


# --- the checkout's metadata and requirements ---------------------------------------------------------------------


def test_distributions_of_a_checkout_with_a_sub_project(tmp_path: Path) -> None:
    root = _checkout(tmp_path)
    (root / "harness").mkdir()
    (root / "harness" / "pyproject.toml").write_text(
        '[project]\nname = "demo-proj-harness"\nversion = "0.1"\ndependencies = ["demo-proj", "matplotlib>=3.8"]\n'
        '[project.optional-dependencies]\ndev = ["pytest>=8", "ruff>=0.6"]\n'
        '[project.entry-points."demo.commands"]\nsim = "h.sim:register"\n'
    )
    (root / ".venv").mkdir()
    (root / ".venv" / "pyproject.toml").write_text("not toml at all [")
    (root / "env").mkdir()
    (root / "env" / "pyvenv.cfg").write_text("")
    (root / "env" / "pyproject.toml").write_text("not toml at all [")
    dists = project.find_distributions(root)
    assert [d.name for d in dists] == ["demo-proj", "demo-proj-harness"]
    harness = project.dist_info_files(dists[1])
    assert harness["entry_points.txt"] == "[demo.commands]\nsim = h.sim:register\n"
    assert 'Provides-Extra: dev\nRequires-Dist: pytest>=8; extra == "dev"\n' in harness["METADATA"]
    reqs, left_out = project.requirements(dists, project.target_environment("3.11.2"))
    assert reqs == ["matplotlib>=3.8", "pyserial<4,>=3.5", "pytest>=8"]
    assert set(left_out) == {"demo-proj", "ruff"}


def test_requirements_merge_specifiers_and_evaluate_markers_for_the_target(tmp_path: Path) -> None:
    (tmp_path / "pyproject.toml").write_text(
        '[project]\nname = "p"\nversion = "1"\n'
        'dependencies = ["numpy>=1.26", "NumPy<3", "tomli; python_version < \'3.11\'",'
        " \"aarch-only; platform_machine == 'aarch64'\"]\n"
        '[project.optional-dependencies]\nx = ["numpy[extra1]!=2.0"]\n'
    )
    reqs, left_out = project.requirements(project.find_distributions(tmp_path), project.target_environment("3.11.2"))
    assert reqs == ["aarch-only", "numpy[extra1]!=2.0,<3,>=1.26"]
    assert "tomli" in left_out


def test_a_pyproject_without_a_static_version_or_project_is_an_error(tmp_path: Path) -> None:
    (tmp_path / "pyproject.toml").write_text('[project]\nname = "p"\ndynamic = ["version"]\n')
    with pytest.raises(ValueError, match="static version"):
        project.find_distributions(tmp_path)
    (tmp_path / "pyproject.toml").write_text("[tool.x]\n")
    with pytest.raises(ValueError, match="no \\[project\\]"):
        project.find_distributions(tmp_path)
    with pytest.raises(ValueError, match="no pyproject"):
        project.find_distributions(tmp_path / "nothing")


def test_host_pins_follow_requirements_with_target_markers_and_extras() -> None:
    installed = {"a": "1.0", "b": "2.0", "c": "3.0", "d": "4.0", "win": "5.0", "x86": "6.0"}
    requires = {
        "a": ["b>=1", "win; sys_platform == 'win32'", "x86; platform_machine == 'x86_64'", "c; extra == 'fast'"],
        "b": ["a", "missing-here"],
        "c": ["d"],
    }
    target = project.target_environment("3.11.2")
    pins = project.host_pins(["a"], target, installed.get, lambda n: requires.get(n, []))
    assert pins == {"a": "1.0", "b": "2.0"}
    pins = project.host_pins(["a[fast]"], target, installed.get, lambda n: requires.get(n, []))
    assert pins == {"a": "1.0", "b": "2.0", "c": "3.0", "d": "4.0"}


def test_the_running_environments_pins_include_numpy() -> None:
    import numpy

    pins = project.host_pins(["numpy"], project.target_environment("3.11.2"))
    assert pins["numpy"] == numpy.__version__


def test_an_egg_info_with_other_entry_points_is_reported(tmp_path: Path) -> None:
    root = _checkout(tmp_path)
    dists = project.find_distributions(root)
    assert route.stale_egg_info(root, dists) == []
    egg = root / "demo_proj.egg-info"
    egg.mkdir()
    (egg / "entry_points.txt").write_text(project.entry_points_text(dists[0].entry_points))
    assert route.stale_egg_info(root, dists) == []
    (egg / "entry_points.txt").write_text("[demo.commands]\nold = x:y\n")
    assert route.stale_egg_info(root, dists) == ["demo_proj.egg-info"]


# --- the test selection (ci/arm64/selection.py) ----------------------------------------------------------------


class _Item:
    """What the selection reads of a pytest item."""

    def __init__(
        self, nodeid: str, function: Any = None, markers: tuple[str, ...] = (), fixtures: tuple[str, ...] = ()
    ):
        self.nodeid = nodeid
        self.path = Path(nodeid.split("::", maxsplit=1)[0])
        self.function = function
        self.fixturenames = fixtures
        self._markers = markers

    def get_closest_marker(self, name: str) -> object | None:
        return name if name in self._markers else None


# The sample test functions live in a namespace of their own (compiled from this text), not in this module: the
# selection follows a test's module-level names, and would otherwise find RealtimeEmulator in these very tests.
_SAMPLE_SOURCE = """
def plain():
    assert sum([1, 2]) == 3

def takes_limits_inside():
    from tests.rt_limits import limits
    limits("tracking")

def helper_takes_limits():
    takes_limits_inside()

def through_a_helper():
    helper_takes_limits()

def with_a_nested_function():
    def later():
        helper_takes_limits()
    del later

def starts_the_realtime_emulator():
    from hil.emulator import RealtimeEmulator
    del RealtimeEmulator

SCRIPT = "from hil.emulator import RealtimeEmulator\\nrt = RealtimeEmulator(emu, port.pump)\\n"
LOCKSTEP_SCRIPT = "from hil.hil_run import run_lockstep\\nrun_lockstep(sc, duration=8.0)\\n"

def runs_a_script():
    assert SCRIPT

def runs_a_lockstep_script():
    assert LOCKSTEP_SCRIPT

def stubs_the_realtime_run():
    stubs = (("hil.cli.demo", "run_realtime"),)  # a name in a string is not a call
    assert stubs

def limits(rtprio=0):  # a helper of the test module's own, as tests/test_doctor.py has
    return rtprio

def uses_its_own_limits():
    assert limits(1) == 1
"""


def _samples() -> dict[str, Any]:
    namespace: dict[str, Any] = {"__name__": "arm64_selection_samples"}
    exec(compile(_SAMPLE_SOURCE, "<selection samples>", "exec"), namespace)
    return namespace


SAMPLES = _samples()


@pytest.mark.parametrize(
    ("name", "paced"),
    [
        ("plain", False),
        ("takes_limits_inside", True),
        ("through_a_helper", True),
        ("with_a_nested_function", True),
        ("starts_the_realtime_emulator", True),
        ("runs_a_script", True),
        ("runs_a_lockstep_script", False),
        ("stubs_the_realtime_run", False),
        ("uses_its_own_limits", False),
    ],
)
def test_real_time_is_found_through_imports_helpers_nested_functions_and_scripts(name: str, paced: bool) -> None:
    from ci.arm64.selection import paced_by_the_wall_clock

    assert paced_by_the_wall_clock(SAMPLES[name]) is paced


def test_the_scan_follows_helpers_only_so_deep() -> None:
    from ci.arm64.selection import paced_by_the_wall_clock

    # through_a_helper -> helper_takes_limits -> takes_limits_inside: two calls deep.
    assert not paced_by_the_wall_clock(SAMPLES["through_a_helper"], depth=1)
    assert paced_by_the_wall_clock(SAMPLES["through_a_helper"], depth=2)


def test_split_puts_each_item_in_the_first_group_that_applies() -> None:
    from ci.arm64.selection import GROUPS, split

    items = [
        _Item("tests/test_socketcan.py::t", SAMPLES["takes_limits_inside"], markers=("socketcan",)),
        _Item("tests/test_canvm.py::t", SAMPLES["plain"]),
        _Item("tests/test_install.py::t", SAMPLES["plain"]),
        _Item("tests/test_paper.py::t", SAMPLES["plain"], fixtures=("paper_runs",)),
        _Item("tests/test_x.py::slow", SAMPLES["plain"], markers=("slow",)),
        _Item("tests/test_faults.py::t", SAMPLES["plain"], fixtures=("campaign", "tmp_path")),
        _Item("tests/test_faults.py::no_campaign", SAMPLES["plain"], fixtures=("tmp_path",)),
        _Item("tests/test_hil.py::rt", SAMPLES["through_a_helper"]),
        _Item("tests/test_campaign.py::dask", SAMPLES["plain"], fixtures=("dask_client",)),
        _Item("tests/test_hil.py::lockstep", SAMPLES["plain"]),
        _Item("tests/test_arm64.py::t", None),
    ]
    keep, dropped = split(items)
    assert [i.nodeid for i in keep] == [
        "tests/test_faults.py::no_campaign",
        "tests/test_hil.py::lockstep",
        "tests/test_arm64.py::t",
    ]
    assert list(dropped) == [g.name for g in GROUPS]
    assert [len(dropped[g.name]) for g in GROUPS] == [1, 2, 3, 2]


def test_the_heavy_list_comes_from_call_times_and_the_module_fixtures_a_heavy_set_up_built() -> None:
    from ci.arm64.selection import heavy_from_measure

    measured = {
        "tests": {
            "tests/test_a.py::long_call": {"setup": 0.1, "call": 3.0, "teardown": 0.0, "built": []},
            "tests/test_a.py::quick": {"setup": 0.0, "call": 0.3, "teardown": 0.0, "built": []},
            "tests/test_b.py::first_user": {"setup": 9.0, "call": 0.2, "teardown": 0.0, "built": ["run"]},
            "tests/test_b.py::second_user": {"setup": 0.0, "call": 0.2, "teardown": 0.0, "built": []},
            "tests/test_c.py::own_setup": {"setup": 2.0, "call": 1.0, "teardown": 0.0, "built": []},
            "tests/test_c.py::cheap_module_fixture": {"setup": 1.0, "call": 0.1, "teardown": 0.0, "built": ["x"]},
        }
    }
    listed = heavy_from_measure(measured, threshold=2.5)
    assert listed["tests"] == {"tests/test_a.py::long_call": 3.1, "tests/test_c.py::own_setup": 3.0}
    assert listed["fixtures"] == {"test_b.py": {"run": 9.0}}  # both users of the module fixture go with it
    assert listed["threshold_s"] == 2.5


def test_a_listed_heavy_test_or_fixture_is_slow(monkeypatch: pytest.MonkeyPatch) -> None:
    from ci.arm64 import selection

    monkeypatch.setattr(
        selection, "_HEAVY", [selection.Heavy({"tests/test_a.py::long_call": 3.1}, {"test_b.py": {"run": 9.0}})]
    )
    items = [
        _Item("tests/test_a.py::long_call", SAMPLES["plain"]),
        _Item("tests/test_a.py::quick", SAMPLES["plain"]),
        _Item("tests/test_b.py::second_user", SAMPLES["plain"], fixtures=("run", "tmp_path")),
        _Item("tests/test_c.py::run_named_elsewhere", SAMPLES["plain"], fixtures=("run",)),
    ]
    keep, dropped = selection.split(items)
    assert [i.nodeid for i in keep] == ["tests/test_a.py::quick", "tests/test_c.py::run_named_elsewhere"]
    assert [i.nodeid for i in dropped["slow"]] == ["tests/test_a.py::long_call", "tests/test_b.py::second_user"]


def test_every_name_in_the_heavy_list_is_a_test_or_fixture_of_its_file() -> None:
    from ci.arm64.selection import HEAVY_FILE, read_heavy

    found = read_heavy()
    assert found.tests, f"{HEAVY_FILE} lists no test"
    root = Path(__file__).resolve().parent.parent
    for nodeid in found.tests:
        path, _, name = nodeid.partition("::")
        source = (root / path).read_text()
        assert f"def {name.split('[')[0]}(" in source, f"{HEAVY_FILE}: {nodeid} is not a test of {path}"
    for file, fixtures in found.fixtures.items():
        source = (root / "tests" / file).read_text() + (root / "tests" / "conftest.py").read_text()
        for name in fixtures:
            assert f"def {name}(" in source, f"{HEAVY_FILE}: fixture {name} is not defined in tests/{file}"


def test_a_malformed_heavy_list_is_an_error_naming_the_file(tmp_path: Path) -> None:
    from ci.arm64.selection import Heavy, read_heavy

    assert read_heavy(tmp_path / "none.json") == Heavy({}, {})
    bad = tmp_path / "heavy.json"
    bad.write_text('{"tests": []}')
    with pytest.raises(pytest.UsageError, match=r"heavy\.json: expected"):
        read_heavy(bad)
    bad.write_text("{")
    with pytest.raises(pytest.UsageError, match="not a heavy-test list"):
        read_heavy(bad)


def test_the_hypothesis_profile_is_registered_and_made_the_default(monkeypatch: pytest.MonkeyPatch) -> None:
    from hypothesis import settings

    from ci.arm64 import selection

    monkeypatch.delenv("HYPOTHESIS_PROFILE", raising=False)
    selection._hypothesis_profile()
    assert os.environ["HYPOTHESIS_PROFILE"] == selection.PROFILE
    profile = settings.get_profile(selection.PROFILE)
    assert profile.max_examples == selection.PROFILE_EXAMPLES and profile.deadline is None
    monkeypatch.setenv("HYPOTHESIS_PROFILE", "ci")
    selection._hypothesis_profile()
    assert os.environ["HYPOTHESIS_PROFILE"] == "ci"  # a profile named by the caller stays


# --- same output on both (ci/arm64/same.py) --------------------------------------------------------------------


def test_outputs_compare_less_the_ignored_lines() -> None:
    from ci.arm64.same import differences, kept

    host = "final status 0\nwall time [s] 0.276\nticks 5001\n"
    guest = "final status 0\nwall time [s] 2.954\nticks 5001\n"
    assert differences(host, guest, [r"^wall time"]) == []
    assert kept(guest.splitlines(), [r"^wall time"]) == ["final status 0", "ticks 5001"]
    diff = differences(host, guest.replace("5001", "5000"), [r"^wall time"])
    assert "-ticks 5001" in diff and "+ticks 5000" in diff
    assert differences(host, guest, []) != []


# --- console scripts beside the interpreter -----------------------------------------------------------------------


def test_console_scripts_are_written_as_pip_writes_them(tmp_path: Path) -> None:
    dist = project.find_distributions(_checkout(tmp_path))[0]
    scripts = project.console_scripts([dist], Path("/sysroot/usr/local/bin/python"))
    text = scripts["demo-proj"]
    assert text.startswith("#!/sysroot/usr/local/bin/python\n")
    assert "from demo_proj.cli import main\n" in text and text.endswith("    sys.exit(main())\n")
    nested = project.console_script("pkg.mod:obj.run", Path("/py"))
    assert "from pkg.mod import obj\n" in nested and "sys.exit(obj.run())" in nested
    with pytest.raises(ValueError, match="module:attribute"):
        project.console_script("no_colon", Path("/py"))


def test_install_scripts_writes_changes_only_and_removes_what_the_pyprojects_dropped(tmp_path: Path) -> None:
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "python").write_text("the wrapper")
    assert route.install_scripts(bin_dir, {"a": "#!/py\nA\n", "b": "#!/py\nB\n"}) == ["a", "b"]
    assert os.access(bin_dir / "a", os.X_OK) and (bin_dir / "b").read_text() == "#!/py\nB\n"
    assert route.install_scripts(bin_dir, {"a": "#!/py\nA\n", "b": "#!/py\nB\n"}) == []
    assert route.install_scripts(bin_dir, {"a": "#!/py\nA2\n"}) == ["a"]
    assert not (bin_dir / "b").exists() and (bin_dir / "python").read_text() == "the wrapper"
    assert sorted(p.name for p in bin_dir.iterdir()) == [route.SCRIPTS_MANIFEST, "a", "python"]
    with pytest.raises(route.SetupError, match="would replace"):
        route.install_scripts(bin_dir, {"python": "#!/py\n"})


# --- shards -------------------------------------------------------------------------------------------------------


def test_shard_specs() -> None:
    from ci.arm64.selection import parse_shard

    assert parse_shard("2/3") == (2, 3)
    for bad in ("0/2", "3/2", "2", "a/b", "1/"):
        with pytest.raises(ValueError, match="K/N"):
            parse_shard(bad)


def test_files_are_balanced_longest_first_by_recorded_seconds_else_by_test_counts() -> None:
    from ci.arm64.selection import assign, file_of, weights

    assert file_of("tests/test_x.py::test_a[1-2]") == "tests/test_x.py"
    counts = {"a.py": 10, "b.py": 40, "c.py": 5, "new.py": 8}
    recorded = {"a.py": 100.0, "b.py": 20.0, "c.py": 30.0, "gone.py": 9.0}
    costs = weights(counts, recorded)
    assert costs["a.py"] == 100.0 and costs["b.py"] == 20.0
    assert costs["new.py"] == pytest.approx(8 * 150.0 / 55)  # the mean seconds per test of the recorded files
    assert "gone.py" not in costs
    assert weights({"x.py": 3}, {}) == {"x.py": 3.0}
    shards = assign(costs, 2)
    assert shards == [["a.py"], ["c.py", "new.py", "b.py"]]
    assert sorted(f for s in assign(costs, 3) for f in s) == sorted(costs)
    assert assign(costs, 2) == shards  # deterministic
    assert assign({"x.py": 1.0}, 3) == [["x.py"], [], []]


def test_durations_are_merged_into_the_record(tmp_path: Path) -> None:
    from ci.arm64.selection import merge_durations, read_durations

    path = tmp_path / "d" / "durations.json"
    assert read_durations(path) == {}
    merge_durations(path, {"a.py": 1.234, "b.py": 2.0})
    merge_durations(path, {"b.py": 3.0})
    assert read_durations(path) == {"a.py": 1.23, "b.py": 3.0}
    path.write_text("[1, 2]")
    assert read_durations(path) == {}


def test_pytest_closing_lines_are_read_and_added_up() -> None:
    one = route.pytest_counts("....\n=== 1 failed, 390 passed, 57 deselected, 2 warnings in 300.5s (0:05:00) ===\n")
    two = route.pytest_counts("...\n394 passed, 57 deselected in 280.1s\n")
    assert one == {"failed": 1, "passed": 390, "deselected": 57, "warnings": 2}
    assert route.pytest_counts("======= 2 errors in 1.0s =======") == {"errors": 2}
    assert route.pytest_counts("collected 3 items\nno summary here\n") is None
    assert two is not None
    assert route.combine_counts([one, two]) == {"failed": 1, "passed": 784, "deselected": 57, "warnings": 2}


@pytest.mark.parametrize(
    ("argv", "error"),
    [
        ([], "no command given"),
        (["--shards", "2", "--", "python", "-m", "pytest"], "needs -p ci.arm64.selection"),
        (["--shards", "0", "--", "python"], "1 or more"),
        (["--shards", "2", "--same-as-host", "--", "python", "-p", "ci.arm64.selection"], "do not go together"),
    ],
)
def test_command_line_errors_come_before_any_set_up(
    argv: list[str], error: str, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from ci.arm64 import __main__ as cli

    monkeypatch.setattr(cli, "prepare", lambda *a, **k: (_ for _ in ()).throw(AssertionError("set up")))
    with pytest.raises(SystemExit) as exit_info:
        cli.main(argv)
    assert exit_info.value.code == 2 and error in capsys.readouterr().err


def test_a_failed_set_up_is_exit_status_123(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from ci.arm64 import __main__ as cli

    def fail(*args: Any, **kwargs: Any) -> Any:
        raise route.SetupError("no mirror")

    monkeypatch.setattr(cli, "prepare", fail)
    import signal

    monkeypatch.setattr(signal, "signal", lambda *a: None)  # main's SIGTERM handler: not in this process
    assert cli.main(["--", "python", "-V"]) == cli.SETUP_FAILED == 123
    assert "FAILED to set up the aarch64 route: no mirror" in capsys.readouterr().err
