"""Count heap allocations per control step at the allocator (malloc/calloc/realloc/memalign calls).

Run under the LD_PRELOAD counter built from ``tools/alloc_counter/alloc_counter.c`` with ``PYTHONMALLOC=malloc``
(so pymalloc's arenas do not hide small objects); :func:`run_probe` does both and returns the JSON this module
prints. Each figure is ``count(2N steps) - count(N steps)`` after a warm-up, which cancels the fixed cost of a
measured window (reading the counter, creating the loop's iterator), so it is exactly the allocations of N steps.

    python -m tools.alloc_probe [--steps N]        # builds the counter, reruns itself under it, prints JSON
"""

from __future__ import annotations

import argparse
import ctypes
import gc
import itertools
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

SOURCE = Path(__file__).parent / "alloc_counter" / "alloc_counter.c"


def build_counter(out_dir: Path) -> Path:
    """Compile the counter with gcc (or cc) into ``out_dir``; raises RuntimeError with the compiler's message."""
    cc = shutil.which("gcc") or shutil.which("cc")
    if cc is None:
        raise RuntimeError("no C compiler (gcc or cc) found to build the allocation counter")
    lib = out_dir / "alloc_counter.so"
    proc = subprocess.run(
        [cc, "-O2", "-shared", "-fPIC", "-o", str(lib), str(SOURCE), "-ldl"],
        capture_output=True,
        text=True,
        check=False,
    )
    if proc.returncode != 0:
        raise RuntimeError(f"building {SOURCE} failed:\n{proc.stderr}")
    return lib


def run_probe(
    steps: int = 4000, lib: Path | None = None, timeout: float = 300.0, vcan: str | None = None
) -> dict[str, Any]:
    """Run the probe in a child process under the counter and return its figures. With ``vcan`` (a SocketCAN
    channel such as vcan0) only the raw-socket probe runs, over two AF_CAN sockets on that channel."""
    args = ["--child", "--steps", str(steps)] + (["--vcan", vcan] if vcan else [])
    return counted_child("tools.alloc_probe", args, lib=lib, timeout=timeout)


def counted_child(module: str, args: list[str], lib: Path | None = None, timeout: float = 300.0) -> dict[str, Any]:
    """Run ``python -m MODULE ARGS`` under the allocation counter (LD_PRELOAD, the plain malloc allocator) and return
    the JSON of its last line of output."""
    with tempfile.TemporaryDirectory() as tmp:
        so = lib or build_counter(Path(tmp))
        env = dict(os.environ, PYTHONMALLOC="malloc", LD_PRELOAD=str(so), PYTHONHASHSEED="0")
        proc = subprocess.run(
            [sys.executable, "-m", module, *args],
            capture_output=True,
            text=True,
            env=env,
            timeout=timeout,
            check=False,
            cwd=Path(__file__).parent.parent,
        )
    if proc.returncode != 0:
        raise RuntimeError(f"allocation count of {module} failed ({proc.returncode}):\n{proc.stderr}")
    result: dict[str, Any] = json.loads(proc.stdout.strip().splitlines()[-1])
    return result


# --- the child side ---------------------------------------------------------------------------------------


def _counter() -> Callable[[], int]:
    lib = ctypes.CDLL(None)
    try:
        get = lib.alloc_counter_get
    except AttributeError:
        raise SystemExit("the allocation counter is not preloaded (run through run_probe)") from None
    get.restype = ctypes.c_uint64
    return get


def _per_window(get: Callable[[], int], window: Callable[[int], None], n: int) -> int:
    """Allocations of n steps: count(2n) - count(n), after one more window of n to settle the freelists."""
    n2 = 2 * n  # made before counting: an int above 256 is itself an allocation
    window(n)
    a = get()
    window(n)
    one = get() - a
    a = get()
    window(n2)
    two = get() - a
    return two - one


#: The shipped scenario whose reference is a waypoint file ([trajectory] kind = "file", ten models).
FILE_SCENARIO = "rounded-rectangle"
#: A scenario name with this suffix runs with the friction terms in its law (D83).
FRICTION_SUFFIX = "+friction"
#: The friction probes' scenarios, N = 1 and N = 10. The step's: the geared robot's (their projection box on, so the
#: 7-entry clip runs too); the tick's: the paper's (the ideal profile: the geared profile's plant and drive emulation
#: allocate per tick themselves, without friction in the law as with it).
FRICTION_STEP_SCENARIOS = {1: "geared-adaptive+friction", 10: "geared-multi+friction"}
#: The step's without a projection box (the paper's scenarios): FrictionModelBank's one pass without the clip.
FRICTION_STEP_NOBOX_SCENARIOS = {1: "paper-single+friction", 10: "paper-multi+friction"}
FRICTION_TICK_SCENARIOS = {1: "paper-single+friction", 10: "paper-multi+friction"}
#: A scenario name with this suffix runs with time-aligned odometry ([controller.odometry] align = true, D91), to the
#: later receive time; ``+aligned-tick``: to the tick's start (instant = "tick").
ALIGNED_SUFFIX = "+aligned"


def _scenario(models: int, name: str | None = None) -> Any:
    """The paper's scenario with ``models`` models, or ``name``; ``NAME+friction``: that scenario with the friction
    terms in its law (:func:`tools.friction_hil.with_friction`: theta of 7, the projection box of 7 if it has one)."""
    from hil.scenario import load_scenario, load_scenario_data, scenario_from_dict

    if name is not None and ALIGNED_SUFFIX in name:
        base, _, rest = name.partition(ALIGNED_SUFFIX)
        data = load_scenario_data(base)
        data["controller"]["odometry"] = {"align": True, "instant": "tick" if rest == "-tick" else "feedback"}
        return scenario_from_dict(data, f"{name}.toml")
    if name is not None and name.endswith(FRICTION_SUFFIX):
        from tools.friction_hil import with_friction

        return with_friction(name.removesuffix(FRICTION_SUFFIX))
    return load_scenario(name or ("paper-single" if models == 1 else "paper-multi"))


def _probe_step(get: Callable[[], int], models: int, steps: int, name: str | None = None) -> int:
    """Controller.step alone, replaying feedback recorded from a closed-loop run (of scenario ``name``, by default
    the paper's with ``models`` models)."""
    from hil.plant import DiffDrivePlant
    from wmr_rt.config.trajectory import make_trajectory
    from wmr_rt.law.controller import Controller

    sc = _scenario(models, name)
    r, init, h = sc.robot, sc.initial, sc.controller.period
    plant = DiffDrivePlant(sc.theta_true, r.r, r.b, r.a)
    plant.reset(init.x, init.y, init.heading)
    rec = Controller(r, sc.controller, make_trajectory(sc.trajectory))
    rec.activate(init.x, init.y, init.heading, 0.0, 0.0)
    warm = 3000
    feed = []
    for k in range(warm + 3 * steps):
        row = (k * h, plant.theta_right, plant.theta_left, plant.w_right, plant.w_left)
        feed.append(row)
        rec.step(*row)
        plant.step(rec.tau_right, rec.tau_left, h)
    ctrl = Controller(r, sc.controller, make_trajectory(sc.trajectory))
    ctrl.activate(init.x, init.y, init.heading, 0.0, 0.0)
    step = ctrl.step
    source = iter(feed)

    def window(n: int) -> None:
        for t, a1, a2, w1, w2 in itertools.islice(source, n):
            step(t, a1, a2, w1, w2)

    window(warm)
    return _per_window(get, window, steps)


def _probe_trajectory_file(get: Callable[[], int], steps: int, start: float = 20.0) -> int:
    """The waypoint file's ``eval_into`` alone at the control rate from ``start`` [s] on: crossing its knots (the
    segment cursor, past segment 256 where a computed int would be allocated) and into the hold after its end."""
    from wmr_rt.config.trajectory import make_trajectory

    sc = _scenario(10, FILE_SCENARIO)
    traj = make_trajectory(sc.trajectory)
    h = sc.controller.period
    ev = traj.eval_into
    out = [0.0] * 6
    t = [start]
    ev(start, out)  # the jump to start (a bisection) happens before counting

    def window(n: int) -> None:
        tt = t[0]
        for _ in itertools.repeat(None, n):
            ev(tt, out)
            tt += h
        t[0] = tt

    window(3000)
    return _per_window(get, window, steps)


def _probe_live_reference(get: Callable[[], int], steps: int, mode: str = "velocity") -> int:
    """The live reference's ``eval_into`` at the control rate while packets arrive (50 Hz) and stop (stale: the
    controlled stop to rest), in turn. The receiver's side is not the step's: the probe publishes into the seqlock as
    the receiver thread does, with floats that exist already."""
    from wmr_rt.path.live_reference import LiveReference

    ref = LiveReference(mode, timeout=0.2, max_accel=1.0)
    ref.start(0.0, 0.0, 0.0, 0.3)
    slot = ref._slot
    values = (0.3, 0.5, 0.0, 0.0, 0.0, 0.0) if mode == "velocity" else (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    h = 0.001
    out = [0.0] * 6
    state = [0.0, 0.0]  # loop time, step count

    def window(n: int) -> None:
        t, k = state
        for _ in itertools.repeat(None, n):
            if k % 20.0 == 0.0 and k % 1500.0 < 1000.0:  # 1 s of a 50 Hz stream, then 0.5 s without
                slot[0] += 1.0
                slot[2] += 1.0
                slot[3], slot[4], slot[5], slot[6], slot[7], slot[8] = values
                slot[0] += 1.0
            ref.eval_into(t, out)
            t += h
            k += 1.0
        state[0], state[1] = t, k

    window(3000)
    return _per_window(get, window, steps)


def _probe_rig(
    get: Callable[[], int], models: int, steps: int, telemetry: bool = False, name: str | None = None
) -> int:
    """The whole tick over frames: feedback decode, step, torque encode, plus the plant and drive emulation; with
    ``telemetry``, also every step's record and frames copied into the flight recorder's rings."""
    from hil.rig import LoopbackRig
    from wmr_rt.flightlog.producer.telemetry import TelemetrySource

    rig = LoopbackRig(_scenario(models, name))
    if telemetry:
        rig.loop.telemetry = TelemetrySource(rig.controller, capacity=8 * (3000 + 4 * steps))
    h = rig.h
    tick = rig.tick
    t = [0.0]

    def window(n: int) -> None:
        tt = t[0]
        for _ in itertools.repeat(None, n):
            tick(tt)
            tt += h
        t[0] = tt

    window(3000)
    return _per_window(get, window, steps)


def _served_ticks(get: Callable[[], int], rig: Any, steps: int, warmup: int) -> int:
    """The allocations of ``steps`` ticks of a rig whose emulated drives answer between ticks (``rig.serve(t)``:
    :class:`hil.ascii_rig.AsciiLoopRig`, :class:`hil.cia402_rig.Cia402LoopRig`): only ``rig.loop.tick`` is counted,
    the drives' emulation runs outside the counted span; the span's own cost (the counter's read, its int) is
    measured around a no-op and taken out. ``warmup`` ticks first; 10 ticks after the no-op ones take what those left
    unread."""
    h = rig.h
    serve = rig.serve
    t = [0.0]

    def noop(_t: float) -> int:
        return 0

    def counted(fn: Callable[[float], int], n: int) -> int:
        tt = t[0]
        total = 0
        for _ in itertools.repeat(None, n):
            serve(tt)
            a = get()
            fn(tt)
            total += get() - a
            tt += h
        t[0] = tt
        return total

    tick = rig.loop.tick
    counted(tick, warmup)
    overhead = counted(noop, steps)
    counted(tick, 10)  # the replies (TPDOs) the no-op ticks left unread
    return counted(tick, steps) - overhead


def _probe_ascii(get: Callable[[], int], steps: int, name: str | None = None, telemetry: bool = False) -> int:
    """The ASCII family's tick over a pty (:class:`hil.ascii_rig.AsciiLoopRig`): reading and parsing the board's
    replies, the 10-model step, formatting and writing the command and request lines (``name`` = the paper-hybrid
    scenario: ``v`` lines with the bank's feed-forward and the drives' torque estimate); with ``telemetry``, also
    every step's record and every serial line (the link's tap) copied into the flight recorder's rings. Only the
    tick is counted: the emulated board (its line handling and replies are Python strings) runs between ticks,
    outside the counted span; the span's own cost (the counter's read, its int) is measured around a no-op and
    taken out."""
    from hil.ascii_rig import AsciiLoopRig
    from wmr_rt.flightlog.producer.telemetry import TelemetrySource

    rig = AsciiLoopRig(_scenario(10, name))
    if telemetry:
        src = TelemetrySource(rig.controller, capacity=8 * (3000 + 4 * steps))
        rig.loop.telemetry = src
        rig.link.set_tap(src.serial_tap)
    allocations = _served_ticks(get, rig, steps, warmup=3000)
    drive = rig.drive
    if telemetry and src.serial.written < 3 * steps:  # each tick: its write of commands and requests, two replies
        raise RuntimeError(f"the ASCII probe's tap took {src.serial.written:g} serial records in {steps} ticks")
    if rig.loop.status != 0 or (
        rig.controller.hybrid and (drive.right.motor_ff == 0.0 or drive.right.torque_target == 0.0)
    ):
        raise RuntimeError(
            f"the ASCII probe did not run its paths: status {rig.loop.status}, feed-forward {drive.right.motor_ff},"
            f" torque estimate {drive.right.torque_target}"
        )
    rig.close()
    return allocations


def _probe_cia402(get: Callable[[], int], steps: int, name: str | None = None, dual: bool = True) -> int:
    """The CiA 402 family's tick over the in-process pair (:class:`hil.cia402_rig.Cia402LoopRig`): the TPDOs decoded
    byte by byte, the 10-model step, the RPDOs packed, the SYNC and every ``heartbeat_ms`` the master's heartbeat
    sent (``dual``: one dual-axis node, else two single-axis nodes; ``name`` = paper-hybrid: CSV with the torque
    offset). The emulated nodes (canopen's LocalNode) run between ticks, outside the counted span; the span's own
    cost is measured around a no-op and taken out."""
    from hil.cia402_rig import Cia402LoopRig

    rig = Cia402LoopRig(_scenario(10, name), dual=dual)
    # The warm-up meets every (ring slot, frame length) pair of the in-process pair's 256 slots: the frames' lengths
    # repeat every 20 ticks (the heartbeats), 61 to 82 frames, which walk all slots within 5120 ticks.
    allocations = _served_ticks(get, rig, steps, warmup=6000)
    drive = rig.drive
    if (
        rig.loop.status != 0
        or drive.right.received < steps
        or (rig.controller.hybrid and (drive.right.motor_ff == 0.0 or drive.right.torque_target == 0.0))
    ):
        raise RuntimeError(
            f"the CiA 402 probe did not run its paths: status {rig.loop.status}, feedback {drive.right.received},"
            f" feed-forward {drive.right.motor_ff}, torque actual {drive.right.torque_target}"
        )
    rig.close()
    return allocations


def _probe_rig_faults(get: Callable[[], int], steps: int) -> int:
    """The tick while its input is faulty: missed, doubled, NaN, out-of-range and wrong-DLC encoder estimates and
    clamping drives' Get_Torques reports, in a repeating pattern that never lets feedback go stale."""
    from hil.rig import LoopbackRig
    from wmr_rt.drive.odrive_can import ENCODER_ESTIMATES, GET_TORQUES_06, Cmd

    rig = LoopbackRig(_scenario(10))
    rig.drive.torque_reports = True
    io = rig.io
    plant = rig.plant
    right, left = rig.right, rig.left
    enc, torques = int(Cmd.GET_ENCODER_ESTIMATES), int(Cmd.GET_TORQUES)
    pack_enc, pack_torques = ENCODER_ESTIMATES.pack_into, GET_TORQUES_06.pack_into
    nan, huge = float("nan"), 1e9
    # 0 clean, 1 right missing, 2 left doubled, 3 right NaN, 4 right out of range, 5 right wrong DLC,
    # 6 right's drive reports a clamped setpoint.
    pattern = [0, 1, 0, 2, 3, 0, 4, 0, 5, 6, 0, 1, 2, 0, 6, 3]
    h = rig.h
    t = [0.0]

    def window(n: int) -> None:
        tt = t[0]
        for action in itertools.islice(itertools.cycle(pattern), n):
            rig.advance_plant(tt)
            if action == 1:
                left.publish(plant.theta_left, plant.w_left)
            elif action == 3:
                pack_enc(io.inject(right.node_id, enc, 8), 0, nan, 0.0)
                left.publish(plant.theta_left, plant.w_left)
            elif action == 4:
                pack_enc(io.inject(right.node_id, enc, 8), 0, 0.0, huge)
                left.publish(plant.theta_left, plant.w_left)
            elif action == 5:
                io.inject(right.node_id, enc, 6)
                left.publish(plant.theta_left, plant.w_left)
            else:
                rig.publish_feedback()
                if action == 2:
                    left.publish(plant.theta_left, plant.w_left)
                elif action == 6:
                    pack_torques(io.inject(right.node_id, torques, 8), 0, 0.0, 0.0)
            rig.loop.tick(tt)
            tt += h
        t[0] = tt

    window(3000)
    result = _per_window(get, window, steps)
    c = rig.loop.counters()
    if rig.loop.status != 0 or not all(c[k] > 0 for k in ("missed_feedback", "extra_feedback", "nonfinite")):
        raise RuntimeError(f"the faulty-input probe did not exercise the fault paths: {rig.loop.status}, {c}")
    if not all(c[k] > 0 for k in ("out_of_range", "bad_dlc", "drive_clamped")):
        raise RuntimeError(f"the faulty-input probe did not exercise the fault paths: {c}")
    return result


#: The shipped scenario of the velocity-mode baseline ([controller] kind = "velocity").
VELOCITY_SCENARIO = "paper-velocity"
#: The shipped scenario of the hybrid kind ([controller] kind = "hybrid": Set_Input_Vel with the bank's feed-forward).
HYBRID_SCENARIO = "paper-hybrid"


class _IdealVelocityDrive:
    """A drive in velocity mode for the probe: reports its motor (encoder estimates and a Get_Torques), and turns the
    last Set_Input_Vel into a motor torque (a P law at the control period, plus the frame's torque feedforward).
    Allocation-free, as the rig's drives."""

    def __init__(self, cfg: Any, io: Any, gain: float) -> None:
        import math

        from wmr_rt.drive.odrive_can import ENCODER_ESTIMATES, GET_TORQUES_06, INPUT_VEL, Cmd, arbitration_id

        self._unpack_vel = INPUT_VEL.unpack_from  # bound once: no import or attribute chain per tick
        self._pack_enc = ENCODER_ESTIMATES.pack_into
        self._pack_torques = GET_TORQUES_06.pack_into
        self._enc = int(Cmd.GET_ENCODER_ESTIMATES)
        self._torques = int(Cmd.GET_TORQUES)
        self.node_id = cfg.node_id
        self.to_motor_turns = cfg.direction * cfg.gear_ratio / (2.0 * math.pi)  # wheel rad -> motor turns
        self.to_wheel_torque = cfg.direction * cfg.gear_ratio  # motor N m -> wheel N m
        self.cmd_slot = io.sent(arbitration_id(cfg.node_id, Cmd.SET_INPUT_VEL))
        self.io = io
        self.gain = gain  # [N m per motor turn/s]
        self.torque = 0.0  # [N m at the motor]

    def publish(self, wheel_angle: float, wheel_speed: float) -> None:
        k = self.to_motor_turns
        speed = k * wheel_speed
        vel, ff = self._unpack_vel(self.cmd_slot.data)
        torque = ff + self.gain * (vel - speed)
        self.torque = torque
        io = self.io
        self._pack_enc(io.inject(self.node_id, self._enc, 8), 0, k * wheel_angle, speed)
        self._pack_torques(io.inject(self.node_id, self._torques, 8), 0, torque, torque)


def _probe_rig_velocity(
    get: Callable[[], int],
    steps: int,
    telemetry: bool = False,
    name: str = VELOCITY_SCENARIO,
    torque_reports: bool = True,
) -> int:
    """Velocity mode (``[controller] kind = "velocity"``, the paper-velocity scenario): the tick over frames with the
    step's wheel speed setpoints encoded as Set_Input_Vel and the drives' Get_Torques decoded into the step's torques,
    plus the plant under an ideal velocity drive; with ``telemetry``, every step's record into the recorder's rings.
    ``name`` = the paper-hybrid scenario: ``kind = "hybrid"``, the bank's feed-forward in the frames and the drives'
    torques to its identification filter; without ``torque_reports`` (0.5) those torques are the drive I/O's
    estimate (``DriveIO.estimate_drive_torques``)."""
    from hil.loopback_io import LoopbackIO
    from hil.plant import DiffDrivePlant
    from wmr_rt.config.trajectory import make_trajectory
    from wmr_rt.drive.wheels import DriveIO
    from wmr_rt.flightlog.producer.telemetry import TelemetrySource
    from wmr_rt.law.controller import Controller
    from wmr_rt.loop.control_loop import ControlLoop

    sc = _scenario(1, name)
    robot, init, h = sc.robot, sc.initial, sc.controller.period
    plant = DiffDrivePlant(sc.theta_true, robot.r, robot.b, robot.a)
    plant.reset(init.x, init.y, init.heading)
    io = LoopbackIO()
    ctrl = Controller(robot, sc.controller, make_trajectory(sc.trajectory))
    drive = DriveIO(io, sc.wheels.right, sc.wheels.left, torque_reports=torque_reports, velocity=sc.controller.velocity)
    loop = ControlLoop(ctrl, drive)
    if telemetry:
        loop.telemetry = TelemetrySource(ctrl, capacity=8 * (3000 + 4 * steps))
    right = _IdealVelocityDrive(sc.wheels.right, io, 50.0)
    left = _IdealVelocityDrive(sc.wheels.left, io, 50.0)
    right.publish(plant.theta_right, plant.w_right)
    left.publish(plant.theta_left, plant.w_left)
    io.poll(loop.on_frame)
    loop.activate(init.x, init.y, init.heading)
    substeps = sc.sim.plant_substeps
    t = [0.0]

    def window(n: int) -> None:
        tt = t[0]
        for _ in itertools.repeat(None, n):
            plant.step(right.torque * right.to_wheel_torque, left.torque * left.to_wheel_torque, h, substeps)
            right.publish(plant.theta_right, plant.w_right)
            left.publish(plant.theta_left, plant.w_left)
            loop.tick(tt)
            tt += h
        t[0] = tt

    window(3000)
    result = _per_window(get, window, steps)
    if loop.status != 0 or ctrl.tau_right == 0.0 or drive.right.motor_vel == 0.0:
        raise RuntimeError(f"the velocity-mode probe did not run its paths: status {loop.status}, {loop.counters()}")
    bank = ctrl.bank
    if ctrl.hybrid and (drive.right.motor_ff == 0.0 or drive.right.torque_target == 0.0 or bank.tau_w_applied == 0.0):
        raise RuntimeError(
            f"the hybrid probe did not run its feed-forward and torques: {drive.right.motor_ff},"
            f" {drive.right.torque_target}, {bank.tau_w_applied}"
        )
    return result


def _probe_scheduler(get: Callable[[], int], models: int, steps: int, name: str | None = None) -> int:
    """The fixed-rate scheduler (simulated clock) running the rig: loop, accounting and tick together."""
    from hil.rig import LoopbackRig
    from wmr_rt.loop.scheduler import FixedRateScheduler, SimulatedClock

    rig = LoopbackRig(_scenario(models, name))
    clock = SimulatedClock()
    sched = FixedRateScheduler(rig.h, clock=clock.monotonic, sleep=clock.sleep, stats_capacity=1 << 16)
    tick = rig.tick
    run = sched.run

    def window(n: int) -> None:
        run(tick, float(n))

    window(3000)
    return _per_window(get, window, steps)


def _probe_scheduler_feedback(get: Callable[[], int], models: int, steps: int, phase: float = 0.3) -> int:
    """``[loop] tick_on = "feedback"`` (decision D85): the scheduler's feedback wait and the tick, through
    :meth:`ControlLoop.run`, in simulated time. The rig's drives publish their estimates at ``phase`` of each period
    (from the sleep, as time passes them), so the grid moves onto the feedback and the wait (on a bus that cannot
    block: a sleep to the fallback, then a poll) completes each cycle."""
    from hil.rig import LoopbackRig
    from wmr_rt.loop.scheduler import FixedRateScheduler, SimulatedClock

    rig = LoopbackRig(_scenario(models))
    h = rig.h
    clock = SimulatedClock()
    due = [phase * h]
    advance_plant = rig.advance_plant
    publish = rig.publish_feedback

    def sleep(dt: float) -> None:
        clock.sleep(dt)
        while clock.now >= due[0]:
            advance_plant(due[0])
            publish()
            due[0] += h

    sched = FixedRateScheduler(
        h, clock=clock.monotonic, sleep=sleep, stats_capacity=1 << 16, tick_on="feedback", margin=0.25 * h
    )
    loop = rig.loop
    run = loop.run

    def window(n: int) -> None:
        run(sched, float(n))

    window(3000)
    result = _per_window(get, window, steps)
    st = sched.stats
    if loop.status != 0 or st.fallbacks >= st.ticks / 2 or loop.counters()["missed_feedback"] > st.ticks / 2:
        raise RuntimeError(f"the feedback-wait probe did not run on feedback: {loop.status}, {st.fallbacks}")
    return result


def _probe_raw_socket_wait(get: Callable[[], int], frames: int) -> int:
    """RawCanIO's feedback wait (D85) over a datagram socket pair: a wait that times out (the lock's timed acquire),
    then one woken by the receiver thread's publish of a frame sent meanwhile, and the poll that delivers it."""
    import time

    from wmr_rt.drive.frame_io import RawCanIO

    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    io_a, io_b = RawCanIO(a), RawCanIO(b)
    slot = io_a.tx_slot(0x009, 8)
    clock = time.monotonic
    wait = io_b.wait
    poll = io_b.poll

    def handler(node: int, cmd: int, data: object, dlc: int) -> int:
        return 0

    def window(n: int) -> None:
        for _ in itertools.repeat(None, n):
            wait(clock() + 20e-6)  # nothing comes: the timed acquire expires
            io_a.send(slot)
            while not wait(clock() + 0.1):
                pass
            while poll(handler) == 0:
                time.sleep(0)

    window(200)
    result = _per_window(get, window, frames)
    io_a.close()
    io_b.close()
    return result


def _probe_serial_wait(get: Callable[[], int], replies: int) -> int:
    """SerialLink's feedback wait (D85) over a raw pty: a wait that times out (poll(2) answers an empty list), then
    one woken by a reply written meanwhile (poll's one-entry list), and the read that takes it."""
    import time
    import tty

    from wmr_rt.drive.ascii_drive import SerialLink

    master, slave = os.openpty()
    tty.setraw(slave)
    link = SerialLink(slave, "serial:probe")
    reply = b"1.000000 2.000000*51\r\n"
    buf = bytearray(256)
    clock = time.monotonic
    wait = link.wait
    read = link.read

    def window(n: int) -> None:
        for _ in itertools.repeat(None, n):
            wait(clock() + 20e-6)  # nothing comes: poll's timeout expires
            os.write(master, reply)
            while not wait(clock() + 0.1):
                pass
            read(buf)

    window(200)
    result = _per_window(get, window, replies)
    link.close()
    os.close(slave)
    os.close(master)
    return result


def _probe_raw_socket(get: Callable[[], int], frames: int, vcan: str | None = None) -> int:
    """RawCanIO over a datagram socket pair, or two AF_CAN sockets on ``vcan``: one send and one delivered
    receive per frame."""
    import time

    from wmr_rt.drive.frame_io import RawCanIO

    if vcan:
        io_a, io_b = RawCanIO.open(vcan), RawCanIO.open(vcan)
    else:
        a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
        io_a, io_b = RawCanIO(a), RawCanIO(b)
    slot = io_a.tx_slot(0x009, 8)
    seen = [0]

    def handler(node: int, cmd: int, data: object, dlc: int) -> int:
        seen[0] += 0  # touch without allocating
        return 0

    def window(n: int) -> None:
        for _ in itertools.repeat(None, n):
            io_a.send(slot)
            while io_b.poll(handler) == 0:
                time.sleep(0)

    window(200)
    result = _per_window(get, window, frames)
    io_a.close()
    io_b.close()
    return result


def _probe_python_can(get: Callable[[], int], frames: int) -> dict[str, float]:
    """python-can's virtual bus: allocations per send and per receive of one frame."""
    import can

    from wmr_rt.drive.frame_io import PythonCanIO

    tx = can.Bus(interface="virtual", channel="alloc-probe", receive_own_messages=False)
    rx = can.Bus(interface="virtual", channel="alloc-probe")
    io_tx = PythonCanIO(tx)
    io_rx = PythonCanIO(rx)
    slot = io_tx.tx_slot(0x009, 8)

    def handler(node: int, cmd: int, data: object, dlc: int) -> int:
        return 0

    def sends(n: int) -> None:
        for _ in itertools.repeat(None, n):
            io_tx.send(slot)

    def recvs(n: int) -> None:
        for _ in itertools.repeat(None, n):
            io_rx.poll(handler)

    # Alternate sends and receives so that queues stay short; measure each half separately.
    send_total = 0
    recv_total = 0
    for _ in range(2):
        a = get()
        sends(frames)
        send_total += get() - a
        a = get()
        recvs(frames)
        recv_total += get() - a
    tx.shutdown()
    rx.shutdown()
    return {"send": send_total / (2 * frames), "recv": recv_total / (2 * frames)}


def child(steps: int) -> dict[str, Any]:
    """Every probe; returns the figures (allocations per window of ``steps`` steps, or per frame)."""
    get = _counter()
    gc_before = [s["collections"] for s in gc.get_stats()]
    out: dict[str, Any] = {"steps": steps}

    def allocating(n: int) -> None:  # the control: one list per step must be seen
        sink = None
        for _ in itertools.repeat(None, n):
            sink = [0.0, 1.0]
        del sink

    out["control_list_per_step"] = _per_window(get, allocating, steps)
    for models in (1, 10):
        out[f"step_N{models}"] = _probe_step(get, models, steps)
        out[f"tick_N{models}"] = _probe_rig(get, models, steps)
        out[f"tick_telemetry_N{models}"] = _probe_rig(get, models, steps, telemetry=True)
        out[f"scheduler_N{models}"] = _probe_scheduler(get, models, steps)
        out[f"scheduler_feedback_N{models}"] = _probe_scheduler_feedback(get, models, steps)
    for models in (1, 10):  # the friction terms in the law (D83)
        out[f"step_friction_N{models}"] = _probe_step(get, models, steps, FRICTION_STEP_SCENARIOS[models])
        out[f"step_friction_nobox_N{models}"] = _probe_step(get, models, steps, FRICTION_STEP_NOBOX_SCENARIOS[models])
        tick = FRICTION_TICK_SCENARIOS[models]
        out[f"tick_friction_N{models}"] = _probe_rig(get, models, steps, name=tick)
        out[f"tick_telemetry_friction_N{models}"] = _probe_rig(get, models, steps, telemetry=True, name=tick)
    # Time-aligned odometry (D91): both wheels' angles extrapolated to the later receive time, or the tick's start.
    out["tick_aligned_N10"] = _probe_rig(get, 10, steps, name="paper-multi+aligned")
    out["scheduler_aligned_tick_N10"] = _probe_scheduler(get, 10, steps, name="paper-multi+aligned-tick")
    out["tick_faulty_input_N10"] = _probe_rig_faults(get, steps)
    out["tick_velocity"] = _probe_rig_velocity(get, steps)
    out["tick_velocity_telemetry"] = _probe_rig_velocity(get, steps, telemetry=True)
    out["tick_hybrid"] = _probe_rig_velocity(get, steps, name=HYBRID_SCENARIO)
    out["tick_hybrid_telemetry"] = _probe_rig_velocity(get, steps, telemetry=True, name=HYBRID_SCENARIO)
    out["tick_hybrid_no_reports"] = _probe_rig_velocity(get, steps, name=HYBRID_SCENARIO, torque_reports=False)
    out["tick_ascii_N10"] = _probe_ascii(get, steps)
    out["tick_ascii_hybrid"] = _probe_ascii(get, steps, name=HYBRID_SCENARIO)
    out["tick_cia402_N10"] = _probe_cia402(get, steps)
    out["tick_cia402_single_N10"] = _probe_cia402(get, steps, dual=False)
    out["tick_cia402_hybrid"] = _probe_cia402(get, steps, name=HYBRID_SCENARIO)
    out["tick_ascii_N10_telemetry"] = _probe_ascii(get, steps, telemetry=True)
    out["step_file_trajectory"] = _probe_step(get, 10, steps, FILE_SCENARIO)
    out["tick_file_trajectory"] = _probe_rig(get, 10, steps, name=FILE_SCENARIO)
    out["eval_file_trajectory"] = _probe_trajectory_file(get, steps)
    out["eval_live_reference_velocity"] = _probe_live_reference(get, steps, "velocity")
    out["eval_live_reference_pose"] = _probe_live_reference(get, steps, "pose")
    out["raw_socket_per_frame"] = _probe_raw_socket(get, 2000) / 2000
    out["raw_socket_wait_per_frame"] = _probe_raw_socket_wait(get, 2000) / 2000
    out["serial_wait_per_reply"] = _probe_serial_wait(get, 2000) / 2000
    out["python_can_virtual_per_frame"] = _probe_python_can(get, 2000)
    out["gc_collections"] = [s["collections"] - b for s, b in zip(gc.get_stats(), gc_before, strict=True)]
    return out


def main() -> None:
    """Command line: build, rerun under the counter, print the figures."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--vcan", default=None, help="only the raw AF_CAN probe, on this SocketCAN channel (vcan0)")
    args = ap.parse_args()
    if args.child:
        if args.vcan:
            get = _counter()
            print(json.dumps({"raw_vcan_per_frame": _probe_raw_socket(get, 2000, args.vcan) / 2000}))
        else:
            print(json.dumps(child(args.steps)))
        return
    if args.vcan:
        res = run_probe(args.steps, vcan=args.vcan)
        print(f"raw AF_CAN send+recv on {args.vcan}: {res['raw_vcan_per_frame']:.2f} allocations per frame")
        return
    res = run_probe(args.steps)
    print(f"heap allocations (malloc/calloc/realloc calls) per {res['steps']} steps, after warm-up:")
    for key in (
        "step_N1",
        "step_N10",
        "tick_N1",
        "tick_N10",
        "tick_telemetry_N1",
        "tick_telemetry_N10",
        "scheduler_N1",
        "scheduler_N10",
        "scheduler_feedback_N1",
        "scheduler_feedback_N10",
        "step_friction_N1",
        "step_friction_N10",
        "step_friction_nobox_N1",
        "step_friction_nobox_N10",
        "tick_friction_N1",
        "tick_friction_N10",
        "tick_telemetry_friction_N1",
        "tick_telemetry_friction_N10",
        "tick_aligned_N10",
        "scheduler_aligned_tick_N10",
        "tick_faulty_input_N10",
        "tick_velocity",
        "tick_velocity_telemetry",
        "tick_hybrid",
        "tick_hybrid_telemetry",
        "tick_hybrid_no_reports",
        "tick_ascii_N10",
        "tick_ascii_hybrid",
        "tick_cia402_N10",
        "tick_cia402_single_N10",
        "tick_cia402_hybrid",
        "tick_ascii_N10_telemetry",
        "step_file_trajectory",
        "tick_file_trajectory",
        "eval_file_trajectory",
    ):
        print(f"  {key:<28}{res[key]:>6}")
    print(f"  raw socket send+recv per frame      {res['raw_socket_per_frame']:.2f}")
    print(f"  raw socket feedback wait per frame  {res['raw_socket_wait_per_frame']:.2f}")
    print(f"  serial feedback wait per reply      {res['serial_wait_per_reply']:.2f}  (select's one-entry list)")
    pc = res["python_can_virtual_per_frame"]
    print(f"  python-can virtual bus per frame    send {pc['send']:.2f}, recv {pc['recv']:.2f}")
    print(f"  gc collections during the probe     {res['gc_collections']}")


if __name__ == "__main__":
    main()
