"""An emulated ODrive board speaking the ASCII protocol (USB CDC or UART) for its two axes (issue 29).

The line handling and every reply are fw-v0.5.6's ``Firmware/communication/ascii_protocol.cpp`` (see
:mod:`wmr_rt.drive.odrive_ascii` for the protocol); the axes are :class:`~firmware_model.odrive_axis.ODriveAxis`
(the same state machine, watchdog, controller, motor and encoder models as on CAN, the CAN side silent: an ASCII
board's CAN interface is unused). Its property tree is the subset below (``r``/``w``), by the firmware's names;
the formats are fibre's ``to_string`` (fw-v0.5.6 ``fibre-cpp/protocol.hpp``): floats ``%f``, integers ``%u``/``%d``,
booleans ``0``/``1``, and ``r``'s reply is cut to 9 characters (its 10-byte buffer).

Not emulated: ``p``/``q``/``t`` (position control: no drive loop of this project uses it; they answer ``unknown
command`` here, where the firmware would move the axis), ``e`` (encoder offsets), ``i``'s hardware line beyond the
versions, and the firmware's other properties (``invalid property``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any, ClassVar

from firmware_model.odrive_axis import ODriveAxis
from wmr_rt.drive.odrive_ascii import MAX_LINE, checksum
from wmr_rt.drive.odrive_can import AxisState, ControlMode

#: The reply buffer of ``respond`` (tx_buf[64]): longer replies are cut.
REPLY_BUFFER = 64
#: ``r``'s value buffer (response[10]): at most 9 characters.
READ_BUFFER = 10

#: ``h``'s reply, line by line (cmd_help).
HELP = (
    "Please see documentation for more details",
    "",
    "Available commands syntax reference:",
    "Position: q axis pos vel-lim I-lim",
    "Position: p axis pos vel-ff I-ff",
    "Velocity: v axis vel I-ff",
    "Torque: c axis T",
    "",
    "Properties start at odrive root, such as axis0.requested_state",
    "Read: r property",
    "Write: w property value",
    "",
    "Save config: ss",
    "Erase config: se",
    "Reboot: sr",
)

Getter = Callable[[ODriveAxis], Any]
Setter = Callable[[ODriveAxis, str], bool]


def _f(text: str) -> float | None:
    """sscanf ``%f``: a leading float, or None."""
    try:
        return float(text)
    except ValueError:
        return None


def _int(text: str) -> int | None:
    try:
        return int(text, 10)
    except ValueError:
        return None


def _set_state(axis: ODriveAxis, text: str) -> bool:
    v = _int(text)
    if v is None:
        return False
    axis.request_state(v)
    return True


def _set_mode(axis: ODriveAxis, text: str) -> bool:
    v = _int(text)
    if v is None:
        return False
    axis.set_controller_mode(v, axis.input_mode)
    return True


def _set_float(attr: str) -> Setter:
    def write(axis: ODriveAxis, text: str) -> bool:
        v = _f(text)
        if v is None:
            return False
        setattr(axis, attr, v)
        return True

    return write


def _set_watchdog_timeout(axis: ODriveAxis, text: str) -> bool:
    v = _f(text)
    if v is None:
        return False
    axis.configure_watchdog(timeout=v)
    return True


def _set_watchdog_enabled(axis: ODriveAxis, text: str) -> bool:
    v = _int(text)
    if v is None:
        return False
    axis.configure_watchdog(enabled=bool(v))
    return True


#: The axis properties served, ``axisN.`` + name: (type, getter, setter or None for read-only).
AXIS_PROPERTIES: dict[str, tuple[str, Getter, Setter | None]] = {
    "requested_state": ("uint", lambda a: 0, _set_state),  # reads back AXIS_STATE_UNDEFINED once handled
    "current_state": ("uint", lambda a: int(a.state), None),
    "error": ("uint", lambda a: int(a.error), None),
    "controller.config.control_mode": ("uint", lambda a: int(a.control_mode or 0), _set_mode),
    "controller.input_torque": ("float", lambda a: a.input_torque, _set_float("input_torque")),
    "controller.input_vel": ("float", lambda a: a.input_vel, _set_float("input_vel")),
    "controller.config.vel_limit": ("float", lambda a: a.vel_limit, _set_float("vel_limit")),
    "controller.config.vel_gain": ("float", lambda a: a.vel_gain, _set_float("vel_gain")),
    "controller.config.vel_integrator_gain": (
        "float",
        lambda a: a.vel_integrator_gain,
        _set_float("vel_integrator_gain"),
    ),
    "config.watchdog_timeout": ("float", lambda a: a.watchdog_setting, _set_watchdog_timeout),
    "config.enable_watchdog": ("bool", lambda a: a.watchdog_enabled, _set_watchdog_enabled),
    "encoder.pos_estimate": ("float", lambda a: a.pos, None),
    "encoder.vel_estimate": ("float", lambda a: a.vel, None),
    "motor.current_control.Iq_measured": ("float", lambda a: a.iq()[1], None),
}


def _format(kind: str, value: Any) -> str:
    """fibre's to_string, cut to ``r``'s buffer."""
    if kind == "float":
        text = f"{float(value):f}"
    elif kind == "bool":
        text = "1" if value else "0"
    else:
        text = str(int(value))  # %u / %d
    return text[: READ_BUFFER - 1]


class AsciiBoard:
    """One ODrive (two axes) on a serial line: :meth:`receive` the robot's bytes, :meth:`take` the replies.

    ``firmware`` is reported by ``r fw_version_*`` and ``i``; ``bus_voltage`` by ``r vbus_voltage``."""

    def __init__(self, axes: Sequence[ODriveAxis], firmware: tuple[int, int, int] = (0, 5, 6)) -> None:
        self.axes = list(axes)
        self.firmware = firmware
        self._rx = bytearray()
        self._read_active = True
        self._tx = bytearray()
        self.lines = 0  # lines handled
        self.bad_checksums = 0  # lines ignored for a wrong checksum
        self.overflows = 0  # over-long lines dropped

    # --- the serial side ------------------------------------------------------------------------------------

    def receive(self, data: bytes | bytearray) -> None:
        """Bytes from the robot: every complete line is handled at once (on_read_finished)."""
        self._rx += data
        while True:
            end = -1
            for i, c in enumerate(self._rx):
                if c in (0x0D, 0x0A, 0x21):  # \r \n !
                    end = i
                    break
            if end < 0:
                break
            line = bytes(self._rx[:end])
            del self._rx[: end + 1]
            if self._read_active:
                self.process_line(line)
            else:
                self._read_active = True  # the rest of an over-long line: ignored
        if len(self._rx) >= MAX_LINE:
            self._rx.clear()
            self._read_active = False
            self.overflows += 1

    def take(self) -> bytes:
        """The replies written since the last call."""
        out = bytes(self._tx)
        self._tx.clear()
        return out

    def _respond(self, use_checksum: bool, text: str) -> None:
        body = text.encode("ascii")[:REPLY_BUFFER]
        if use_checksum:
            body += b"*%d\r\n" % checksum(body)
        else:
            body += b"\r\n"
        self._tx += body[:REPLY_BUFFER]

    # --- process_line -------------------------------------------------------------------------------------

    def process_line(self, raw: bytes) -> None:
        """One line without its terminator: comment, checksum, then the command (ascii_protocol.cpp)."""
        self.lines += 1
        semi = raw.find(b";")
        if semi >= 0:
            raw = raw[:semi]
        star = raw.find(b"*")
        use_checksum = star >= 0
        if use_checksum:
            try:
                received = int(raw[star + 1 :].split()[0])
            except (ValueError, IndexError):
                received = -1
            if received != checksum(raw[:star]):
                self.bad_checksums += 1
                return  # the firmware ignores it, silently
            raw = raw[:star]
        cmd = raw[:MAX_LINE].decode("ascii", "replace")
        handler = self._COMMANDS.get(cmd[:1])
        if handler is None:
            self._respond(use_checksum, "unknown command")
            return
        handler(self, cmd, use_checksum)

    def _axis(self, tokens: list[str], use_checksum: bool, need: int) -> ODriveAxis | None:
        """The addressed axis, or None after the firmware's error reply (a format error first)."""
        if len(tokens) < need or _int(tokens[1]) is None or any(_f(t) is None for t in tokens[2:need]):
            self._respond(use_checksum, "invalid command format")
            return None
        n = int(tokens[1])
        if not 0 <= n < len(self.axes):
            self._respond(use_checksum, f"invalid motor {n % 2**32}")
            return None
        return self.axes[n]

    @staticmethod
    def _feed(axis: ODriveAxis) -> None:
        axis.last_fed = axis.now  # Axis::watchdog_feed

    def _cmd_torque(self, cmd: str, use_checksum: bool) -> None:
        tokens = cmd.split()
        axis = self._axis(tokens, use_checksum, 3)
        if axis is None:
            return
        axis.set_controller_mode(int(ControlMode.TORQUE_CONTROL), axis.input_mode)
        tau = float(tokens[2])
        if math.isfinite(tau):
            axis.set_input_torque(tau)
        self._feed(axis)

    def _cmd_velocity(self, cmd: str, use_checksum: bool) -> None:
        tokens = cmd.split()
        axis = self._axis(tokens, use_checksum, 3)
        if axis is None:
            return
        axis.set_controller_mode(int(ControlMode.VELOCITY_CONTROL), axis.input_mode)
        vel = float(tokens[2])
        if math.isfinite(vel):
            axis.input_vel = vel
        # sscanf("v %u %f %f"): a line without (or with an unreadable) feed-forward sets it to 0, as fw-v0.5.6
        ff = _f(tokens[3]) if len(tokens) >= 4 else None
        axis.set_input_torque(ff if ff is not None and math.isfinite(ff) else 0.0)
        self._feed(axis)

    def _cmd_feedback(self, cmd: str, use_checksum: bool) -> None:
        axis = self._axis(cmd.split(), use_checksum, 2)
        if axis is not None:
            self._respond(use_checksum, f"{axis.pos:f} {axis.vel:f}")

    def _cmd_watchdog(self, cmd: str, use_checksum: bool) -> None:
        axis = self._axis(cmd.split(), use_checksum, 2)
        if axis is not None:
            self._feed(axis)

    def _property(self, name: str) -> tuple[str, Any, Callable[[str], bool] | None] | None:
        """(type, value, setter of the text value or None: read-only) of a property path; None: not served."""
        if name == "vbus_voltage":
            return ("float", self.axes[0].bus_voltage if self.axes else 0.0, None)
        for i, part in enumerate(("major", "minor", "revision")):
            if name == f"fw_version_{part}":
                return ("uint", self.firmware[i], None)
        head, _, rest = name.partition(".")
        spec = AXIS_PROPERTIES.get(rest)
        if spec is None or not (head.startswith("axis") and head[4:].isdigit() and int(head[4:]) < len(self.axes)):
            return None
        axis = self.axes[int(head[4:])]
        kind, get, put = spec
        if put is None:
            return (kind, get(axis), None)
        return (kind, get(axis), lambda text: put(axis, text))

    def _lookup(
        self, cmd: str, use_checksum: bool
    ) -> tuple[list[str], tuple[str, Any, Callable[[str], bool] | None]] | None:
        """``r``/``w``'s tokens and property, or None after the firmware's error reply."""
        tokens = cmd.split()
        if len(tokens) < 2:
            self._respond(use_checksum, "invalid command format")
            return None
        prop = self._property(tokens[1])
        if prop is None:
            self._respond(use_checksum, "invalid property")
            return None
        return tokens, prop

    def _cmd_read(self, cmd: str, use_checksum: bool) -> None:
        found = self._lookup(cmd, use_checksum)
        if found is not None:
            kind, value, _ = found[1]
            self._respond(use_checksum, _format(kind, value))

    def _cmd_write(self, cmd: str, use_checksum: bool) -> None:
        found = self._lookup(cmd, use_checksum)
        if found is None:
            return
        tokens, (_, _, setter) = found
        # A read-only property has no setter in fibre's tree: set_string fails ("not implemented"); so does a value
        # that does not scan (or none given: sscanf leaves it unset and the firmware's set_string fails too).
        if setter is None or len(tokens) < 3 or not setter(tokens[2]):
            self._respond(use_checksum, "not implemented")

    def _cmd_system(self, cmd: str, use_checksum: bool) -> None:
        action = cmd[1:2]
        if action == "c":  # clear errors (what Clear_Errors does on CAN)
            for axis in self.axes:
                axis.error = axis.stuck_error
                axis.disarm_reason = axis.stuck_error
        elif action == "r":  # reboot: power-on state from the saved configuration
            for axis in self.axes:
                now = axis.now
                axis.reset()
                axis.now = axis.last_fed = now
        # ss (save) and se (erase) have no emulated flash beyond the saved configuration: accepted, no reply

    def _cmd_help(self, cmd: str, use_checksum: bool) -> None:
        for line in HELP:
            self._respond(use_checksum, line)

    def _cmd_info(self, cmd: str, use_checksum: bool) -> None:
        major, minor, rev = self.firmware
        self._respond(use_checksum, f"Firmware version: {major}.{minor}.{rev}")

    _COMMANDS: ClassVar[dict[str, Callable[[AsciiBoard, str, bool], None]]] = {
        "c": _cmd_torque,
        "v": _cmd_velocity,
        "f": _cmd_feedback,
        "u": _cmd_watchdog,
        "r": _cmd_read,
        "w": _cmd_write,
        "s": _cmd_system,
        "i": _cmd_info,
        "h": _cmd_help,
    }


def closed_loop(axis: ODriveAxis) -> None:
    """Helper for a harness: request CLOSED_LOOP_CONTROL as ``w axisN.requested_state 8`` would."""
    axis.request_state(int(AxisState.CLOSED_LOOP_CONTROL))
