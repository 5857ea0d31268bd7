"""The machine's checks: what the real-time set-up (:mod:`wmr_rt.loop.rt_setup`) needs from the kernel and the limits.

- ``rt priority``: SCHED_FIFO at the loop's priority (and its CAN receiver's, one above, for the raw interface)
  needs CAP_SYS_NICE or RLIMIT_RTPRIO at least that high;
- ``locked memory``: ``mlockall(MCL_CURRENT | MCL_FUTURE)`` needs CAP_IPC_LOCK or RLIMIT_MEMLOCK above the
  process's whole address space (the kernel compares its total mapped size, not its resident size, and with
  MCL_FUTURE every later mapping counts too);
- ``cpu isolation`` of the configured CPU (isolcpus, nohz_full), ``cpu governor`` of the loop's CPU,
  ``preemption`` (PREEMPT_RT or full preemption), ``clock source``, ``cpu_dma_latency``.

Each is a function of the files under a root and injected readers, returning a :class:`~wmr_rt.doctor.common.Check`.
"""

from __future__ import annotations

import gzip
import inspect
import os
import resource
import sys
from pathlib import Path

from wmr_rt.config.robot import LoopConfig, RobotConfig
from wmr_rt.doctor.common import (
    FAIL,
    LIMITS_FILE,
    PASS,
    WARN,
    AccessCheck,
    Check,
    RlimitReader,
    format_cpulist,
    kernel_cmdline,
    kernel_param_fix,
    mib,
    needs_config,
    online_cpus,
    parse_cpulist,
    proc_status,
    read_text,
    under,
)
from wmr_rt.drive.frame_io import RawCanIO
from wmr_rt.flightlog.producer.telemetry import TelemetrySource, shared_size
from wmr_rt.loop.rt_setup import io_priority

CAP_IPC_LOCK = 14
CAP_SYS_NICE = 23
#: glibc reserves this much address space for each thread's malloc arena (HEAP_MAX_SIZE: 64 MiB on 64-bit)
MALLOC_ARENA = 64 * 2**20 if sys.maxsize > 2**32 else 2**20
#: the stack glibc gives a thread when RLIMIT_STACK is unlimited
DEFAULT_STACK = 8 * 2**20
#: headroom on the estimate: the heap grows during a run (the loop's statistics, the log's buffers)
MEMLOCK_HEADROOM = 1.25


def _infinite(value: int) -> bool:
    return value == resource.RLIM_INFINITY or value < 0


def _capabilities(root: Path) -> tuple[int, int | None]:
    """(CapEff as a bit set, effective uid or None) of this process."""
    st = proc_status(root)
    try:
        caps = int(st.get("CapEff", "0"), 16)
    except ValueError:
        caps = 0
    uid_field = st.get("Uid", "").split()
    uid = int(uid_field[1]) if len(uid_field) > 1 and uid_field[1].isdigit() else None
    return caps, uid


def _who(uid: int | None, cap: str) -> str:
    return f"root with {cap}" if uid == 0 else cap


def rt_priorities(loop: LoopConfig, interface: str | None) -> dict[str, int]:
    """The SCHED_FIFO priorities a run asks for: the loop's, and its CAN receiver thread's on the raw interface
    (:func:`wmr_rt.loop.rt_setup.io_priority`: the only bus with a thread of its own)."""
    need = {"loop": loop.priority}
    if interface == "raw":
        need["CAN receiver"] = io_priority(loop.priority)
    return need


def check_rt_priority(
    loop: LoopConfig | None, interface: str | None, root: Path, getrlimit: RlimitReader = resource.getrlimit
) -> Check:
    """Permission for SCHED_FIFO at the priorities the run asks for. Without it ``--rt`` runs at normal priority
    (rt_setup warns and goes on): a fail when the config asks for real time, else a warning."""
    asked = loop is not None and loop.realtime
    lp = loop or LoopConfig()
    need = rt_priorities(lp, interface)
    top = max(need.values())
    what = ", ".join(f"{k} {v}" for k, v in need.items())
    caps, uid = _capabilities(root)
    if caps & (1 << CAP_SYS_NICE):
        return Check("rt priority", PASS, f"{_who(uid, 'CAP_SYS_NICE')}: SCHED_FIFO allowed ({what})")
    soft, hard = getrlimit(resource.RLIMIT_RTPRIO)
    if _infinite(soft) or soft >= top:
        return Check("rt priority", PASS, f"RLIMIT_RTPRIO {'unlimited' if _infinite(soft) else soft} >= {top} ({what})")
    level = FAIL if asked else WARN
    why = "[loop] realtime = true" if asked else "needed by wmr-rt run --rt or [loop] realtime = true"
    detail = (
        f"RLIMIT_RTPRIO {soft} (hard {'unlimited' if _infinite(hard) else hard}) < {top} and no CAP_SYS_NICE:"
        f" SCHED_FIFO ({what}) would be refused and the loop run at normal priority ({why})"
    )
    if _infinite(hard) or hard >= top:
        fix: tuple[str, ...] = (f"ulimit -r {top}   # in the shell that starts wmr-rt (the hard limit allows it)",)
    else:
        fix = (
            f'echo "$USER - rtprio 99" | sudo tee -a {LIMITS_FILE}   # then log in again',
            "sudo systemctl edit wmr-rt.service   # a systemd unit: [Service] LimitRTPRIO=99",
        )
    return Check("rt priority", level, detail, fix)


def memlock_need(cfg: RobotConfig | None, root: Path, getrlimit: RlimitReader) -> tuple[int, str] | None:
    """An estimate of the address space [bytes] ``mlockall`` must lock in a run, and how it was made; None when
    this process's size cannot be read.

    Measured, not guessed: this process's VmSize (the doctor has imported what ``wmr-rt run`` imports), plus what
    the run adds before and after the set-up: its threads (the flight recorder's watcher; the raw bus's receiver)
    with a stack and a malloc arena each, the shared telemetry buffer of the flight log, and a quarter more for
    the heap's growth.
    """
    vm = proc_status(root).get("VmSize", "").split()
    if not vm or not vm[0].isdigit():
        return None
    base = int(vm[0]) * 1024
    stack_soft = getrlimit(resource.RLIMIT_STACK)[0]
    stack = DEFAULT_STACK if _infinite(stack_soft) else stack_soft
    threads = [stack + MALLOC_ARENA]  # the flight recorder's watcher (a run logs unless --log none)
    if cfg is not None and cfg.bus.interface == "raw":
        threads.append(RawCanIO.STACK_SIZE + MALLOC_ARENA)
    telemetry = 0
    if cfg is not None:
        capacity = inspect.signature(TelemetrySource).parameters["capacity"].default
        models = cfg.controller.bank.models
        telemetry = shared_size(len(models), int(capacity), len(models[0]))  # theta of 3, 7 with friction
    total = int((base + sum(threads) + telemetry) * MEMLOCK_HEADROOM)
    how = (
        f"this process with the run's modules {mib(base)}, {len(threads)} thread(s) with stack and malloc arena"
        f" {mib(sum(threads))}" + (f", telemetry {mib(telemetry)}" if telemetry else "") + ", +25 % heap"
    )
    return total, how


def check_memlock(cfg: RobotConfig | None, root: Path, getrlimit: RlimitReader = resource.getrlimit) -> Check:
    """Enough locked memory for ``mlockall``: without it the set-up warns and the loop runs unlocked (a page
    fault can stall a tick)."""
    asked = cfg is not None and cfg.loop.realtime
    caps, uid = _capabilities(root)
    soft, hard = getrlimit(resource.RLIMIT_MEMLOCK)
    if caps & (1 << CAP_IPC_LOCK):
        return Check("locked memory", PASS, f"{_who(uid, 'CAP_IPC_LOCK')}: mlockall is not limited")
    if _infinite(soft):
        return Check("locked memory", PASS, "RLIMIT_MEMLOCK unlimited")
    est = memlock_need(cfg, root, getrlimit)
    if est is None:
        return Check(
            "locked memory",
            WARN,
            f"RLIMIT_MEMLOCK {mib(soft)}; this process's size is unreadable (/proc/self/status), the need unknown",
            (f'echo "$USER - memlock unlimited" | sudo tee -a {LIMITS_FILE}   # then log in again',),
        )
    need, how = est
    if soft >= need:
        return Check("locked memory", PASS, f"RLIMIT_MEMLOCK {mib(soft)} >= ~{mib(need)} ({how})")
    why = "[loop] realtime = true" if asked else "for wmr-rt run --rt"
    detail = (
        f"RLIMIT_MEMLOCK {mib(soft)} < ~{mib(need)} a run maps ({how}) and no CAP_IPC_LOCK: mlockall would be"
        f" refused ({why})"
    )
    if _infinite(hard) or hard >= need:
        lim = "unlimited" if _infinite(hard) else str(hard // 1024)
        fix: tuple[str, ...] = (f"ulimit -l {lim}   # in the shell that starts wmr-rt (the hard limit allows it)",)
    else:
        fix = (
            f'echo "$USER - memlock unlimited" | sudo tee -a {LIMITS_FILE}   # then log in again',
            "sudo systemctl edit wmr-rt.service   # a systemd unit: [Service] LimitMEMLOCK=infinity",
        )
    return Check("locked memory", FAIL if asked else WARN, detail, fix)


@needs_config("cpu isolation")
def check_cpu_isolation(loop: LoopConfig, source: str, root: Path) -> Check:
    """Whether the loop's CPU (``[loop] cpu``) is kept free of other tasks (isolcpus, nohz_full)."""
    online = online_cpus(root)
    isolated = parse_cpulist(read_text(under(root, "/sys/devices/system/cpu/isolated")))
    nohz_text = read_text(under(root, "/sys/devices/system/cpu/nohz_full"))
    nohz = parse_cpulist(nohz_text)
    note = "" if loop.realtime else "; pinned only under --rt or [loop] realtime = true"

    def params(cpu: int) -> str:
        return f"isolcpus={cpu}" + (f" nohz_full={cpu}" if nohz_text is not None else "")

    if loop.cpu < 0:
        if len(online) == 1:
            return Check("cpu isolation", PASS, "one CPU online: nothing to isolate the loop from")
        if isolated:
            cpu = min(isolated)
            return Check(
                "cpu isolation",
                WARN,
                f"[loop] cpu = -1: the loop is not pinned, though CPU {format_cpulist(isolated)} is isolated",
                (f"in {source}: [loop] cpu = {cpu}",),
            )
        cpu = max(online) if online else 1
        return Check(
            "cpu isolation",
            WARN,
            "[loop] cpu = -1: the loop is not pinned and no CPU is isolated: it shares every CPU with the system",
            (f"in {source}: [loop] cpu = {cpu}", kernel_param_fix(root, params(cpu))),
        )
    cpu = loop.cpu
    if online and cpu not in online:
        return Check(
            "cpu isolation",
            FAIL,
            f"[loop] cpu = {cpu} is not online (online: {format_cpulist(online)}): the affinity would be refused",
            (f"in {source}: [loop] cpu = {max(online)}",),
        )
    if cpu in isolated:
        tick = ", nohz_full" if cpu in nohz else ", not nohz_full (the tick still interrupts it)"
        return Check("cpu isolation", PASS, f"cpu {cpu} isolated{tick}{note}")
    others = f"isolated: {format_cpulist(isolated)}" if isolated else "no CPU isolated"
    return Check(
        "cpu isolation",
        WARN,
        f"cpu {cpu} not isolated ({others}): other tasks and interrupts share it{note}",
        (kernel_param_fix(root, params(cpu)),),
    )


def check_governor(cpu: int | None, root: Path) -> Check:
    """The CPU frequency governor of the loop's CPU (every online CPU when the loop is not pinned)."""
    online = online_cpus(root)
    cpus = [cpu] if cpu is not None and cpu >= 0 else sorted(online) or [0]
    governors = {c: read_text(under(root, f"/sys/devices/system/cpu/cpu{c}/cpufreq/scaling_governor")) for c in cpus}
    present = {c: g for c, g in governors.items() if g}
    where = f"cpu {cpus[0]}" if len(cpus) == 1 else f"CPUs {format_cpulist(cpus)}"
    if not present:
        return Check(
            "cpu governor", PASS, f"no cpufreq on {where}: the kernel does not scale its clock (a VM or fixed)"
        )
    slow = {c: g for c, g in present.items() if g != "performance"}
    if not slow:
        return Check("cpu governor", PASS, f"performance on {where}")
    by_governor: dict[str, list[int]] = {}
    for c, g in slow.items():
        by_governor.setdefault(g, []).append(c)
    found = "; ".join(f"{g} on cpu {format_cpulist(cs)}" for g, cs in sorted(by_governor.items()))
    target = f"cpu{cpus[0]}" if len(cpus) == 1 else "cpu*"
    return Check(
        "cpu governor",
        WARN,
        f"{found}: the clock ramps with load, so a tick's duration varies",
        (f"echo performance | sudo tee /sys/devices/system/cpu/{target}/cpufreq/scaling_governor",),
    )


def kernel_config(root: Path) -> dict[str, str]:
    """The kernel's build options (``/proc/config.gz``, else ``/boot/config-RELEASE``); empty when neither."""
    text = None
    gz = under(root, "/proc/config.gz")
    try:
        text = gzip.decompress(gz.read_bytes()).decode("utf-8", "replace")
    except (OSError, EOFError):
        release = read_text(under(root, "/proc/sys/kernel/osrelease"))
        if release:
            text = read_text(under(root, f"/boot/config-{release}"))
    options: dict[str, str] = {}
    for line in (text or "").splitlines():
        key, sep, value = line.partition("=")
        if sep and key.startswith("CONFIG_"):
            options[key] = value
    return options


_MODELS = {"none": "none", "voluntary": "voluntary", "full": "full", "lazy": "lazy"}


def preemption_model(root: Path) -> tuple[str, str]:
    """(model, how it is known): the model is ``rt``, ``full``, ``lazy``, ``voluntary``, ``none`` or ``unknown``."""
    if read_text(under(root, "/sys/kernel/realtime")) == "1":
        return "rt", "/sys/kernel/realtime = 1"
    version = read_text(under(root, "/proc/sys/kernel/version")) or ""
    tokens = version.split()
    if "PREEMPT_RT" in tokens or ("PREEMPT" in tokens and "RT" in tokens):
        return "rt", f"uname -v: {version}"
    config = kernel_config(root)
    if config.get("CONFIG_PREEMPT_RT") == "y":
        return "rt", "kernel config CONFIG_PREEMPT_RT=y"
    debug = read_text(under(root, "/sys/kernel/debug/sched/preempt"))
    if debug and "(" in debug:
        chosen = debug.split("(", 1)[1].split(")", 1)[0]
        if chosen in _MODELS:
            return chosen, f"/sys/kernel/debug/sched/preempt: {debug}"
    dynamic = "PREEMPT_DYNAMIC" in tokens or config.get("CONFIG_PREEMPT_DYNAMIC") == "y"
    if dynamic:
        for word in kernel_cmdline(root):
            if word.startswith("preempt=") and word[8:] in _MODELS:
                return word[8:], f"PREEMPT_DYNAMIC, kernel command line {word}"
        for option, model in (
            ("CONFIG_PREEMPT_NONE", "none"),
            ("CONFIG_PREEMPT_VOLUNTARY", "voluntary"),
            ("CONFIG_PREEMPT", "full"),
            ("CONFIG_PREEMPT_LAZY", "lazy"),
        ):
            if config.get(option) == "y":
                return model, f"PREEMPT_DYNAMIC with the build's default {option}=y, no preempt= at boot"
        return "unknown", "PREEMPT_DYNAMIC; the model chosen at boot is unreadable: no debugfs, no kernel config"
    if "PREEMPT" in tokens or config.get("CONFIG_PREEMPT") == "y":
        return "full", f"uname -v: {version}" if "PREEMPT" in tokens else "kernel config CONFIG_PREEMPT=y"
    if config.get("CONFIG_PREEMPT_VOLUNTARY") == "y":
        return "voluntary", "kernel config CONFIG_PREEMPT_VOLUNTARY=y"
    if config.get("CONFIG_PREEMPT_NONE") == "y":
        return "none", "kernel config CONFIG_PREEMPT_NONE=y"
    return "voluntary or none", f"uname -v has no PREEMPT: {version or 'unreadable'}"


def _rt_kernel_fix(root: Path) -> str:
    os_release = read_text(under(root, "/etc/os-release")) or ""
    ids = {line.split("=", 1)[1].strip('"') for line in os_release.splitlines() if line.startswith(("ID=", "ID_LIKE="))}
    ids = {w for v in ids for w in v.split()}
    if "ubuntu" in ids:
        return "sudo pro enable realtime-kernel && sudo reboot"
    machine = read_text(under(root, "/proc/sys/kernel/arch")) or os.uname().machine
    arch = {"x86_64": "amd64", "aarch64": "arm64", "armv7l": "armmp", "i686": "686"}.get(machine, "amd64")
    return f"sudo apt install linux-image-rt-{arch} && sudo reboot   # Debian's PREEMPT_RT kernel"


def check_preemption(root: Path) -> Check:
    """The kernel's preemption model: PREEMPT_RT or full preemption, else a warning (a wake-up of the loop can wait
    for a kernel path to finish: milliseconds under load)."""
    model, how = preemption_model(root)
    if model == "rt":
        return Check("preemption", PASS, f"PREEMPT_RT ({how})")
    if model == "full":
        return Check("preemption", PASS, f"full preemption, not PREEMPT_RT ({how})")
    if model == "lazy":
        return Check("preemption", PASS, f"lazy preemption: real-time tasks preempt at once, as under full ({how})")
    version = read_text(under(root, "/proc/sys/kernel/version")) or ""
    dynamic = "PREEMPT_DYNAMIC" in version.split() or "PREEMPT_DYNAMIC" in how
    fix = (kernel_param_fix(root, "preempt=full"),) if dynamic else ()
    return Check(
        "preemption",
        WARN,
        f"{model} preemption ({how}): a wake-up of the loop can wait for the kernel; PREEMPT_RT or full advised",
        (*fix, _rt_kernel_fix(root)),
    )


#: clock sources that make reading the time slow (µs per read) or timers coarse (a tick)
SLOW_CLOCKSOURCES = {
    "jiffies": "the timer tick: no high-resolution timers, sleeps round to 1/HZ",
    "refined-jiffies": "the timer tick: no high-resolution timers, sleeps round to 1/HZ",
    "acpi_pm": "the ACPI PM timer: about a microsecond per clock read",
    "hpet": "the HPET: about a microsecond per clock read",
    "pit": "the i8253 PIT: slow to read and coarse",
}
FAST_CLOCKSOURCES = ("tsc", "arch_sys_counter", "kvm-clock", "hyperv_clocksource_tsc_page", "riscv_clocksource")


def check_clocksource(root: Path) -> Check:
    """The kernel's clock source: every tick reads the clock several times and sleeps on its timers."""
    base = "/sys/devices/system/clocksource/clocksource0"
    current = read_text(under(root, f"{base}/current_clocksource"))
    if not current:
        return Check("clock source", WARN, f"{base}/current_clocksource unreadable", ("dmesg | grep -i clocksource",))
    available = (read_text(under(root, f"{base}/available_clocksource")) or "").split()
    if current not in SLOW_CLOCKSOURCES:
        known = "" if current in FAST_CLOCKSOURCES else " (not one doctor knows to be slow)"
        return Check("clock source", PASS, f"{current}{known}")
    better = [c for c in FAST_CLOCKSOURCES if c in available]
    if better:
        fix = (f"echo {better[0]} | sudo tee {base}/current_clocksource",)
    else:
        fix = ("dmesg | grep -i clocksource   # why no faster source is available (e.g. tsc marked unstable)",)
    return Check("clock source", WARN, f"{current}: {SLOW_CLOCKSOURCES[current]}", fix)


def check_dma_latency(root: Path, access: AccessCheck = os.access) -> Check:
    """``/dev/cpu_dma_latency``, which the set-up holds at 0 µs for the loop's life (no deep C-states)."""
    dev = under(root, "/dev/cpu_dma_latency")
    if not dev.exists():
        return Check("cpu_dma_latency", PASS, "absent: this kernel has no CPU latency QoS (the request is skipped)")
    if access(dev, os.W_OK):
        return Check("cpu_dma_latency", PASS, "writable: the loop holds it at 0 us (no deep C-states)")
    return Check(
        "cpu_dma_latency",
        WARN,
        "not writable by this user: deep C-states stay allowed (a wake-up can take tens of microseconds more)",
        (
            'echo \'KERNEL=="cpu_dma_latency", MODE="0666"\' | sudo tee /etc/udev/rules.d/99-cpu-dma-latency.rules'
            " && sudo udevadm control --reload && sudo udevadm trigger --name-match=cpu_dma_latency",
        ),
    )
