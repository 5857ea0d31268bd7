"""What every check of ``wmr-rt doctor`` shares: the result type, the machine it reads, small readers of /proc and
/sys, and the fix line for a kernel parameter.

Every check reads files under a root (``/`` on the robot, a fake tree in the tests) and calls ``ip`` and the
resource limits through the functions of an :class:`Env`, so that each can be run against any machine's state.
"""

from __future__ import annotations

import functools
import os
import resource
import shutil
import subprocess
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar, cast

from wmr_rt.config.robot import FAMILIES
from wmr_rt.errors import WmrRtError

PASS = "pass"
WARN = "warn"
FAIL = "fail"
LEVELS = (PASS, WARN, FAIL)

#: ``ip ARGS...`` -> its standard output; raises :class:`IpError` when ``ip`` cannot answer.
IpRunner = Callable[[Sequence[str]], str]
#: ``resource.getrlimit``: a limit -> (soft, hard).
RlimitReader = Callable[[int], tuple[int, int]]
#: ``os.access``: may this process open ``path`` with ``mode`` (``os.R_OK | os.W_OK``)?
AccessCheck = Callable[[Path, int], bool]

IP_TIMEOUT = 5.0  # [s]
LIMITS_FILE = "/etc/security/limits.d/99-wmr-rt.conf"


@dataclass(frozen=True)
class Check:
    """One result: its name, pass / warn / fail, what was found, and the commands that fix it (warn, fail)."""

    name: str
    level: str
    detail: str
    fix: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.level not in LEVELS:
            raise ValueError(f"level must be one of {LEVELS}, got {self.level!r}")


#: A check function: whatever it reads -> its :class:`Check`.
CheckFn = TypeVar("CheckFn", bound=Callable[..., Check])


@dataclass(frozen=True)
class ConfigCheck:
    """A check that needs the robot's configuration (``--config``): its name, the drive families it runs for
    (``[drive] protocol``, :data:`wmr_rt.config.robot.FAMILIES`), and the option it also needs (``--probe``), if
    any."""

    name: str
    families: tuple[str, ...]
    option: str = ""


#: Every check that needs a configuration, in definition order: filled by :func:`needs_config` as the checks'
#: modules are imported (``wmr_rt.cli.doctor`` imports them all). What ``doctor`` did not look at is derived from it.
CONFIG_CHECKS: list[ConfigCheck] = []


def needs_config(name: str, families: Sequence[str] = FAMILIES, option: str = "") -> Callable[[CheckFn], CheckFn]:
    """Mark a check function as one that needs the configuration, for ``families`` (and ``option``): it is listed
    in :data:`CONFIG_CHECKS` under ``name``, and every :class:`Check` it returns must carry that name (a
    :class:`RuntimeError` otherwise: the list and the checks cannot drift apart)."""
    unknown = [f for f in families if f not in FAMILIES]
    if unknown:
        raise ValueError(f"no drive family {unknown} (the families: {', '.join(FAMILIES)})")
    entry = ConfigCheck(name, tuple(f for f in FAMILIES if f in families), option)
    if entry not in CONFIG_CHECKS:
        CONFIG_CHECKS.append(entry)

    def mark(fn: CheckFn) -> CheckFn:
        @functools.wraps(fn)
        def named(*args: Any, **kwargs: Any) -> Check:
            check = fn(*args, **kwargs)
            if check.name != name:
                raise RuntimeError(f"{fn.__qualname__} returned the check {check.name!r}, registered as {name!r}")
            return check

        return cast(CheckFn, named)

    return mark


def not_checked(family: str | None, options: Iterable[str] = ()) -> dict[str, list[ConfigCheck]]:
    """What the doctor did not look at, from :data:`CONFIG_CHECKS`, per drive family: without a configuration
    (``family`` None) every family's configuration checks; with one, that family's checks that need an option not
    given (``options``). Each name once per family, the family's own checks (for fewer families) first, else in
    definition order."""
    given = set(options)
    out: dict[str, list[ConfigCheck]] = {}
    for fam in FAMILIES if family is None else (family,):
        picked: dict[str, ConfigCheck] = {}
        for c in CONFIG_CHECKS:
            if fam in c.families and c.name not in picked and (family is None or (c.option and c.option not in given)):
                picked[c.name] = c
        if picked:
            out[fam] = sorted(picked.values(), key=lambda c: len(c.families))  # stable: definition order kept
    return out


class IpError(WmrRtError, RuntimeError):
    """``ip`` is missing, timed out, or refused (its message)."""


def ip_command() -> str:
    """The ``ip`` binary: on PATH, else where iproute2 installs it (a user's PATH often lacks /usr/sbin)."""
    found = shutil.which("ip")
    if found:
        return found
    for candidate in ("/usr/sbin/ip", "/sbin/ip", "/usr/bin/ip", "/bin/ip"):
        if os.access(candidate, os.X_OK):
            return candidate
    return "ip"


def run_ip(args: Sequence[str]) -> str:
    """Run ``ip ARGS...`` and return its output; :class:`IpError` with its message when it fails."""
    try:
        r = subprocess.run([ip_command(), *args], capture_output=True, text=True, timeout=IP_TIMEOUT, check=False)
    except FileNotFoundError:
        raise IpError("ip not found (iproute2 is not installed)") from None
    except subprocess.TimeoutExpired:
        raise IpError(f"ip did not answer within {IP_TIMEOUT:g} s") from None
    except OSError as exc:
        raise IpError(f"ip could not be run ({exc.strerror or exc})") from None
    if r.returncode != 0:
        raise IpError(r.stderr.strip() or f"ip exited with status {r.returncode}")
    return r.stdout


@dataclass(frozen=True)
class Env:
    """The machine the checks read: files under ``root``, ``ip``, the resource limits, file access."""

    root: Path = Path("/")
    ip: IpRunner = run_ip
    getrlimit: RlimitReader = resource.getrlimit
    access: AccessCheck = os.access


def under(root: Path, path: str) -> Path:
    """An absolute path of the machine as seen under ``root``."""
    return root / path.lstrip("/")


def read_text(path: Path) -> str | None:
    """A small /proc or /sys file, stripped; None when it is absent or unreadable."""
    try:
        return path.read_text(encoding="utf-8", errors="replace").strip()
    except OSError:
        return None


def parse_cpulist(text: str | None) -> set[int]:
    """A kernel CPU list (``0-3,5``; empty or ``(null)``: none)."""
    cpus: set[int] = set()
    if not text or text == "(null)":
        return cpus
    for raw in text.replace("\n", ",").split(","):
        part = raw.strip()
        if not part:
            continue
        span = part.split(":")[0]  # 0-7:2/4 (stride): the span is enough here
        lo, _, hi = span.partition("-")
        try:
            cpus.update(range(int(lo), int(hi or lo) + 1))
        except ValueError:
            continue
    return cpus


def format_cpulist(cpus: Iterable[int]) -> str:
    """A set of CPUs as the kernel writes it (``0-2,5``)."""
    ordered = sorted(set(cpus))
    spans: list[str] = []
    i = 0
    while i < len(ordered):
        j = i
        while j + 1 < len(ordered) and ordered[j + 1] == ordered[j] + 1:
            j += 1
        spans.append(str(ordered[i]) if i == j else f"{ordered[i]}-{ordered[j]}")
        i = j + 1
    return ",".join(spans)


def online_cpus(root: Path) -> set[int]:
    """The online CPUs (``/sys/devices/system/cpu/online``); empty when unreadable."""
    return parse_cpulist(read_text(under(root, "/sys/devices/system/cpu/online")))


def kernel_cmdline(root: Path) -> list[str]:
    """The kernel's command line, word by word."""
    return (read_text(under(root, "/proc/cmdline")) or "").split()


def kernel_param_fix(root: Path, params: str) -> str:
    """The command that adds ``params`` to the kernel command line on this machine's boot loader, then reboots."""
    if under(root, "/etc/default/grub").is_file():
        return (
            f"sudo sed -i 's/^GRUB_CMDLINE_LINUX_DEFAULT=\"/&{params} /' /etc/default/grub"
            " && sudo update-grub && sudo reboot"
        )
    for cmdline in ("/boot/firmware/cmdline.txt", "/boot/cmdline.txt"):  # Raspberry Pi OS (bookworm, then older)
        if under(root, cmdline).is_file():
            return f"sudo sed -i '1s/$/ {params}/' {cmdline} && sudo reboot"
    for grubby in ("/usr/sbin/grubby", "/sbin/grubby", "/usr/bin/grubby"):
        if under(root, grubby).is_file():
            return f'sudo grubby --update-kernel=ALL --args="{params}" && sudo reboot'
    return (
        f"add {params} to the kernel command line in the boot loader's configuration (no /etc/default/grub,"
        " cmdline.txt or grubby found here), then reboot"
    )


def proc_status(root: Path) -> dict[str, str]:
    """``/proc/self/status`` as key -> value (this process: the doctor runs as the robot's run would)."""
    fields: dict[str, str] = {}
    for line in (read_text(under(root, "/proc/self/status")) or "").splitlines():
        key, sep, value = line.partition(":")
        if sep:
            fields[key.strip()] = value.strip()
    return fields


def mib(n_bytes: float) -> str:
    """Bytes as MiB for a detail line."""
    return f"{n_bytes / 2**20:.1f} MiB"
