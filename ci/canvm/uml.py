"""User-Mode Linux route: Debian's ``user-mode-linux`` kernel run as a host process, the host's ``/`` as its root.

Set-up (once, cached): a private apt configuration downloads ``user-mode-linux`` from sid/forky (7.2um1 or later;
the bookworm 6.1 and trixie 6.12 builds crash on this CPU's AVX-512/AMX state), trixie's ``libc6`` (the UML binary
needs glibc >= 2.38, the host has 2.36), bookworm's ``busybox-static`` (insmod, ip, mount, chroot in the guest) and
``patchelf``; the ``linux.uml`` binary's interpreter and rpath are pointed at the unpacked libc. A smoke boot checks
that AF_CAN works in the guest before the set-up is marked done.

Each run: the host ``/`` mounted read-only as hostfs, a tmpfs overlay on top (so the host's Python, venv and checkout
are visible and writable in RAM), the job folder mounted read-write at its own path, can/can-raw/can-dev/vcan loaded,
vcan0/vcan1 up, then ``chroot`` and ``job.sh``. Pinned to one CPU and booted with ``seccomp=on``: unpinned runs were
5-7x slower.
"""

from __future__ import annotations

import os
import re
import shlex
import shutil
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

from ci.canvm.common import (
    NO_STATUS,
    AptDownloads,
    Job,
    Log,
    VmSetupError,
    extract_deb,
    guest_env,
    locked,
    run_step,
    spawn_guest,
    wait_guest,
)

PACKAGES = ("user-mode-linux/sid", "libc6/trixie", "busybox-static/bookworm", "patchelf/bookworm")
SUITES = ("sid", "trixie", "bookworm")
# Modules in load order (each after what it depends on).
MODULES = (
    "net/can/can.ko",
    "net/can/can-raw.ko",
    "drivers/net/can/dev/can-dev.ko",
    "drivers/net/can/vcan.ko",
    "fs/overlayfs/overlay.ko",
)
MIN_VERSION = (6, 13)  # first upstream kernels whose UML survives this CPU's extended FPU state
MEMORY = "1G"
STAMP_VERSION = "1"


def _version_tuple(text: str) -> tuple[int, ...]:
    """``7.2um1`` -> (7, 2): the leading numeric fields of a Debian version."""
    found = re.match(r"\d+(?:\.\d+)*", text)
    return tuple(int(p) for p in found.group(0).split(".")) if found else ()


class UmlBackend:
    """A prepared UML kernel: ``linux.uml`` patched to the unpacked libc, its modules and busybox."""

    name = "uml"

    def __init__(self, root: Path) -> None:
        self.root = root
        self.kernel = root / "linux.uml"
        self.busybox = root / "tree" / "bin" / "busybox"
        module_roots = sorted((root / "tree" / "usr" / "lib" / "uml" / "modules").glob("*/kernel"))
        if not module_roots:
            raise VmSetupError(f"{root}: no UML modules folder (usr/lib/uml/modules/*/kernel)")
        self.modules = module_roots[-1]
        self.release = self.modules.parent.name

    def _init_script(self, job: Job) -> str:
        bb = shlex.quote(str(self.busybox))
        jobdir = shlex.quote(str(job.path))
        inserts = "".join(f"$BB insmod {shlex.quote(str(self.modules / m))} || fail 'insmod {m}'\n" for m in MODULES)
        # Everything before the chroot runs from the host's read-only root with busybox; the job sees the merged root.
        return (
            f"#!{self.busybox} sh\n"
            f"BB={bb}\n"
            'fail() { echo "canvm(uml): $1 failed"; $BB poweroff -f; }\n'
            "$BB mount -t proc proc /proc\n"
            "$BB mount -t sysfs sys /sys\n"
            f"{inserts}"
            "$BB mount -t tmpfs -o size=4g tmpfs /run || fail 'tmpfs /run'\n"
            "$BB mkdir -p /run/up /run/work /run/merged\n"
            "$BB mount -t overlay overlay -o lowerdir=/,upperdir=/run/up,workdir=/run/work /run/merged"
            " || fail 'overlay root'\n"
            f"$BB mount -t hostfs -o {jobdir} none /run/merged{jobdir} || fail 'hostfs job folder'\n"
            "$BB mount -t proc proc /run/merged/proc\n"
            "$BB mount -t sysfs sys /run/merged/sys\n"
            "$BB mount -t devtmpfs dev /run/merged/dev || fail 'devtmpfs'\n"
            "$BB mkdir -p /run/merged/dev/shm /run/merged/dev/pts\n"
            "$BB mount -t tmpfs tmpfs /run/merged/dev/shm\n"
            "$BB mount -t devpts devpts /run/merged/dev/pts\n"
            "$BB ip link set lo up\n"
            "for i in 0 1; do\n"
            '  $BB ip link add dev vcan$i type vcan || fail "ip link add vcan$i"\n'
            '  $BB ip link set vcan$i up || fail "ip link set vcan$i up"\n'
            "done\n"
            f"$BB chroot /run/merged /bin/sh {shlex.quote(str(job.script))}\n"
            "$BB sync\n"
            "$BB poweroff -f\n"
        )

    def command(self, job: Job, init: Path) -> list[str]:
        """The UML command line for ``job``. Everything a guest writes on the host lives in its own job folder: its
        block device (UML flocks the file behind ``ubd0``: a shared ``/dev/null`` made the second of two concurrent
        guests panic) and its ``uml_dir`` (pid file and mconsole socket), so guests run side by side."""
        ubd = job.path / "ubd0.img"
        ubd.touch()
        cmd = [str(self.kernel), f"mem={MEMORY}", "root=/dev/root", "rootfstype=hostfs", "rootflags=/", "ro"]
        cmd += [f"init={init}", "con0=null,fd:1", "con=null", "seccomp=on", "quiet", f"ubd0={ubd}"]
        cmd += [f"uml_dir={job.path}", "umid=guest"]
        return cmd

    def run(self, argv: Sequence[str], cwd: Path, env: Mapping[str, str], timeout: float, log: Log) -> int:
        """Boot, run ``argv`` in ``cwd``, stream the console to our stdout, return the command's exit status."""
        job = Job.create(self.root.parent / "jobs")
        try:
            job.write_script(argv, cwd, guest_env(env, self.name))
            init = job.path / "init.sh"
            init.write_text(self._init_script(job))
            init.chmod(0o755)
            cmd = self.command(job, init)
            if shutil.which("taskset"):
                cmd = ["taskset", "-c", str(pick_cpu()), *cmd]
            sys.stdout.flush()
            started = time.monotonic()
            proc = spawn_guest(cmd)
            code, timed_out = wait_guest(proc, timeout)
            if timed_out:
                log(f"timed out after {timeout:.0f} s: UML killed")
                return NO_STATUS
            status = job.status()
            log(f"guest ran {time.monotonic() - started:.1f} s (boot, command, power-off)")
            if status is None:
                log(f"the guest wrote no exit status (UML exited {code}): reported as a failure")
                return NO_STATUS
            return status
        finally:
            job.remove()


def _stamp_ok(root: Path) -> bool:
    try:
        return (root / "ready").read_text().strip() == STAMP_VERSION
    except OSError:
        return False


def pick_cpu(sample: float = 0.2) -> int:
    """The CPU of this process's affinity set that was idlest over ``sample`` seconds (ties broken by the pid,
    so two runners started together tend to take different CPUs). The guest is pinned there: unpinned, UML's
    host threads migrate and run 5-7x slower."""
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) == 1:
        return cpus[0]
    first = _idle_ticks()
    time.sleep(sample)
    second = _idle_ticks()
    idle = {c: second.get(c, 0) - first.get(c, 0) for c in cpus}
    best = max(idle.values())
    near = [c for c in cpus if idle[c] >= 0.8 * best] or cpus
    return near[os.getpid() % len(near)]


def _idle_ticks() -> dict[int, int]:
    """Idle + iowait ticks per CPU from /proc/stat ({} where it cannot be read)."""
    out: dict[int, int] = {}
    try:
        lines = Path("/proc/stat").read_text().splitlines()
    except OSError:
        return out
    for line in lines:
        name, *fields = line.split()
        if name.startswith("cpu") and name[3:].isdigit() and len(fields) >= 5:
            out[int(name[3:])] = int(fields[3]) + int(fields[4])
    return out


def prepare(cache: Path, log: Log) -> UmlBackend:
    """Download, unpack and patch the UML kernel once (cached under ``cache/uml``); check AF_CAN in a smoke boot."""
    if _stamp_ok(cache / "uml"):
        return UmlBackend(cache / "uml")  # set up: nothing shared to lock, guests run side by side
    with locked(cache / "uml.lock"):  # two first-time set-ups must not unpack over each other
        return _prepare(cache / "uml", log)


def _prepare(root: Path, log: Log) -> UmlBackend:
    if _stamp_ok(root):
        return UmlBackend(root)
    if os.uname().machine != "x86_64":
        raise VmSetupError(f"user-mode-linux route is x86_64 only (this is {os.uname().machine})")
    log("setting up User-Mode Linux (one time; cached in " + str(root) + ")")
    shutil.rmtree(root, ignore_errors=True)
    root.mkdir(parents=True)
    debs = AptDownloads(root / "apt", SUITES, log).fetch(PACKAGES)
    tree = root / "tree"
    for deb in debs:
        extract_deb(deb, tree)
    uml = next((d for d in debs if d.name.startswith("user-mode-linux_")), None)
    if uml is None:
        raise VmSetupError("apt-get download gave no user-mode-linux package")
    version = uml.name.split("_")[1]
    if _version_tuple(version) < MIN_VERSION:
        raise VmSetupError(f"user-mode-linux {version} is older than 6.13 and crashes on this CPU")
    loader = tree / "usr" / "lib64" / "ld-linux-x86-64.so.2"
    libdir = tree / "usr" / "lib" / "x86_64-linux-gnu"
    if not loader.exists():
        raise VmSetupError(f"the unpacked libc6 has no {loader.relative_to(tree)}")
    kernel = root / "linux.uml"
    shutil.copy2(tree / "usr" / "bin" / "linux.uml", kernel)
    patchelf = tree / "usr" / "bin" / "patchelf"
    done = run_step(
        [str(patchelf), "--set-interpreter", str(loader), "--set-rpath", str(libdir), str(kernel)], "patchelf", 60.0
    )
    if done.returncode != 0:
        raise VmSetupError(f"patchelf linux.uml failed: {done.stderr.strip()}")
    backend = UmlBackend(root)
    log(f"user-mode-linux {version} (kernel {backend.release}) unpacked; smoke boot")
    smoke = [sys.executable, "-c", _SMOKE]
    status = backend.run(smoke, Path("/"), {}, 120.0, log)
    if status != 0:
        raise VmSetupError(f"the UML smoke boot failed (exit status {status}): no usable AF_CAN in the guest")
    (root / "ready").write_text(STAMP_VERSION + "\n")
    return backend


# Proves the guest can do what the tests need: one raw CAN socket sends on vcan0 and a second one there receives it.
_SMOKE = """
import socket, struct
a = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW); a.bind(("vcan0",))
b = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW); b.bind(("vcan0",)); b.settimeout(5)
a.send(struct.pack("=IB3x8s", 0x123, 2, b"ok"))
can_id, dlc, data = struct.unpack("=IB3x8s", b.recv(16))
assert can_id == 0x123 and data[:dlc] == b"ok", (can_id, dlc, data)
print("canvm smoke: AF_CAN on vcan0 ok")
"""
