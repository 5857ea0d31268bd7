"""What both VM routes share: the job folder, the guest-side job script, errors, the cache and apt downloads.

A *job* is one command run inside a guest kernel that has CAN: the runner writes ``job.sh`` into a fresh job folder
on the host, the guest mounts that folder read-write at the same path, runs ``job.sh`` with vcan0 and vcan1 up, and
``job.sh`` writes the command's exit status into ``rc`` there. The host reads ``rc`` after the guest powers off; no
``rc`` means the guest died before the command finished, which is reported as a failure, never as success.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import shlex
import shutil
import signal
import subprocess
import tempfile
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

Log = Callable[[str], None]

# Exit status the runner returns when the guest gave none (killed, timed out, kernel panic).
NO_STATUS = 125

# Environment passed from the host into the guest command; everything else starts clean.
PASS_ENV = ("PATH", "HOME", "LANG", "LC_ALL", "VIRTUAL_ENV", "PYTHONPATH", "HYPOTHESIS_PROFILE", "TERM")

# Set in the guest so that tests marked ``socketcan`` fail, rather than skip, when AF_CAN is unusable there.
REQUIRE_ENV = "WMR_RT_REQUIRE_SOCKETCAN"
VM_ENV = "WMR_RT_VM"


class VmSetupError(RuntimeError):
    """The VM could not be prepared or started; the message says which step and why."""


class Backend(Protocol):
    """One prepared VM route."""

    name: str

    def run(self, argv: Sequence[str], cwd: Path, env: Mapping[str, str], timeout: float, log: Log) -> int:
        """Run ``argv`` in the guest (cwd, env), stream its output to our stdout, return its exit status."""
        ...


def cache_dir() -> Path:
    """Downloads and unpacked VM files: ``$WMR_RT_VM_CACHE``, else ``$XDG_CACHE_HOME/wmr-rt/vm``."""
    explicit = os.environ.get("WMR_RT_VM_CACHE")
    if explicit:
        return Path(explicit)
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "wmr-rt" / "vm"


def guest_env(env: Mapping[str, str], backend: str) -> dict[str, str]:
    """The guest command's environment: the host's PASS_ENV entries, ``env`` on top, and the VM markers."""
    out = {k: os.environ[k] for k in PASS_ENV if k in os.environ}
    out.update(env)
    out[VM_ENV] = backend
    out[REQUIRE_ENV] = "1"
    return out


@dataclass
class Job:
    """A job folder on the host, shared read-write with the guest at the same absolute path."""

    path: Path

    @classmethod
    def create(cls, root: Path) -> Job:
        root.mkdir(parents=True, exist_ok=True)
        return cls(Path(tempfile.mkdtemp(prefix="job-", dir=root)))

    @property
    def script(self) -> Path:
        return self.path / "job.sh"

    @property
    def rc_file(self) -> Path:
        return self.path / "rc"

    def write_script(self, argv: Sequence[str], cwd: Path, env: Mapping[str, str]) -> None:
        """``job.sh``: cd, a clean environment, the command, its exit status into ``rc``."""
        exports = "".join(f"export {k}={shlex.quote(v)}\n" for k, v in sorted(env.items()))
        self.script.write_text(
            "#!/bin/sh\n"
            "# Written by ci.canvm; runs inside the guest.\n"
            f"{exports}"
            f"cd {shlex.quote(str(cwd))} || {{ echo 'canvm: no such folder in the guest: {cwd}';"
            f" echo 126 > {shlex.quote(str(self.rc_file))}; exit 0; }}\n"
            f"{shlex.join(argv)}\n"
            f"echo $? > {shlex.quote(str(self.rc_file))}\n"
        )
        self.script.chmod(0o755)

    def status(self) -> int | None:
        """The command's exit status, or None when the guest never wrote one."""
        try:
            return int(self.rc_file.read_text().strip())
        except (OSError, ValueError):
            return None

    def remove(self) -> None:
        shutil.rmtree(self.path, ignore_errors=True)


def system_mirror(etc_apt: Path = Path("/etc/apt")) -> str:
    """The Debian mirror URI from the system's own apt sources (so no host name is written into the repo)."""
    parts = etc_apt / "sources.list.d"
    candidates = [parts / "debian.sources", etc_apt / "sources.list"]
    candidates += sorted(parts.glob("*.sources")) + sorted(parts.glob("*.list"))
    for path in candidates:
        try:
            text = path.read_text()
        except OSError:
            continue
        for line in text.splitlines():
            words = line.split()
            if path.suffix == ".sources" and words[:1] == ["URIs:"]:
                for uri in words[1:]:
                    if not uri.rstrip("/").endswith("-security"):
                        return uri.rstrip("/")
            if path.suffix == ".list" and words[:1] == ["deb"]:
                uri = next((w for w in words[1:] if "://" in w), "")
                if uri and not uri.rstrip("/").endswith("-security"):
                    return uri.rstrip("/")
    raise VmSetupError(f"no Debian mirror in {etc_apt}/sources.list{{,.d}}: cannot download the VM packages")


class AptDownloads:
    """A private apt configuration in a scratch folder: ``apt-get update`` and ``download``, system's untouched."""

    def __init__(self, root: Path, suites: Sequence[str], log: Log) -> None:
        self.root = root
        self.suites = tuple(suites)
        self.log = log
        self.conf = root / "apt.conf"

    def _write_config(self) -> None:
        for sub in ("lists/partial", "cache/archives/partial", "etc/preferences.d", "etc/apt.conf.d"):
            (self.root / sub).mkdir(parents=True, exist_ok=True)
        mirror = system_mirror()
        (self.root / "etc" / "sources.list").write_text("".join(f"deb {mirror} {s} main\n" for s in self.suites))
        r = self.root
        # Check-Valid-Until off: the mirror's sid/forky InRelease can be past its Valid-Until on these machines.
        self.conf.write_text(
            f'Dir::State "{r}";\nDir::State::Lists "{r}/lists";\nDir::State::status "/dev/null";\n'
            f'Dir::Cache "{r}/cache";\nDir::Etc::SourceList "{r}/etc/sources.list";\n'
            'Dir::Etc::SourceParts "/nonexistent";\nDir::Etc::Preferences "/dev/null";\n'
            f'Dir::Etc::PreferencesParts "{r}/etc/preferences.d";\nDir::Etc::Parts "{r}/etc/apt.conf.d";\n'
            'APT::Architecture "amd64";\nAcquire::Check-Valid-Until "false";\nAcquire::Languages "none";\n'
            'APT::Sandbox::User "root";\n'
        )

    def _apt(self, *args: str, attempts: int = 3) -> str:
        """``apt-get ARGS`` with the private configuration; a network hiccup gets two more tries."""
        env = dict(os.environ, APT_CONFIG=str(self.conf))
        for attempt in range(1, attempts + 1):
            done = run_step(["apt-get", *args], f"apt-get {args[0]}", env=env, cwd=self.root / "debs")
            if done.returncode == 0:
                return done.stdout
            tail = " | ".join((done.stderr or done.stdout).strip().splitlines()[-3:])
            if attempt < attempts:
                self.log(f"apt-get {args[0]} failed ({done.returncode}: {tail}); retrying in {2 * attempt} s")
                time.sleep(2 * attempt)
        raise VmSetupError(f"apt-get {' '.join(args)} failed ({done.returncode}) {attempts} times: {tail}")

    def fetch(self, packages: Sequence[str]) -> list[Path]:
        """Download ``packages`` (``name/suite`` or ``name=version``) as .deb files; return their paths."""
        (self.root / "debs").mkdir(parents=True, exist_ok=True)
        self._write_config()
        self.log(f"apt-get update ({', '.join(self.suites)})")
        self._apt("update")
        for old in (self.root / "debs").glob("*.deb"):
            old.unlink()
        self.log(f"apt-get download {' '.join(packages)}")
        self._apt("download", *packages)
        debs = sorted((self.root / "debs").glob("*.deb"))
        if len(debs) < len(packages):
            raise VmSetupError(f"apt-get download gave {len(debs)} files for {len(packages)} packages")
        return debs


def extract_deb(deb: Path, into: Path) -> None:
    """Unpack a .deb's files (``dpkg-deb -x``), no maintainer scripts run."""
    into.mkdir(parents=True, exist_ok=True)
    done = run_step(["dpkg-deb", "-x", str(deb), str(into)], f"dpkg-deb -x {deb.name}", timeout=300.0)
    if done.returncode != 0:
        raise VmSetupError(f"dpkg-deb -x {deb.name} failed: {done.stderr.strip()}")


# --- the guest process -------------------------------------------------------------------------------------------

_PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:  # pragma: no cover - runs in the child between fork and exec
    """The VM gets SIGKILL if the runner dies (a cancelled CI job must not leave a guest running)."""
    import ctypes

    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)


def spawn_guest(cmd: Sequence[str], **kwargs: Any) -> subprocess.Popen[bytes]:
    """Start the VM in its own process group, killed with the runner if the runner dies. (preexec_fn is safe
    here: the runner starts the VM from its only thread; the console pump thread starts afterwards.)"""
    return subprocess.Popen(
        list(cmd),
        stdin=subprocess.DEVNULL,
        start_new_session=True,
        preexec_fn=_die_with_parent,  # noqa: PLW1509
        **kwargs,
    )


def wait_guest(proc: subprocess.Popen[bytes], timeout: float) -> tuple[int, bool]:
    """Wait up to ``timeout`` s for the VM, then kill its whole process group (its helper processes too) and reap
    it. The group is killed while the leader is an unreaped zombie, so its id cannot have been reused. Returns the
    exit code and whether it timed out; any exception on the way (KeyboardInterrupt, SystemExit from SIGTERM)
    still kills the group."""
    deadline = time.monotonic() + timeout
    timed_out = False
    try:
        while True:
            info = os.waitid(os.P_PID, proc.pid, os.WEXITED | os.WNOHANG | os.WNOWAIT)
            if info is not None:
                break
            if time.monotonic() >= deadline:
                timed_out = True
                break
            time.sleep(0.02)
    finally:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, signal.SIGKILL)
        code = proc.wait()
    return code, timed_out


@contextlib.contextmanager
def locked(path: Path) -> Iterator[None]:
    """Hold an exclusive lock on ``path`` so that two runners never set up the same cache at once."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def run_step(cmd: Sequence[str], what: str, timeout: float = 600.0, **kwargs: Any) -> subprocess.CompletedProcess[str]:
    """A set-up command with a time limit: a hung download or unpack is a VmSetupError naming the step."""
    try:
        return subprocess.run(list(cmd), check=False, capture_output=True, text=True, timeout=timeout, **kwargs)
    except subprocess.TimeoutExpired as exc:
        raise VmSetupError(f"{what} did not finish within {timeout:.0f} s") from exc
    except FileNotFoundError as exc:
        raise VmSetupError(f"{what}: {cmd[0]} not found") from exc
