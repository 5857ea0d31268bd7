"""The plant emulator as its own process: two emulated ODrive axes and the plant, in real time.

    python -m hil.emulator_main --scenario paper-multi --slcan-pty [--summary FILE]
    python -m hil.emulator_main --scenario paper-multi --socketcan vcan0
    python -m hil.emulator_main --scenario paper-multi --socketcan vcan0 --lockstep vcan1 [--truth FILE.npy]

With ``--slcan-pty`` it prints ``SLCAN_PTY /dev/pts/N`` (the adapter a controller opens with python-can's
``slcan`` interface) and runs until SIGTERM or SIGINT; then it writes a JSON summary (true pose of Pa, axis
states and errors, frame counts) to ``--summary`` or stdout. With ``--lockstep SYNC_CHANNEL`` its time is the
controller's (see :mod:`hil.lockstep_sync`; the controller side is :func:`hil.hil_run.run_lockstep_remote`): it
prints ``LOCKSTEP vcan0 vcan1``, serves until the controller's FINISH, and can save the true pose of Pa at every
period as an (n, 4) array [t, x, y, phi] with ``--truth``.

The emulated drives are ODrives as odrivetool leaves them configured for torque control (their saved
configuration: TORQUE_CONTROL, PASSTHROUGH input; ``--control-mode``, ``--startup-closed-loop``), with the vendor's
defaults unless told otherwise: the watchdog off (axis.config.enable_watchdog = False), the heartbeat every
100 ms (heartbeat_msg_rate_ms). ``--robot ROBOT.toml`` configures them as that robot's configuration states:
its ``[drive] watchdog_timeout`` and ``protocol``, and encoder estimates at least twice per stale limit
(``[drive] stale_periods`` control periods). They answer discovery (Address 0x06), parameter access (RxSdo
0x04 / TxSdo 0x05, the endpoints of firmware_model/endpoints.py), Get_Iq, Get_Temperature, Get_Powers and
Get_Bus_Voltage_Current besides the control loop's messages (docs/odrive-can.md, "What the emulator answers").
"""

from __future__ import annotations

import argparse
import contextlib
import json
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from types import FrameType
from typing import Any

from hil.child import spawned_module
from hil.emulator import DriveEmulator, Emit, PythonCanPort, RealtimeEmulator
from hil.faults import KINDS, FaultInjector, FaultSpec, parse_fault
from hil.profiles import add_profile_argument, get_profile
from hil.scenario import Scenario, load_scenario, with_profile
from hil.slcan_server import SlcanPty
from wmr_rt.cli.args import duration_arg, nonnegative_seconds_arg
from wmr_rt.cli.outputs import OutputError, check_writable
from wmr_rt.config.loader import ConfigError
from wmr_rt.config.robot import load_robot_config
from wmr_rt.drive.odrive_can import ControlMode, Version


def spawned(
    *args: str, ready: str, new_session: bool = False, stderr: Any = subprocess.PIPE
) -> contextlib.AbstractContextManager[tuple[subprocess.Popen[str], str]]:
    """``python -m hil.emulator_main ARGS`` as a child process (:func:`hil.child.spawned_module`), once it has printed
    its ready line (``SLCAN_PTY /dev/pts/N``, ``SOCKETCAN vcan0``, ``LOCKSTEP ...``): yields the process and that
    line; at exit it is sent SIGTERM (SIGKILL after 10 s) and reaped. ``new_session``: its own process group (to kill
    it as a whole). ``stderr``: where its stderr goes (a file keeps what it said, e.g. a traceback, for a test's
    message)."""
    return spawned_module(
        "hil.emulator_main", *args, ready=ready, what="the emulator process", new_session=new_session, stderr=stderr
    )


PROG = "python -m hil.emulator_main"

#: Get_Encoder_Estimates' period over the slcan pty [s] unless told: python-can's slcan parses byte by byte through
#: pyserial (~70 us per frame here), so 500 frames/s per axis keep its receive cost near 7 % of a 1 ms period, and
#: a robot with wmr-rt's default stale limit (5 control periods of 1 ms) gets at least two estimates per limit.
SLCAN_ENCODER_PERIOD = 0.002
#: The heartbeat period [s]: ODrive's default heartbeat_msg_rate_ms (100).
HEARTBEAT_PERIOD = 0.1
#: The cyclic Get_Torques period [s] (0.6 only; torques_msg_rate_ms): the torque the drive applies, for the log.
TORQUES_PERIOD = 0.01
CONTROL_MODES = {"torque": int(ControlMode.TORQUE_CONTROL), "velocity": int(ControlMode.VELOCITY_CONTROL)}


class _HelpFormatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """The module's docstring as written, and every option's default in its help."""


@dataclass(frozen=True)
class Prepared:
    """The validated command line: everything a run needs, checked before a bus or a terminal is opened."""

    args: argparse.Namespace
    scenario: Scenario
    faults: tuple[FaultSpec, ...]
    version: Version
    watchdog: float
    encoder_period: float | None  # None: the transport's default (see build_parser)
    saved: dict[str, Any]


def build_parser() -> argparse.ArgumentParser:
    """The emulator's argument parser."""
    ap = argparse.ArgumentParser(prog=PROG, description=__doc__, formatter_class=_HelpFormatter)
    ap.add_argument("--scenario", default="paper-multi", help="a shipped scenario or a TOML file")
    add_profile_argument(ap)
    ap.add_argument(
        "--protocol",
        choices=("0.5", "0.6"),
        default=None,
        help="CAN Simple version (None: the profile's firmware, 0.6 on ideal, or --robot's)",
    )
    ap.add_argument(
        "--robot",
        metavar="ROBOT.toml",
        default=None,
        help="configure the drives as this robot configuration states: its [drive] watchdog_timeout and protocol, "
        "and an encoder period of at most half its stale limit ([drive] stale_periods x [controller] period)",
    )
    where = ap.add_mutually_exclusive_group(required=True)
    where.add_argument("--slcan-pty", action="store_true", help="present an slcan adapter on a pseudo-terminal")
    where.add_argument("--socketcan", metavar="CHANNEL", help="join a SocketCAN interface (vcan0)")
    ap.add_argument("--lockstep", metavar="SYNC_CHANNEL", help="lockstep: time from the controller on this channel")
    ap.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="KIND[:key=value,...]",
        help="inject a fault (repeatable, see hil.faults), e.g. silent:node=1,start=5; added to the scenario's; "
        "kinds: " + ", ".join(KINDS),
    )
    ap.add_argument("--truth", default=None, help="lockstep: save the true pose at every period here (.npy)")
    ap.add_argument("--summary", default=None, help="write the JSON summary here at exit (None: stdout)")
    ap.add_argument(
        "--watchdog",
        type=nonnegative_seconds_arg,
        default=None,
        help="axis watchdog timeout [s], 0: off (None: off, the vendor's default axis.config.enable_watchdog = "
        "False, watchdog_timeout 0; or --robot's [drive] watchdog_timeout)",
    )
    ap.add_argument(
        "--encoder-period",
        type=duration_arg,
        default=None,
        help=f"Get_Encoder_Estimates period [s] (None: the control period; {SLCAN_ENCODER_PERIOD * 1e3:g} ms with "
        "--slcan-pty: python-can's slcan parses byte by byte through pyserial, ~70 us per frame here; with "
        "--robot, at most half its stale limit)",
    )
    ap.add_argument("--heartbeat-period", type=duration_arg, default=HEARTBEAT_PERIOD, help="Heartbeat period [s]")
    ap.add_argument(
        "--torques-period",
        type=nonnegative_seconds_arg,
        default=TORQUES_PERIOD,
        help="cyclic Get_Torques period [s] (0.6), 0: off",
    )
    ap.add_argument(
        "--control-mode",
        choices=tuple(CONTROL_MODES),
        default="torque",
        help="the drives' saved controller.config.control_mode (input mode PASSTHROUGH)",
    )
    ap.add_argument(
        "--startup-closed-loop",
        action="store_true",
        help="the drives' saved axis.config.startup_closed_loop_control: closed loop at power-up",
    )
    ap.add_argument(
        "--check", action="store_true", help="validate the arguments, the scenario and the faults, then exit"
    )
    return ap


def prepare(argv: Sequence[str] | None = None) -> Prepared:
    """Parse and validate the command line (argparse errors exit 2; a bad scenario, fault or output path raises
    :class:`~wmr_rt.config.loader.ConfigError` / :class:`~wmr_rt.cli.outputs.OutputError`)."""
    ap = build_parser()
    args = ap.parse_args(argv)
    if args.lockstep and not args.socketcan:
        ap.error("--lockstep needs --socketcan CHANNEL (the control channel)")
    if args.truth and not args.lockstep:
        ap.error("--truth needs --lockstep (the true pose is saved at every lockstep period)")
    sc = with_profile(load_scenario(args.scenario), args.profile)
    faults = (*sc.faults, *(parse_fault(text) for text in args.fault))
    if args.truth:
        # np.save appends .npy to a name without it.
        check_writable(args.truth if args.truth.endswith(".npy") else f"{args.truth}.npy", "--truth file")
    if args.summary:
        check_writable(args.summary, "--summary file")
    # The drives' firmware: the hardware profile's (0.6 on the ideal one), unless --robot or --protocol say otherwise.
    protocol, watchdog, encoder = get_profile(sc.profile).firmware.value, 0.0, args.encoder_period
    if args.robot:
        robot = load_robot_config(args.robot)
        protocol, watchdog = robot.drive.can_version, robot.drive.watchdog_timeout
        if encoder is None:
            encoder = max(1, robot.drive.stale_periods // 2) * robot.controller.period
    if args.protocol is not None:
        protocol = args.protocol
    if args.watchdog is not None:
        watchdog = args.watchdog
    saved: dict[str, Any] = {
        "control_mode": CONTROL_MODES[args.control_mode],
        "startup_closed_loop_control": args.startup_closed_loop,
    }
    return Prepared(args, sc, faults, Version(protocol), watchdog, encoder, saved)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the emulator until told to stop. Bad input (an option, the scenario, a fault, an output path, a bus that
    cannot be opened) is one line ``python -m hil.emulator_main: error: ...`` and exit status 2."""
    try:
        prep = prepare(argv)
        if prep.args.check:
            return 0
        return _run(prep)
    except (ConfigError, OutputError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr, flush=True)
        return 2


def _open_error(what: str, exc: Exception) -> OutputError:
    return OutputError(f"cannot open {what}: {exc}")


def _drives(prep: Prepared, emit: Emit, encoder_period: float | None) -> DriveEmulator:
    """The plant and the two drives as the command line configures them."""
    args = prep.args
    return DriveEmulator(
        prep.scenario,
        emit,
        version=prep.version,
        watchdog_timeout=prep.watchdog,
        encoder_period=encoder_period,
        heartbeat_period=args.heartbeat_period,
        torques_period=args.torques_period,
        saved=prep.saved,
    )


def _run(prep: Prepared) -> int:
    args, faults = prep.args, prep.faults
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    if args.lockstep:
        return _lockstep(prep)
    if args.slcan_pty:
        try:
            pty = SlcanPty()
        except OSError as exc:
            raise _open_error("a pseudo-terminal", exc) from None
        enc = SLCAN_ENCODER_PERIOD if prep.encoder_period is None else prep.encoder_period
        emit, inj = _faulty(faults, pty.emit)
        emu = _drives(prep, emit, enc)
        pty.sink = _attach(inj, emu).on_frame
        pump = pty.pump
        print(f"SLCAN_PTY {pty.path}", flush=True)

        def counts() -> dict[str, object]:
            return {"frames_in": pty.frames_in, "frames_out": pty.frames_out, "commands": pty.commands}

    else:
        bus = _socketcan(args.socketcan)
        port = PythonCanPort(bus)
        emit, inj = _faulty(faults, port.emit)
        emu = _drives(prep, emit, prep.encoder_period)
        port.emulator = _attach(inj, emu)  # type: ignore[assignment]
        pump = port.pump
        print(f"SOCKETCAN {args.socketcan}", flush=True)

        def counts() -> dict[str, object]:
            return {"frames_in": port.frames_in, "frames_out": port.frames_out}

    rt = RealtimeEmulator(_attach(inj, emu), pump)  # type: ignore[arg-type]
    rt.start()
    while not stop.is_set() and rt.thread.is_alive():
        stop.wait(0.05)
    rt.stop()
    time.sleep(0.01)
    _write_summary(args.summary, emu, {**counts(), "max_gap": rt.max_gap})
    return 0


def _socketcan(channel: str) -> Any:
    """A python-can SocketCAN bus; an interface that does not exist is an :class:`OutputError` (one line)."""
    import can

    try:
        return can.Bus(interface="socketcan", channel=channel)
    except (OSError, can.CanError) as exc:
        raise _open_error(f"SocketCAN channel {channel!r}", exc) from None


def _faulty(faults: tuple[FaultSpec, ...], emit: Emit) -> tuple[Emit, FaultInjector | None]:
    """The axes' emit, through a fault injector when there are faults (loop time 0: the first torque command
    to armed drives, since this process cannot see the controller's clock)."""
    if not faults:
        return emit, None
    inj = FaultInjector(faults, emit, auto_arm=True)
    return inj.to_robot, inj


def _attach(inj: FaultInjector | None, emu: DriveEmulator) -> DriveEmulator | FaultInjector:
    if inj is None:
        return emu
    if inj.emulator is None:
        inj.attach(emu)
    return inj


def _write_summary(path: str | None, emu: DriveEmulator, counts: dict[str, object]) -> None:
    p = emu.plant
    summary = {
        "true_pose": [p.x, p.y, p.phi],
        "time": emu.now,
        "axes": [
            {"node_id": a.node_id, "state": a.state.name, "error": a.error, "frames_in": a.frames_in} for a in emu.axes
        ],
        **counts,
    }
    text = json.dumps(summary)
    if path:
        try:
            with open(path, "w") as fh:
                fh.write(text)
        except OSError as exc:
            raise OutputError(f"--summary file {path}: cannot be written ({exc.strerror or exc})") from None
    else:
        print(text, flush=True)


def _lockstep(prep: Prepared) -> int:
    import numpy as np

    from hil.lockstep_sync import LockstepError, serve

    args, faults = prep.args, prep.faults
    control = _socketcan(args.socketcan)
    try:
        sync = _socketcan(args.lockstep)
    except OutputError:
        control.shutdown()
        raise
    try:
        port = PythonCanPort(control)
        emit, inj = _faulty(faults, port.emit)
        emu = _drives(prep, emit, prep.encoder_period)
        target = _attach(inj, emu)
        port.emulator = target  # type: ignore[assignment]
        print(f"LOCKSTEP {args.socketcan} {args.lockstep}", flush=True)
        try:
            res = serve(target, port, sync)  # type: ignore[arg-type]
        except LockstepError as exc:
            print(f"emulator: lockstep failed: {exc}", file=sys.stderr, flush=True)
            return 1
        if args.truth:
            try:
                np.save(args.truth, np.array(res.truth, dtype=float).reshape(-1, 4))
            except OSError as exc:
                raise OutputError(f"--truth file {args.truth}: cannot be written ({exc.strerror or exc})") from None
        _write_summary(args.summary, emu, {"frames_in": port.frames_in, "frames_out": port.frames_out})
        return 0
    finally:
        control.shutdown()
        sync.shutdown()


if __name__ == "__main__":
    sys.exit(main())
