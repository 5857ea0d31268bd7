"""Set up the aarch64 route (once, cached) and run a command under it.

Three keyed cache folders (``ci.arm64.cache``):

``system-KEY``
    ``qemu/``: ``qemu-aarch64-static`` from Debian's amd64 ``qemu-user-static``; ``sysroot/``: Debian bookworm's
    arm64 ``python3.11`` and what it depends on, plus ``libstdc++6``; ``cross/``: Debian's amd64
    ``gcc-aarch64-linux-gnu`` cross compiler with ``libc6-dev-arm64-cross`` (for the allocation counter, an
    LD_PRELOAD library the aarch64 interpreter must load); ``sysroot/usr/local/bin/``: the wrappers ``python``,
    ``python3``, ``python3.11`` (the aarch64 interpreter under qemu-user) and ``gcc``, ``cc`` (the cross compiler).
    Packages come from the Debian mirror named by the system's apt sources, chosen by resolving Depends and
    Pre-Depends over the suite's Packages index (``ci.arm64.debian``), each .deb checked against the index's
    SHA-256 and the index against the gpgv-verified InRelease; then unpacked with ``dpkg-deb -x``, no root, no
    maintainer script. A smoke run checks the interpreter (aarch64, its own prefix) and the compiler (an AArch64
    ELF) before the stamp is written.
``site-KEY``
    The runtime and test dependencies of the checkout's pyprojects as aarch64 manylinux wheels, pinned to the host
    environment's versions (``ci.arm64.wheels``), unpacked with ``pip install --target``.
``meta-KEY``
    The checkout's own distributions' ``*.dist-info`` (entry points from its pyprojects, ``ci.arm64.project``).

A run whose three stamps match uses no network. The command runs on the host with an environment in which
``python``/``python3`` are the aarch64 interpreter and PYTHONPATH is meta, site, checkout; every Python process
it starts with ``sys.executable`` is the aarch64 one too (the wrapper is ``sys.executable``: qemu's ``-0``), and
the checkout's console scripts (``wmr-rt``) lie beside it, as pip would put them, run by it.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from packaging.utils import canonicalize_name

from ci.arm64 import debian, fetch, project, wheels
from ci.arm64.cache import Entry, spec_key
from ci.canvm.common import VmSetupError, locked, spawn_guest, system_mirror, wait_guest

Log = Callable[[str], None]

SUITE = "bookworm"
ARCH = "arm64"
MACHINE = "aarch64"
HOST_ARCH = "amd64"
TRIPLET = "aarch64-linux-gnu"
#: bookworm's python3 is 3.11: the oldest CPython the project supports (requires-python >= 3.11).
PYTHON = "python3.11"
#: What the sysroot is resolved from, with the reason each is a root.
SYSROOT_ROOTS: Mapping[str, str] = {
    PYTHON: "the interpreter (Depends: python3.11-minimal, libpython3.11-stdlib, libc6, libssl3 ...)",
    "libstdc++6": "manylinux wheels (numpy's) link the system's libstdc++, as PEP 599 allows",
}
CROSS_ROOTS: Mapping[str, str] = {
    f"gcc-{TRIPLET}": "an aarch64 C compiler for tools/alloc_counter (the LD_PRELOAD counter)",
    "libc6-dev-arm64-cross": "aarch64 glibc headers and link libraries for it",
}
QEMU_PACKAGE = "qemu-user-static"
QEMU_BINARY = f"usr/bin/qemu-{MACHINE}-static"
#: Dependencies not unpacked anywhere, with the reason.
SKIP: Mapping[str, str] = {
    "dpkg": "only maintainer scripts need it (readline-common's); none runs when a .deb is unpacked",
    "install-info": "the same: an info-page trigger",
}
#: Environment the command must not inherit from the host: they would point the guest at host files.
DROP_ENV = ("VIRTUAL_ENV", "PYTHONHOME", "PYTHONEXECUTABLE", "PYTHONSTARTUP", "PYTHONPLATLIBDIR", "__PYVENV_LAUNCHER__")
MARK_ENV = "WMR_RT_ARM64"
INTERPRETER_NAMES = re.compile(r"python(3(\.\d+)?)?")
SMOKE_TIMEOUT = 300.0


class SetupError(RuntimeError):
    """The route could not be prepared; the message says which step and why."""


def _upstream(version: str) -> str:
    """``1:3.11.2-6+deb12u8`` -> ``3.11.2``."""
    return version.split(":", 1)[-1].rsplit("-", 1)[0].split("+", 1)[0]


def system_spec() -> dict[str, Any]:
    """What the system folder is built from (its key)."""
    return {
        "kind": "system",
        "suite": SUITE,
        "arch": ARCH,
        "host_arch": HOST_ARCH,
        "sysroot": sorted(SYSROOT_ROOTS),
        "cross": sorted(CROSS_ROOTS),
        "qemu": QEMU_PACKAGE,
        "skip": sorted(SKIP),
    }


@dataclass(frozen=True)
class System:
    """A built system folder."""

    path: Path
    record: Mapping[str, Any]

    @property
    def sysroot(self) -> Path:
        return self.path / "sysroot"

    @property
    def bin(self) -> Path:
        return self.sysroot / "usr" / "local" / "bin"

    @property
    def python(self) -> Path:
        return self.bin / "python"

    @property
    def python_version(self) -> str:
        return str(self.record["python_version"])

    @property
    def glibc(self) -> tuple[int, int]:
        major, minor = self.record["glibc"]
        return int(major), int(minor)


def _mirror() -> str:
    try:
        return system_mirror()
    except VmSetupError as exc:
        raise SetupError(str(exc)) from exc


def _host_installed() -> debian.Index | None:
    try:
        text = Path("/var/lib/dpkg/status").read_text()
    except OSError:
        return None
    return debian.Index.build(HOST_ARCH, debian.parse_status(text))


def _extract(deb: Path, into: Path, members: Sequence[str] = ()) -> None:
    """Unpack a .deb's files (all, or only ``members``), no maintainer scripts."""
    into.mkdir(parents=True, exist_ok=True)
    if not members:
        done = subprocess.run(["dpkg-deb", "-x", str(deb), str(into)], capture_output=True, text=True, check=False)
        if done.returncode != 0:
            raise SetupError(f"dpkg-deb -x {deb.name} failed: {done.stderr.strip()}")
        return
    tar = subprocess.Popen(["dpkg-deb", "--fsys-tarfile", str(deb)], stdout=subprocess.PIPE)
    try:
        unpacked = subprocess.run(
            ["tar", "-x", "-C", str(into), *[f"./{m}" for m in members]], stdin=tar.stdout, check=False
        )
    finally:
        if tar.stdout is not None:
            tar.stdout.close()
        tar.wait()
    if unpacked.returncode != 0 or tar.returncode != 0:
        raise SetupError(f"unpacking {', '.join(members)} from {deb.name} failed")


def _write_script(path: Path, lines: Sequence[str]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(
        "#!/bin/sh\n# Written by ci.arm64 (the aarch64 route); rebuilt with its cache folder.\n"
        + "".join(f"{line}\n" for line in lines)
    )
    path.chmod(0o755)


def write_wrappers(system: Path, python_name: str = PYTHON) -> None:
    """The interpreter and compiler wrappers in ``sysroot/usr/local/bin`` (absolute paths: the folder's own)."""
    sysroot = system / "sysroot"
    bin_dir = sysroot / "usr" / "local" / "bin"
    qemu = system / "qemu" / QEMU_BINARY
    python = bin_dir / "python"
    # -0: the guest's argv[0], hence sys.executable, is this wrapper, so that subprocesses started with
    # sys.executable run under qemu too. Its folder is inside the sysroot's /usr: the interpreter's prefix search
    # (upwards from argv[0]'s folder for lib/python3.X/os.py) finds the sysroot's stdlib, never the host's.
    _write_script(
        python,
        [
            f"exec {shlex.quote(str(qemu))} -L {shlex.quote(str(sysroot))} -0 {shlex.quote(str(python))} "
            f'{shlex.quote(str(sysroot / "usr" / "bin" / python_name))} "$@"'
        ],
    )
    for alias in ("python3", python_name):
        link = bin_dir / alias
        link.unlink(missing_ok=True)
        link.symlink_to("python")
    cross = system / "cross"
    libs = cross / "usr" / "lib" / "x86_64-linux-gnu"
    gcc = cross / "usr" / "bin" / f"{TRIPLET}-gcc"
    _write_script(
        bin_dir / "gcc",
        [
            f"LD_LIBRARY_PATH={shlex.quote(str(libs))}${{LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}} "
            f'exec {shlex.quote(str(gcc))} --sysroot={shlex.quote(str(cross))} "$@"'
        ],
    )
    for alias in ("cc", f"{TRIPLET}-gcc"):
        link = bin_dir / alias
        link.unlink(missing_ok=True)
        link.symlink_to("gcc")
    # Site folders the interpreter adds by itself: empty here, so the host's (x86_64) ones are never reached
    # through qemu's fall-back from the sysroot to the host file system.
    (sysroot / "usr" / "lib" / "python3" / "dist-packages").mkdir(parents=True, exist_ok=True)
    (sysroot / "usr" / "local" / "lib" / python_name / "dist-packages").mkdir(parents=True, exist_ok=True)


_SMOKE = """
import json, os, platform, sys, sysconfig
print(json.dumps({"machine": platform.machine(), "uname": os.uname().machine, "version": platform.python_version(),
                  "prefix": sys.prefix, "executable": sys.executable, "libc": platform.libc_ver(),
                  "path": sys.path, "soabi": sysconfig.get_config_var("SOABI")}))
"""


def _clean_env(extra: Mapping[str, str] | None = None) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in DROP_ENV and k != "PYTHONPATH"}
    env["PYTHONNOUSERSITE"] = "1"
    env.update(extra or {})
    return env


def smoke(system: System) -> dict[str, Any]:
    """Run the interpreter and the compiler once; raise SetupError unless both are aarch64 and self-contained."""
    done = subprocess.run(
        [str(system.python), "-c", _SMOKE],
        capture_output=True,
        text=True,
        env=_clean_env(),
        timeout=SMOKE_TIMEOUT,
        check=False,
    )
    if done.returncode != 0:
        raise SetupError(f"the aarch64 interpreter failed ({done.returncode}): {done.stderr.strip()[-800:]}")
    info: dict[str, Any] = json.loads(done.stdout.strip().splitlines()[-1])
    if info["machine"] != MACHINE or info["uname"] != MACHINE:
        raise SetupError(f"the interpreter reports {info['machine']}/{info['uname']}, not {MACHINE}")
    if info["prefix"] != str(system.sysroot / "usr"):
        raise SetupError(f"the interpreter's prefix is {info['prefix']}, not the sysroot's /usr: {info['path']}")
    if info["executable"] != str(system.python):
        raise SetupError(f"sys.executable is {info['executable']}, not the wrapper {system.python}")
    src = system.path / "smoke.c"
    lib = system.path / "smoke.so"
    src.write_text("int smoke(int x) { return x + 1; }\n")
    cc = subprocess.run(
        [str(system.bin / "gcc"), "-O2", "-shared", "-fPIC", "-o", str(lib), str(src)],
        capture_output=True,
        text=True,
        check=False,
        timeout=SMOKE_TIMEOUT,
    )
    if cc.returncode != 0:
        raise SetupError(f"the aarch64 cross compiler failed: {cc.stderr.strip()[-800:]}")
    if elf_machine(lib) != EM_AARCH64:
        raise SetupError(f"the cross compiler made an ELF for machine {elf_machine(lib)}, not AArch64 ({EM_AARCH64})")
    src.unlink()
    lib.unlink()
    return info


EM_AARCH64 = 183


def elf_machine(path: Path) -> int:
    """The ``e_machine`` field of an ELF file (little-endian)."""
    head = path.read_bytes()[:20]
    if head[:4] != b"\x7fELF":
        raise ValueError(f"{path} is not an ELF file")
    return int.from_bytes(head[18:20], "little")


def build_system(entry: Entry, log: Log) -> System:
    """Fetch, check and unpack the Debian packages into ``entry``'s folder; smoke-test; stamp."""
    if os.uname().machine != "x86_64":
        raise SetupError(f"the route emulates aarch64 on an x86_64 host (this host is {os.uname().machine})")
    for tool in ("dpkg-deb", "tar"):
        if shutil.which(tool) is None:
            raise SetupError(f"{tool} is not installed: cannot unpack the Debian packages")
    root = entry.path
    downloads = entry.root / "downloads"
    log(f"building {root.name} (one time; cached): Debian {SUITE} {ARCH} sysroot, qemu-user, cross compiler")
    started = time.monotonic()
    mirror = _mirror()
    try:
        release = fetch.verified_release(mirror, SUITE, downloads / f"{SUITE}_Release")
        arm = debian.Index.build(
            ARCH, debian.parse_packages(fetch.packages_index(mirror, SUITE, ARCH, release, downloads))
        )
        amd = debian.Index.build(
            HOST_ARCH, debian.parse_packages(fetch.packages_index(mirror, SUITE, HOST_ARCH, release, downloads))
        )
    except fetch.FetchError as exc:
        raise SetupError(str(exc)) from exc
    log(f"{SUITE} InRelease verified, Packages indices checked ({time.monotonic() - started:.1f} s)")
    installed = _host_installed()
    try:
        trees = {
            "sysroot": debian.resolve(list(SYSROOT_ROOTS), arm, skip=SKIP),
            "cross": debian.resolve(list(CROSS_ROOTS), amd, installed=installed, skip=SKIP),
            "qemu": debian.resolve([QEMU_PACKAGE], amd, installed=installed, skip=SKIP),
        }
    except debian.ResolveError as exc:
        raise SetupError(f"dependency resolution: {exc}") from exc
    entry.start()
    record: dict[str, Any] = {"mirror_suite": SUITE, "packages": {}}
    total = 0
    for tree, pkgs in trees.items():
        record["packages"][tree] = [
            {"name": p.name, "version": p.version, "arch": p.arch, "sha256": p.sha256} for p in pkgs
        ]
        for pkg in pkgs:
            try:
                deb = fetch.fetch_deb(mirror, pkg, downloads / "debs")
            except fetch.FetchError as exc:
                raise SetupError(str(exc)) from exc
            total += pkg.size
            _extract(deb, root / tree, [QEMU_BINARY] if tree == "qemu" and pkg.name == QEMU_PACKAGE else ())
    log(
        f"{sum(len(p) for p in trees.values())} packages ({total / 1e6:.0f} MB of .deb) checked and unpacked"
        f" ({time.monotonic() - started:.1f} s)"
    )
    by_name = {p.name: p for p in trees["sysroot"]}
    record["python_version"] = _upstream(by_name[PYTHON].version)
    glibc = _upstream(by_name["libc6"].version).split(".")
    record["glibc"] = [int(glibc[0]), int(glibc[1])]
    qemu = trees["qemu"][0]
    record["qemu_version"] = _upstream(qemu.version)
    write_wrappers(root)
    system = System(root, record)
    info = smoke(system)
    record["smoke"] = {k: info[k] for k in ("machine", "uname", "version", "libc", "soabi")}
    entry.finish(record)
    log(
        f"smoke run: {info['machine']} Python {info['version']} ({info['soabi']}), cross gcc ok; "
        f"ready in {time.monotonic() - started:.1f} s"
    )
    for gone in entry.prune():
        log(f"removed the older {gone.name}")
    return System(root, entry.stamp() or record)


def build_site(entry: Entry, reqs: Sequence[str], pins: Mapping[str, str], options: Sequence[str], log: Log) -> Path:
    """Resolve, download (hash-checked) and unpack the wheels into ``entry``'s folder; stamp."""
    started = time.monotonic()
    log(f"building {entry.path.name} (one time per pin set; cached): {len(reqs)} requirements, {len(pins)} host pins")
    try:
        resolved = wheels.resolve(reqs, pins, options)
        paths = wheels.download(resolved, entry.root / "downloads" / "wheels", options)
        target = entry.start() / "lib"
        wheels.install(paths, target, options)
    except wheels.WheelError as exc:
        raise SetupError(str(exc)) from exc
    unpinned = sorted(w.name for w in resolved if canonicalize_name(w.name) not in pins)
    entry.finish(
        {
            "wheels": [
                {"name": w.name, "version": w.version, "file": w.filename, "sha256": w.sha256} for w in resolved
            ],
            "requirements": list(reqs),
            "unpinned": unpinned,
        }
    )
    log(
        f"{len(resolved)} aarch64 wheels ({sum(p.stat().st_size for p in paths) / 1e6:.0f} MB) checked and "
        f"unpacked ({time.monotonic() - started:.1f} s)"
        + (f"; not pinned by the host: {', '.join(unpinned)}" if unpinned else "")
    )
    for gone in entry.prune():
        log(f"removed the older {gone.name}")
    return target


def build_meta(entry: Entry, files: Mapping[str, Mapping[str, str]]) -> Path:
    root = entry.start()
    for folder, content in files.items():
        for name, text in content.items():
            (root / folder).mkdir(parents=True, exist_ok=True)
            (root / folder / name).write_text(text)
    entry.finish({"dists": sorted(files)})
    entry.prune(keep=4)
    return root


SCRIPTS_MANIFEST = ".console-scripts"


def install_scripts(bin_dir: Path, scripts: Mapping[str, str]) -> list[str]:
    """The checkout's console scripts (``wmr-rt``) beside the interpreter, as pip puts them beside
    ``sys.executable``; each written (atomically) only when it changed, and those this function wrote before but the
    pyprojects no longer name are removed (a manifest in ``bin_dir`` lists them). Returns the names written."""
    manifest = bin_dir / SCRIPTS_MANIFEST
    try:
        before = set(manifest.read_text().split())
    except OSError:
        before = set()
    reserved = {"python", "python3", PYTHON, "gcc", "cc", f"{TRIPLET}-gcc", SCRIPTS_MANIFEST}
    written = []
    for name, text in sorted(scripts.items()):
        if name in reserved or "/" in name:
            raise SetupError(f"a console script named {name!r} would replace a file of the route")
        path = bin_dir / name
        if path.is_file() and path.read_text() == text:
            continue
        tmp = path.with_name(f".{name}.{os.getpid()}.tmp")
        tmp.write_text(text)
        tmp.chmod(0o755)
        tmp.replace(path)
        written.append(name)
    for name in sorted(before - set(scripts) - reserved):
        (bin_dir / name).unlink(missing_ok=True)
    if before != set(scripts):
        tmp = manifest.with_name(f"{SCRIPTS_MANIFEST}.{os.getpid()}.tmp")
        tmp.write_text("".join(f"{n}\n" for n in sorted(scripts)))
        tmp.replace(manifest)
    return written


@dataclass(frozen=True)
class Runtime:
    """A prepared route: the system folder, the wheels, the metadata, the checkout."""

    system: System
    site: Path
    meta: Path
    checkout: Path

    def env(self, base: Mapping[str, str] | None = None) -> dict[str, str]:
        """The command's environment: the host's, less what points at host Pythons, with the aarch64 ``bin``
        first on PATH (and the host venv's bin off it) and PYTHONPATH = metadata, wheels, checkout."""
        env = {k: v for k, v in (base if base is not None else os.environ).items() if k not in DROP_ENV}
        venv_bins = {str(Path(sys.prefix) / "bin")}
        if "VIRTUAL_ENV" in (base if base is not None else os.environ):
            venv_bins.add(str(Path((base if base is not None else os.environ)["VIRTUAL_ENV"]) / "bin"))
        path = [p for p in env.get("PATH", os.defpath).split(os.pathsep) if p and p not in venv_bins]
        env["PATH"] = os.pathsep.join([str(self.system.bin), *path])
        env["PYTHONPATH"] = os.pathsep.join([str(self.meta), str(self.site), str(self.checkout)])
        env["PYTHONNOUSERSITE"] = "1"
        env[MARK_ENV] = f"qemu-user {self.system.record.get('qemu_version', '?')}, Debian {SUITE} {ARCH}"
        return env

    def argv(self, command: Sequence[str]) -> list[str]:
        """``command`` with a leading ``python``/``python3``/``python3.X`` (a bare name or any path to one, the
        host venv's included) replaced by the aarch64 interpreter."""
        if command and INTERPRETER_NAMES.fullmatch(Path(command[0]).name):
            return [str(self.system.python), *command[1:]]
        return list(command)

    def describe(self) -> dict[str, Any]:
        """What the interpreter itself reports from inside (a short aarch64 run)."""
        done = subprocess.run(
            [str(self.system.python), "-c", _SMOKE],
            capture_output=True,
            text=True,
            env=self.env(),
            timeout=SMOKE_TIMEOUT,
            check=False,
        )
        if done.returncode != 0:
            raise SetupError(f"the aarch64 interpreter failed ({done.returncode}): {done.stderr.strip()[-800:]}")
        info: dict[str, Any] = json.loads(done.stdout.strip().splitlines()[-1])
        return info


def repo_root() -> Path:
    """The checkout that holds this module (ci/arm64/ -> the repository root)."""
    return Path(__file__).resolve().parents[2]


def stale_egg_info(checkout: Path, dists: Sequence[project.Distribution]) -> list[str]:
    """Names of ``*.egg-info`` folders in the checkout (left by setuptools' editable install) whose entry points
    differ from the pyproject's: under pytest the checkout is sys.path[0], so those would shadow ours."""
    import configparser

    out = []
    for dist in dists:
        egg = checkout / f"{dist.folder_name}.egg-info" / "entry_points.txt"
        if not egg.is_file():
            continue
        theirs = configparser.ConfigParser(delimiters=("=",))
        theirs.optionxform = str  # type: ignore[assignment,method-assign]
        theirs.read_string(egg.read_text())
        have = {s: dict(theirs[s]) for s in theirs.sections()}
        want = {g: dict(e) for g, e in dist.entry_points.items()}
        if have != want:
            out.append(egg.parent.name)
    return out


def prepare(cache: Path, log: Log, offline: bool = False, checkout: Path | None = None) -> Runtime:
    """Make the three cache folders ready (building what is missing unless ``offline``) and return the runtime."""
    checkout = checkout or repo_root()
    system_entry = Entry(cache, "system", spec_key(system_spec()))
    dists = project.find_distributions(checkout)
    meta_files = {d.dist_info_name: project.dist_info_files(d) for d in dists}
    meta_entry = Entry(cache, "meta", spec_key({"kind": "meta", "files": meta_files}))
    lock = cache / ".lock"
    if not system_entry.ready():
        if offline:
            raise SetupError(f"--offline: {system_entry.path} is not built (run once with the network)")
        with locked(lock):
            if not system_entry.ready():
                build_system(system_entry, log)
    stamp = system_entry.stamp()
    if stamp is None:
        raise SetupError(f"{system_entry.path}: no stamp after the build")
    system = System(system_entry.path, stamp)
    target = project.target_environment(system.python_version, MACHINE)
    reqs, left_out = project.requirements(dists, target)
    pins = project.host_pins(reqs, target)
    options = wheels.target_options(system.python_version, system.glibc, MACHINE)
    site_entry = Entry(
        cache, "site", spec_key({"kind": "site", "requirements": reqs, "pins": pins, "options": options})
    )
    if not site_entry.ready():
        if offline:
            raise SetupError(f"--offline: {site_entry.path} is not built for these pins (run once with the network)")
        for name, why in sorted(left_out.items()):
            log(f"not fetched: {name}: {why}")
        with locked(lock):
            if not site_entry.ready():
                build_site(site_entry, reqs, pins, options, log)
    if not meta_entry.ready():
        with locked(lock):
            if not meta_entry.ready():
                build_meta(meta_entry, meta_files)
    install_scripts(system.bin, project.console_scripts(dists, system.python))
    for name in stale_egg_info(checkout, dists):
        log(
            f"warning: {checkout / name} lists other entry points than its pyproject; it shadows the generated"
            " metadata where the checkout is sys.path[0] (pytest): reinstall it (make) to refresh it"
        )
    return Runtime(system, site_entry.path / "lib", meta_entry.path, checkout)


def run(
    runtime: Runtime,
    command: Sequence[str],
    timeout: float,
    log: Log,
    cwd: Path | None = None,
    stdout: IO[str] | None = None,
) -> int:
    """Run ``command`` (its python replaced by the aarch64 one) in its own process group, killed with us or after
    ``timeout`` s; its output to ours, or to ``stdout``. Returns its exit status (124 after a time-out, 128+N after
    signal N)."""
    argv = runtime.argv(command)
    if argv[:1] != list(command[:1]):
        log(f"{command[0]} -> the aarch64 interpreter ({runtime.system.python})")
    sys.stdout.flush()
    proc = spawn_guest(argv, env=runtime.env(), cwd=str(cwd or Path.cwd()), stdout=stdout)
    code, timed_out = wait_guest(proc, timeout)
    if timed_out:
        log(f"timed out after {timeout:.0f} s: the command's process group was killed")
        return 124
    return code if code >= 0 else 128 - code


#: Each shard gets a /dev/shm of its own (tests assert that nothing is left there: another shard's semaphores or
#: shared memory would be counted against them). Needs a mount namespace: root, as CI is.
SHARD_SHELL = 'mount -t tmpfs -o mode=1777 tmpfs /dev/shm && exec "$@"'
_SUMMARY = re.compile(r"^=*\s*(?P<counts>\d+ [a-z]+(?:, \d+ [a-z]+)*) in (?P<secs>[\d.]+)s\b")
_COUNT = re.compile(r"(\d+) (passed|failed|errors?|skipped|deselected|xfailed|xpassed|warnings?)\b")


def private_shm() -> bool:
    """Whether a command can run with a /dev/shm of its own (``unshare -m``; root)."""
    if shutil.which("unshare") is None:
        return False
    probe = ["unshare", "-m", "--propagation", "private", "sh", "-c", SHARD_SHELL, "arm64-shard", "true"]
    try:
        return subprocess.run(probe, capture_output=True, timeout=30, check=False).returncode == 0
    except subprocess.TimeoutExpired:
        return False


def pytest_counts(output: str) -> dict[str, int] | None:
    """The counts of pytest's closing line (``=== 3 passed, 1 failed, 2 deselected in 9.1s ===``), or None."""
    for line in reversed(output.splitlines()):
        found = _SUMMARY.match(line.strip())
        if found:
            counts: dict[str, int] = {}
            for number, word in _COUNT.findall(found["counts"]):
                key = {"error": "errors", "warning": "warnings"}.get(word, word)
                counts[key] = counts.get(key, 0) + int(number)
            return counts
    return None


def combine_counts(shards: Sequence[Mapping[str, int]]) -> dict[str, int]:
    """The shards' counts added up; ``deselected`` once (every shard deselects the same tests)."""
    out: dict[str, int] = {}
    for counts in shards:
        for key, number in counts.items():
            out[key] = max(out.get(key, 0), number) if key == "deselected" else out.get(key, 0) + number
    return out


def run_shards(runtime: Runtime, command: Sequence[str], shards: int, timeout: float, log: Log, durations: Path) -> int:
    """``command`` (pytest with ``-p ci.arm64.selection``) as ``shards`` concurrent processes, each running its
    share of the test files (the plug-in splits them by recorded seconds) with a /dev/shm and a pytest temporary
    root of its own; their outputs follow one another, then one line adds their counts up. Exit status: the
    first failing shard's, else 0."""
    from ci.arm64.selection import DURATIONS_ENV, SHARD_ENV

    argv = runtime.argv(command)
    if argv[:1] != list(command[:1]):
        log(f"{command[0]} -> the aarch64 interpreter ({runtime.system.python})")
    if not private_shm():
        log(f"cannot give each of {shards} shards its own /dev/shm (unshare -m needs root): one process instead")
        return run(runtime, command, timeout, log)
    started = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="arm64-shards-") as tmp:
        procs = []
        for k in range(1, shards + 1):
            temproot = Path(tmp) / f"tmp{k}"
            temproot.mkdir()
            env = runtime.env()
            env.update(
                {SHARD_ENV: f"{k}/{shards}", DURATIONS_ENV: str(durations), "PYTEST_DEBUG_TEMPROOT": str(temproot)}
            )
            out = (Path(tmp) / f"shard{k}.log").open("w")
            wrapped = ["unshare", "-m", "--propagation", "private", "sh", "-c", SHARD_SHELL, "arm64-shard", *argv]
            procs.append(
                (k, out, spawn_guest(wrapped, env=env, cwd=str(Path.cwd()), stdout=out, stderr=subprocess.STDOUT))
            )
        log(f"{shards} shards started (a /dev/shm each); their output follows when all are done")
        statuses = []
        counts = []
        for k, out, proc in procs:
            code, timed_out = wait_guest(proc, max(1.0, timeout - (time.monotonic() - started)))
            out.close()
            status = 124 if timed_out else (code if code >= 0 else 128 - code)
            statuses.append(status)
            text = (Path(tmp) / f"shard{k}.log").read_text()
            print(f"----- arm64 shard {k}/{shards}: exit status {status} -----", flush=True)
            sys.stdout.write(text)
            sys.stdout.flush()
            counts.append(pytest_counts(text) or {})
    total = combine_counts(counts)
    words = ", ".join(f"{n} {k}" for k, n in total.items())
    print(f"aarch64: {words or 'no pytest summary'} ({shards} shards, {time.monotonic() - started:.1f} s)", flush=True)
    return next((s for s in statuses if s != 0), 0)


def run_host(command: Sequence[str], timeout: float, stdout: IO[str], cwd: Path | None = None) -> int:
    """The same command on the host: a leading python is this (host) interpreter; the environment is ours."""
    argv = list(command)
    if argv and INTERPRETER_NAMES.fullmatch(Path(argv[0]).name):
        argv[0] = sys.executable
    sys.stdout.flush()
    proc = spawn_guest(argv, cwd=str(cwd or Path.cwd()), stdout=stdout)
    code, timed_out = wait_guest(proc, timeout)
    if timed_out:
        return 124
    return code if code >= 0 else 128 - code
