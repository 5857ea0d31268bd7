"""QEMU/TCG route (the fallback): a full Debian bookworm kernel emulated by QEMU without KVM.

This machine's ``/dev/kvm`` is paravirtual (kvm_pvm) and cannot run an unmodified guest, so QEMU runs with
``-accel tcg`` only. Set-up (once, cached under ``cache/"qemu"``):

* ``qemu-system-x86_64`` from PATH, else ``qemu-system-x86`` installed with the system's own apt (it has many
  library dependencies that a private download would have to chase);
* bookworm's ``linux-image-6.1.0-*-amd64`` (the version named by the ``linux-image-amd64`` metapackage; not the cloud
  kernel, which lacks CAN and 9p) and ``busybox-static``, downloaded with a private apt configuration;
* the uncompressed ``vmlinux`` cut out of the bzImage (QEMU boots it through its PVH entry, skipping ~3 s of
  decompression under TCG), and the .ko files needed for virtio-pci, 9p, overlayfs, CAN and vcan, with their
  dependencies resolved from each module's ``.modinfo`` section (the .deb ships no modules.dep);
* an initramfs (newc cpio, written here) holding busybox, those modules and ``/init``.

Each run: the host ``/`` exported read-only over virtio-9p with a tmpfs overlay on top (the host's Python, venv and
checkout are visible and writable in RAM), the job folder exported read-write and mounted at its own path, vcan0 and
vcan1 up, then ``chroot`` and ``job.sh``; the guest console (ttyS0) is streamed to our stdout.
"""

from __future__ import annotations

import contextlib
import gzip
import hashlib
import json
import lzma
import os
import shutil
import struct
import subprocess
import sys
import tempfile
import threading
import time
import zlib
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import IO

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

SUITE = "bookworm"
QEMU_BINARY = "qemu-system-x86_64"
QEMU_PACKAGE = "qemu-system-x86"
KERNEL_META = "linux-image-amd64"
BUSYBOX_PACKAGE = "busybox-static"
# Modules the guest needs, by module name; their dependencies are added from .modinfo.
ROOT_MODULES = ("virtio_pci", "9pnet_virtio", "9p", "overlay", "can", "can_raw", "can_bcm", "vcan")
# Busybox applets /init uses, linked into the initramfs's /bin.
APPLETS = ("sh", "mount", "mkdir", "insmod", "ip", "chroot", "poweroff", "cat", "sync", "sleep")
# Bump when the unpacked layout changes, so an older cache is rebuilt rather than misread.
LAYOUT_VERSION = "1"
MEMORY = "1G"
# 9p message size: 6.1's default (8 KiB) makes every file read many round trips; virtio allows up to ~500 KB.
MSIZE = 512000
JOB_PATH_FILE = ".canvm-guest-path"
SMOKE_TIMEOUT = 180.0
SMOKE_PYTHON = (
    "import socket\n"
    "for n in ('vcan0', 'vcan1'):\n"
    "    socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).bind((n,))\n"
)
JOB_TAG = "canvmjob"
ROOT_TAG = "hostroot"

# The guest's /init (busybox sh). Any failure powers the guest off without an ``rc``, which the host reports.
INIT_SCRIPT = f"""#!/bin/sh
# canvm /init (QEMU/TCG route): modules, host / over 9p + tmpfs overlay, job folder, vcan0/vcan1, chroot, job.sh.
export PATH=/bin
die() {{ echo "canvm-init: $*"; sync; poweroff -f; }}
mount -t proc proc /proc
mount -t sysfs sys /sys
mount -t devtmpfs dev /dev
while read -r ko; do
    insmod "/modules/$ko" || die "insmod $ko failed"
done < /modules/order
# The 9p devices appear once virtio-pci has probed them; wait briefly rather than race.
# cache=none: under TCG it measured faster for Python imports than cache=loose or cache=mmap.
root_ok=
for _ in 1 2 3 4 5 6 7 8 9 10; do
    mount -t 9p -o trans=virtio,version=9p2000.L,msize={MSIZE},ro {ROOT_TAG} /lower && root_ok=1 && break
    sleep 0.2
done
[ -n "$root_ok" ] || die "mounting the host / over 9p failed"
mount -t tmpfs -o mode=0755 rw /rw || die "tmpfs failed"
mkdir -p /rw/upper /rw/work
mount -t overlay -o lowerdir=/lower,upperdir=/rw/upper,workdir=/rw/work overlay /newroot || die "overlay failed"
mount -t 9p -o trans=virtio,version=9p2000.L,msize={MSIZE} {JOB_TAG} /job || die "mounting the job folder failed"
job=$(cat /job/{JOB_PATH_FILE}) || die "no {JOB_PATH_FILE} in the job folder"
mkdir -p "/newroot$job"
mount --move /job "/newroot$job" || die "moving the job folder to $job failed"
mount -t proc proc /newroot/proc
mount -t sysfs sys /newroot/sys
mount -t devtmpfs dev /newroot/dev
mkdir -p /newroot/dev/pts /newroot/dev/shm
mount -t devpts devpts /newroot/dev/pts
mount -t tmpfs -o mode=1777 shm /newroot/dev/shm
ip link set lo up || die "lo up failed"
for n in 0 1; do
    ip link add dev vcan$n type vcan || die "creating vcan$n failed"
    ip link set vcan$n up || die "vcan$n up failed"
done
chroot /newroot /bin/sh "$job/job.sh"
sync
# Keep the kernel's "reboot: Power down" (an emergency-level message) out of the command's output.
echo 0 > /proc/sys/kernel/printk
poweroff -f
"""


class QemuBackend:
    """A prepared QEMU/TCG guest: the qemu binary, a kernel image and the initramfs."""

    name = "qemu-tcg"

    def __init__(self, qemu: Path, kernel: Path, initramfs: Path, jobs: Path) -> None:
        self.qemu = qemu
        self.kernel = kernel
        self.initramfs = initramfs
        self.jobs = jobs

    def command(self, job: Job) -> list[str]:
        """The qemu command line that boots the guest for ``job``."""
        # quiet: only warnings and worse from the kernel interleave with the command's output; panic=-1 with
        # -no-reboot turns a panic into qemu exiting. The i8042/TSC options skip probing and calibration that are slow
        # under TCG.
        append = (
            "console=ttyS0 quiet panic=-1 rdinit=/init mitigations=off i8042.noaux i8042.nokbd i8042.nopnp "
            "tsc=reliable no_timer_check 8250.nr_uarts=1 nokaslr"
        )
        return [
            str(self.qemu),
            "-accel",
            "tcg",
            "-M",
            "pc",
            "-cpu",
            "max",  # every instruction TCG emulates, so host binaries built for newer CPUs still run
            "-smp",
            "1",
            "-m",
            MEMORY,
            "-nodefaults",
            # -display none, not -nographic: -nographic turns on SeaBIOS's serial console, whose banner and
            # escape codes would land in our stdout ahead of the command's output.
            "-display",
            "none",
            "-no-reboot",
            "-serial",
            "stdio",
            "-kernel",
            str(self.kernel),
            "-initrd",
            str(self.initramfs),
            "-append",
            append,
            # multidevs=remap: the host / spans several filesystems; without it their inode numbers collide.
            "-fsdev",
            f"local,id={ROOT_TAG},path=/,security_model=none,readonly=on,multidevs=remap",
            "-device",
            f"virtio-9p-pci,fsdev={ROOT_TAG},mount_tag={ROOT_TAG}",
            "-fsdev",
            f"local,id={JOB_TAG},path={_qemu_escape(str(job.path))},security_model=none",
            "-device",
            f"virtio-9p-pci,fsdev={JOB_TAG},mount_tag={JOB_TAG}",
        ]

    def run(self, argv: Sequence[str], cwd: Path, env: Mapping[str, str], timeout: float, log: Log) -> int:
        """Run ``argv`` in the guest (cwd, env), stream the console to our stdout, return its exit status."""
        job = Job.create(self.jobs)
        try:
            job.write_script(argv, cwd, guest_env(env, self.name))
            return self.boot(job, timeout, log, _stdout_writer())
        finally:
            job.remove()

    def boot(self, job: Job, timeout: float, log: Log, console: Callable[[bytes], None]) -> int:
        """Boot the guest on ``job`` (its job.sh written), feed the console to ``console``, return job.sh's status."""
        # The guest reads where to mount the job folder from here (any path, no kernel-cmdline quoting). Resolved:
        # /init mounts it before chroot, where an absolute symlink on the way would point outside the new root.
        (job.path / JOB_PATH_FILE).write_text(str(job.path.resolve()))
        cmd = self.command(job)
        try:
            proc = spawn_guest(cmd, stdout=subprocess.PIPE)
        except OSError as exc:
            log(f"qemu-tcg: cannot start {cmd[0]}: {exc}")
            return NO_STATUS
        assert proc.stdout is not None
        pump = threading.Thread(target=_pump_console, args=(proc.stdout, console), daemon=True)
        pump.start()
        code, timed_out = wait_guest(proc, timeout)  # kills the group on the way out, whatever happens
        pump.join(timeout=5)
        if timed_out:
            log(f"qemu-tcg: timed out after {timeout:g} s; the guest was killed")
            return NO_STATUS
        proc.stdout.close()
        status = job.status()
        if status is None:
            log(f"qemu-tcg: the guest gave no exit status (qemu exited {code}); see the console output above")
            return NO_STATUS
        return status


def _qemu_escape(value: str) -> str:
    """A value inside a QEMU ``key=value,...`` option: commas are doubled."""
    return value.replace(",", ",,")


def _stdout_writer() -> Callable[[bytes], None]:
    """Write bytes to our stdout, flushed at once (a replaced, captured stdout may be text-only)."""
    sys.stdout.flush()  # what we printed before the guest started comes first
    binary: IO[bytes] | None = getattr(sys.stdout, "buffer", None)

    def write(data: bytes) -> None:
        if binary is not None:
            binary.write(data)
            binary.flush()
        else:
            sys.stdout.write(data.decode(errors="replace"))
            sys.stdout.flush()

    return write


def _pump_console(stream: IO[bytes], write: Callable[[bytes], None]) -> None:
    """Copy the guest console to ``write`` as it comes, turning the serial line's CRLF into LF."""
    pending_cr = False
    while True:
        chunk = os.read(stream.fileno(), 65536)
        if not chunk:
            break
        if pending_cr:
            chunk = b"\r" + chunk
        pending_cr = chunk.endswith(b"\r")
        if pending_cr:
            chunk = chunk[:-1]
        write(chunk.replace(b"\r\n", b"\n"))
    if pending_cr:
        write(b"\r")


# --- set-up -----------------------------------------------------------------------------------------------------


def _find_qemu(log: Log) -> Path:
    """``qemu-system-x86_64`` from PATH, else installed from the system's own apt sources."""
    found = shutil.which(QEMU_BINARY)
    if found:
        return Path(found)
    if os.geteuid() != 0:
        raise VmSetupError(f"{QEMU_BINARY} not found and not root: install {QEMU_PACKAGE} (apt-get install)")
    if not shutil.which("apt-get"):
        raise VmSetupError(f"{QEMU_BINARY} not found and no apt-get to install {QEMU_PACKAGE}")
    log(f"qemu-tcg: {QEMU_BINARY} not on PATH; installing {QEMU_PACKAGE} with the system's apt")
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    install = ["apt-get", "install", "-y", "--no-install-recommends", QEMU_PACKAGE]
    done = run_step(install, "apt-get install qemu", env=env, stdin=subprocess.DEVNULL)
    if done.returncode != 0:
        # Usually stale or missing package lists: refresh them once and retry.
        log("qemu-tcg: apt-get install failed; running apt-get update and retrying")
        run_step(["apt-get", "update"], "apt-get update", env=env, stdin=subprocess.DEVNULL)
        done = run_step(install, "apt-get install qemu", env=env, stdin=subprocess.DEVNULL)
    if done.returncode != 0:
        tail = " | ".join((done.stderr or done.stdout).strip().splitlines()[-3:])
        raise VmSetupError(f"installing {QEMU_PACKAGE} (apt-get install) failed ({done.returncode}): {tail}")
    found = shutil.which(QEMU_BINARY)
    if not found:
        raise VmSetupError(f"{QEMU_PACKAGE} installed but {QEMU_BINARY} is still not on PATH")
    return Path(found)


def _deb_field(deb: Path, field: str) -> str:
    done = run_step(["dpkg-deb", "-f", str(deb), field], f"dpkg-deb -f {deb.name}", timeout=60.0)
    if done.returncode != 0:
        raise VmSetupError(f"dpkg-deb -f {deb.name} {field} failed: {done.stderr.strip()}")
    return done.stdout.strip()


def _elf_sections(data: bytes, what: str) -> dict[str, bytes]:
    """The named sections of a little-endian ELF64 file."""
    if data[:4] != b"\x7fELF" or data[4] != 2 or data[5] != 1:
        raise VmSetupError(f"{what} is not a little-endian ELF64 file")
    (shoff,) = struct.unpack_from("<Q", data, 0x28)
    shentsize, shnum, shstrndx = struct.unpack_from("<HHH", data, 0x3A)
    headers = [struct.unpack_from("<IIQQQQIIQQ", data, shoff + i * shentsize) for i in range(shnum)]
    strtab_offset, strtab_size = headers[shstrndx][4], headers[shstrndx][5]
    strtab = data[strtab_offset : strtab_offset + strtab_size]
    out: dict[str, bytes] = {}
    for name_offset, sh_type, _flags, _addr, offset, size, *_ in headers:
        name = strtab[name_offset : strtab.index(b"\0", name_offset)].decode()
        out[name] = b"" if sh_type == 8 else data[offset : offset + size]  # SHT_NOBITS has no bytes in the file
    return out


def _module_depends(ko: Path) -> list[str]:
    """Module names from ``depends=`` in the .ko's ``.modinfo`` section (what ``modinfo -F depends`` prints)."""
    modinfo = _elf_sections(ko.read_bytes(), ko.name).get(".modinfo")
    if modinfo is None:
        raise VmSetupError(f"{ko.name} has no .modinfo section")
    for entry in modinfo.split(b"\0"):
        if entry.startswith(b"depends="):
            return [_norm(d) for d in entry[len(b"depends=") :].decode().split(",") if d]
    return []


def _norm(module: str) -> str:
    """Module names treat - and _ alike (vcan's depends says can-dev, the file is can-dev.ko, the name can_dev)."""
    return module.replace("-", "_")


def _module_order(modules_root: Path, wanted: Sequence[str]) -> list[Path]:
    """``wanted`` and everything they depend on, as .ko paths, each after its dependencies."""
    by_name = {_norm(ko.name.removesuffix(".ko")): ko for ko in modules_root.rglob("*.ko")}
    order: list[Path] = []
    seen: set[str] = set()

    def visit(name: str, chain: tuple[str, ...]) -> None:
        if name in seen:
            return
        if name in chain:
            raise VmSetupError(f"module dependency cycle: {' -> '.join((*chain, name))}")
        ko = by_name.get(name)
        if ko is None:
            raise VmSetupError(f"kernel module {name} not found under {modules_root} (needed by {chain or 'canvm'})")
        for dep in _module_depends(ko):
            visit(dep, (*chain, name))
        seen.add(name)
        order.append(ko)

    for name in wanted:
        visit(_norm(name), ())
    return order


def _extract_vmlinux(bzimage: bytes) -> bytes | None:
    """The uncompressed ELF kernel inside a bzImage (the payload named by its boot header), or None if unknown."""
    if bzimage[0x202:0x206] != b"HdrS":
        return None
    setup_sects = bzimage[0x1F1] or 4
    payload_offset, payload_length = struct.unpack_from("<II", bzimage, 0x248)
    start = (setup_sects + 1) * 512 + payload_offset
    payload = bzimage[start : start + payload_length]
    out: bytes | None = None
    try:
        if payload.startswith(b"\xfd7zXZ\x00"):
            out = lzma.LZMADecompressor(format=lzma.FORMAT_XZ).decompress(payload)
        elif payload.startswith(b"\x1f\x8b"):
            out = zlib.decompressobj(wbits=31).decompress(payload)
        elif payload.startswith(b"\x28\xb5\x2f\xfd") and shutil.which("zstd"):
            done = subprocess.run(["zstd", "-dc"], check=False, input=payload, capture_output=True)
            out = done.stdout if done.returncode == 0 else None
    except (lzma.LZMAError, zlib.error):
        return None
    return out if out and out.startswith(b"\x7fELF") else None


def _has_pvh_note(vmlinux: bytes) -> bool:
    """Whether the ELF kernel has the Xen PVH entry note QEMU needs to boot it directly with ``-kernel``."""
    xen_elfnote_phys32_entry = 18
    for name, body in _elf_sections(vmlinux, "vmlinux").items():
        if not name.startswith(".note"):
            continue
        pos = 0
        while pos + 12 <= len(body):
            namesz, descsz, note_type = struct.unpack_from("<III", body, pos)
            owner = body[pos + 12 : pos + 12 + namesz]
            if owner.rstrip(b"\0") == b"Xen" and note_type == xen_elfnote_phys32_entry:
                return True
            pos += 12 + (namesz + 3) // 4 * 4 + (descsz + 3) // 4 * 4
    return False


def _cpio(entries: Sequence[tuple[str, int, bytes]]) -> bytes:
    """A newc cpio archive of (path, mode, data) entries; symlinks carry their target as data."""
    out = bytearray()
    for ino, (name, mode, data) in enumerate([*entries, ("TRAILER!!!", 0, b"")], start=1):
        encoded = name.encode() + b"\0"
        nlink = 2 if mode & 0o170000 == 0o040000 else 1
        fields = (ino, mode, 0, 0, nlink, 0, len(data), 0, 0, 0, 0, len(encoded), 0)
        out += b"070701" + b"".join(b"%08X" % f for f in fields) + encoded
        out += b"\0" * (-len(out) % 4) + data
        out += b"\0" * (-len(out) % 4)
    return bytes(out)


def _build_initramfs(busybox: Path, modules: Sequence[Path], into: Path) -> None:
    """Write the guest's initramfs (gzip level 1: it is read once per boot, and TCG inflates slowly)."""
    directory, regular, symlink = 0o040755, 0o100755, 0o120777
    entries: list[tuple[str, int, bytes]] = [
        (d, directory, b"") for d in ("bin", "dev", "proc", "sys", "lower", "rw", "newroot", "job", "modules")
    ]
    entries.append(("bin/busybox", regular, busybox.read_bytes()))
    entries += [(f"bin/{applet}", symlink, b"busybox") for applet in APPLETS]
    entries.append(("init", regular, INIT_SCRIPT.encode()))
    entries += [(f"modules/{ko.name}", 0o100644, ko.read_bytes()) for ko in modules]
    entries.append(("modules/order", 0o100644, "".join(f"{ko.name}\n" for ko in modules).encode()))
    tmp = into.with_suffix(".tmp")
    tmp.write_bytes(gzip.compress(_cpio(entries), compresslevel=6, mtime=0))
    tmp.replace(into)


def _download(root: Path, log: Log) -> dict[str, str]:
    """Fetch and unpack busybox-static and the bookworm kernel into ``root``; return what was used."""
    apt = AptDownloads(root / "apt", [SUITE], log)
    debs = apt.fetch([f"{BUSYBOX_PACKAGE}/{SUITE}", f"{KERNEL_META}/{SUITE}"])
    busybox_deb = next(d for d in debs if d.name.startswith(f"{BUSYBOX_PACKAGE}_"))
    meta_deb = next(d for d in debs if d.name.startswith(f"{KERNEL_META}_"))
    # The metapackage's Depends names the versioned image package, e.g. "linux-image-6.1.0-50-amd64 (= 6.1.176-1)".
    kernel_package = _deb_field(meta_deb, "Depends").split(",")[0].split("|")[0].split()[0]
    if not kernel_package.startswith("linux-image-"):
        raise VmSetupError(f"{KERNEL_META} depends on {kernel_package!r}, not a linux-image package")
    found = {
        "busybox": f"{BUSYBOX_PACKAGE} {_deb_field(busybox_deb, 'Version')}",
        "busybox_size": str(busybox_deb.stat().st_size),
    }
    with tempfile.TemporaryDirectory(dir=root) as scratch:
        unpacked = Path(scratch)
        extract_deb(busybox_deb, unpacked / "busybox")
        shutil.copy2(unpacked / "busybox" / "bin" / "busybox", root / "busybox")
        (kernel_deb,) = apt.fetch([f"{kernel_package}/{SUITE}"])
        found["kernel"] = f"{kernel_package} {_deb_field(kernel_deb, 'Version')}"
        found["kernel_size"] = str(kernel_deb.stat().st_size)
        log(f"qemu-tcg: unpacking {kernel_deb.name}")
        extract_deb(kernel_deb, unpacked / "kernel")
        (vmlinuz,) = (unpacked / "kernel" / "boot").glob("vmlinuz-*")
        shutil.copy2(vmlinuz, root / "bzImage")
        (modules_root,) = (unpacked / "kernel" / "lib" / "modules").iterdir()
        (root / "modules").mkdir(exist_ok=True)
        order = _module_order(modules_root, ROOT_MODULES)
        for ko in order:
            shutil.copy2(ko, root / "modules" / ko.name)
        (root / "modules" / "order").write_text("".join(f"{ko.name}\n" for ko in order))
    shutil.rmtree(root / "apt", ignore_errors=True)  # lists and .debs: ~120 MB not needed once unpacked
    return found


def _smoke(backend: QemuBackend, log: Log) -> str | None:
    """Boot once and open AF_CAN sockets on vcan0/vcan1 with this Python; None if that worked, else why not."""
    console = bytearray()
    job = Job.create(backend.jobs)
    try:
        job.write_script([sys.executable, "-c", SMOKE_PYTHON], Path("/"), guest_env({}, backend.name))
        status = backend.boot(job, SMOKE_TIMEOUT, log, console.extend)
    finally:
        job.remove()
    if status == 0:
        return None
    tail = " | ".join(console.decode(errors="replace").strip().splitlines()[-4:])
    return f"exit status {status}, console: {tail or '(nothing)'}"


def prepare(cache: Path, log: Log) -> QemuBackend:
    """Set up (or reuse) the QEMU/TCG guest under ``cache/"qemu"``; raise VmSetupError naming the failed step."""
    root = cache / "qemu"
    with locked(root / ".lock"):
        qemu = _find_qemu(log)
        stamp = root / "ready.json"
        info: dict[str, str] = {}
        with contextlib.suppress(OSError, ValueError):
            info = json.loads(stamp.read_text())
        complete = all((root / name).exists() for name in ("busybox", "bzImage", "modules/order"))
        if info.get("layout") != LAYOUT_VERSION or not complete:
            stamp.unlink(missing_ok=True)
            for stale in root.iterdir():  # a half-done or older set-up: start it afresh
                if stale.is_dir():
                    shutil.rmtree(stale)
                elif stale.name != ".lock":
                    stale.unlink()
            info = _download(root, log)
            vmlinux = _extract_vmlinux((root / "bzImage").read_bytes())
            if vmlinux is None:
                log("qemu-tcg: could not extract vmlinux from the bzImage; booting the bzImage (slower)")
            elif not _has_pvh_note(vmlinux):
                log("qemu-tcg: the extracted vmlinux has no PVH entry note; booting the bzImage (slower)")
            else:
                (root / "vmlinux").write_bytes(vmlinux)
            info["layout"] = LAYOUT_VERSION
            stamp.write_text(json.dumps(info, indent=1) + "\n")
            log(f"qemu-tcg: downloaded {info['kernel']}, {info['busybox']}")
        # The initramfs is named by its /init, so editing INIT_SCRIPT rebuilds it without downloading again.
        initramfs = root / f"initramfs-{hashlib.sha256(INIT_SCRIPT.encode()).hexdigest()[:12]}.cpio.gz"
        if not initramfs.exists():
            for old in root.glob("initramfs-*.cpio.gz"):
                old.unlink()
            order = (root / "modules" / "order").read_text().split()
            _build_initramfs(root / "busybox", [root / "modules" / name for name in order], initramfs)
        kernel = root / "vmlinux" if (root / "vmlinux").exists() else root / "bzImage"
        backend = QemuBackend(qemu, kernel, initramfs, cache / "jobs")
        # One smoke boot per kernel + initramfs, remembered in the stamp: it proves the PVH boot of vmlinux (else
        # falls back to the bzImage) and that AF_CAN works before any real command is run.
        smoked = f"{kernel.name} {initramfs.name}"
        if info.get("smoke") != smoked:
            log(f"qemu-tcg: smoke boot ({kernel.name})")
            problem = _smoke(backend, log)
            if problem and kernel.name == "vmlinux":
                log(f"qemu-tcg: booting vmlinux failed ({problem}); trying the bzImage (slower)")
                backend.kernel = root / "bzImage"
                second = _smoke(backend, log)
                if second is None:
                    (root / "vmlinux").unlink()
                problem = second and f"{second} (vmlinux too: {problem})"
            if problem:
                raise VmSetupError(f"smoke boot of {backend.kernel.name} with CAN failed: {problem}")
            info["smoke"] = f"{backend.kernel.name} {initramfs.name}"
            stamp.write_text(json.dumps(info, indent=1) + "\n")
        return backend


def _main(argv: Sequence[str]) -> int:
    """``python -m ci.canvm.qemu [--timeout S] -- cmd args...``: run one command in the guest, print timings."""
    from ci.canvm.common import cache_dir

    args = list(argv)
    timeout = 600.0
    if args[:1] == ["--timeout"]:
        timeout = float(args[1])
        args = args[2:]
    if args[:1] == ["--"]:
        args = args[1:]
    if not args:
        print("usage: python -m ci.canvm.qemu [--timeout S] -- cmd args...", file=sys.stderr)
        return 2

    def log(message: str) -> None:
        print(f"[canvm] {message}", file=sys.stderr, flush=True)

    started = time.monotonic()
    try:
        backend = prepare(cache_dir(), log)
    except VmSetupError as exc:
        log(f"set-up failed: {exc}")
        return 124  # as python -m ci.canvm: no VM could be set up
    log(f"prepared in {time.monotonic() - started:.1f} s ({backend.kernel.name})")
    started = time.monotonic()
    status = backend.run(args, Path.cwd(), {}, timeout, log)
    log(f"exit status {status}; boot + run took {time.monotonic() - started:.1f} s")
    return status


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
