"""Fault injection for HIL runs, in lockstep and in real time: the bus, the drives, the plant, the emulator.

A fault is a :class:`FaultSpec`: a kind, an activity window ``[start, start + duration)`` in *loop time* (seconds
since the controller's first tick; bring-up always runs clean) and the kind's parameters. Faults come from a
scenario's ``[[faults]]`` array of tables or from the command line (``--fault loss:rate=0.1,start=2``, see
:func:`parse_fault`). :class:`FaultInjector` sits between the emulated drives and the bus (the emulator side of a
:class:`~hil.emulator.PythonCanPort`) and acts on every frame in both directions; :class:`FaultyBus` wraps the
robot's python-can bus for the faults of the robot's own interface (bus-off / interface down).

Kinds (parameters besides start/duration):

=================  ===================================================================================================
``loss``           drop frames with probability ``rate`` (a burst: ``rate = 1`` for ``duration``); ``direction``
``latency``        delay frames by ``delay`` plus uniform [0, ``jitter``] s (jitter reorders); ``direction``
``reorder``        with probability ``rate`` a drive's frame is held and sent after that drive's next frame
``duplicate``      with probability ``rate`` a frame is sent twice
``corrupt``        encoder frames with probability ``rate``: ``mode`` = ``dlc`` (6 bytes), ``nan``, ``inf``, ``range``
                   (a velocity of 1e9 turns/s)
``silent``         the node (``node``, or both) stops sending
``node_error``     the node disarms with error bits ``error`` (a nonzero uint32, 0.6 ODriveError; default
                   MOTOR_OVER_TEMP)
``bus_off``        the robot's interface goes down: its sends fail ("Network is down"), it receives nothing
``emulator_death`` the emulator stops: no more frames, no more plant (a crashed process; in
                   :mod:`hil.campaign.faults` also a real SIGKILL of the emulator process)
``payload``        the plant's mass, inertia and m_c d are multiplied by ``factor`` in [0.1, 10] (default 1.5: +50 %
                   payload)
``floor``          a floor change: the plant's friction (:meth:`hil.plant_real.RealPlant.set_friction_factor`: axle
                   Coulomb and viscous, the wheels' and caster's rolling resistance, the scrub torque) is multiplied
                   by ``factor`` in [0.1, 10] (``factor = 2``: friction doubles); the emulator's realistic plant only
``saturation``     the drives' torque limit drops to ``limit`` N m at the motor, below the configured one the controller
                   clamps to (a derating): the drive clamps silently; its Get_Torques setpoint shows it
=================  ===================================================================================================

``direction`` is ``to_robot`` (feedback; the default), ``to_drives`` (commands) or ``both``; ``node`` is a node id
or -1 for both drives. Random draws come from one generator seeded with ``seed`` (0 .. 2**64 - 1): a lockstep run
is repeatable. ``start``, ``duration`` and ``seed`` apply to every kind; a key the kind does not use (``silent`` with a
``rate``) is refused, as is a key given twice on the command line: a spec is validated whole before a run starts.
"""

from __future__ import annotations

import heapq
import math
import struct
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from wmr_rt.config.loader import ConfigError, build
from wmr_rt.drive.odrive_can import Cmd, ODriveError06

KINDS = (
    "loss",
    "latency",
    "reorder",
    "duplicate",
    "corrupt",
    "silent",
    "node_error",
    "bus_off",
    "emulator_death",
    "payload",
    "floor",
    "saturation",
)
DIRECTIONS = ("to_robot", "to_drives", "both")
CORRUPT_MODES = ("dlc", "nan", "inf", "range")
#: The keys each kind uses besides ``kind``, ``start``, ``duration`` and ``seed``.
KIND_KEYS: dict[str, tuple[str, ...]] = {
    "loss": ("node", "direction", "rate"),
    "latency": ("node", "direction", "delay", "jitter"),
    "reorder": ("node", "direction", "rate"),
    "duplicate": ("node", "direction", "rate"),
    "corrupt": ("node", "rate", "mode"),
    "silent": ("node",),
    "node_error": ("node", "error"),
    "bus_off": (),
    "emulator_death": (),
    "payload": ("factor",),
    "floor": ("factor",),
    "saturation": ("node", "limit"),
}
_COMMON_KEYS = ("kind", "start", "duration", "seed")
ERROR_MAX = 0xFFFFFFFF  # the error bits travel as a uint32 (Heartbeat, Get_Error)
SEED_MAX = 2**64 - 1
FACTOR_RANGE = (0.1, 10.0)  # payload / floor: a tenth to ten times the plant's mass and inertia / friction
#: What ``factor`` multiplies, per kind (for its error message).
_FACTOR_OF = {"floor": "the plant's friction"}
# Kinds that act on frames as they pass (the others change a state at start, and back at the end).
FRAME_KINDS = ("loss", "latency", "reorder", "duplicate", "corrupt")

_ENC = int(Cmd.GET_ENCODER_ESTIMATES)
_TORQUE = int(Cmd.SET_INPUT_TORQUE)
_VEL = int(Cmd.SET_INPUT_VEL)
_ENC_STRUCT = struct.Struct("<ff")


@dataclass(frozen=True)
class FaultSpec:
    """One injected fault (see the module's table)."""

    kind: str
    start: float = field(default=0.0, metadata={"check": "nonnegative", "unit": "s"})
    duration: float = field(default=math.inf, metadata={"check": "positive", "unit": "s"})
    node: int = -1  # a node id, or -1: both drives
    direction: str = "to_robot"
    rate: float = field(default=1.0, metadata={"check": "nonnegative"})  # per-frame probability
    delay: float = field(default=0.0, metadata={"check": "nonnegative", "unit": "s"})
    jitter: float = field(default=0.0, metadata={"check": "nonnegative", "unit": "s"})
    mode: str = "nan"
    error: int = int(ODriveError06.MOTOR_OVER_TEMP)
    factor: float = field(default=1.5, metadata={"check": "positive"})
    limit: float = field(default=1.0, metadata={"check": "positive", "unit": "N m"})
    seed: int = 0

    def validate(self, where: str) -> None:
        if self.kind not in KINDS:
            raise ConfigError(f"{where} kind: unknown fault {self.kind!r} (expected one of: {', '.join(KINDS)})")
        if self.direction not in DIRECTIONS:
            raise ConfigError(f"{where} direction: expected one of {', '.join(DIRECTIONS)}, got {self.direction!r}")
        if self.mode not in CORRUPT_MODES:
            raise ConfigError(f"{where} mode: expected one of {', '.join(CORRUPT_MODES)}, got {self.mode!r}")
        if self.rate > 1.0:
            raise ConfigError(f"{where} rate: a probability must be <= 1, got {self.rate!r}")
        for key in ("start", "duration", "delay", "jitter"):
            value = getattr(self, key)
            limit = MAX_FAULT_TIME if key in ("start", "duration") else 10.0
            if value > limit and not (key == "duration" and value == math.inf):
                raise ConfigError(
                    f"{where} {key}: at most {limit:g} s, got {value!r}"
                    + (" (omit duration: to the end of the run)" if key == "duration" else "")
                )
        if not -1 <= self.node <= 0x3F:
            raise ConfigError(f"{where} node: a node id 0..63 or -1 (both), got {self.node!r}")
        if not 1 <= self.error <= ERROR_MAX:
            raise ConfigError(f"{where} error: error bits 0x1..0x{ERROR_MAX:X} (a uint32, not 0), got {self.error!r}")
        if not 0 <= self.seed <= SEED_MAX:
            raise ConfigError(f"{where} seed: must be in 0 .. 2**64 - 1, got {self.seed!r}")
        lo, hi = FACTOR_RANGE
        if not lo <= self.factor <= hi:
            what = _FACTOR_OF.get(self.kind, "the plant's mass")
            raise ConfigError(f"{where} factor: must be in [{lo:g}, {hi:g}] (times {what}), got {self.factor!r}")

    @property
    def end(self) -> float:
        return self.start + self.duration

    def label(self) -> str:
        """A short description: kind and the parameters that differ from the defaults."""
        default = FaultSpec(self.kind)
        parts = [
            f"{f.name}={getattr(self, f.name):g}"
            if isinstance(getattr(self, f.name), float)
            else f"{f.name}={getattr(self, f.name)}"
            for f in fields(self)
            if f.name != "kind" and getattr(self, f.name) != getattr(default, f.name)
        ]
        return f"{self.kind}({', '.join(parts)})" if parts else self.kind


def fault_from_table(table: Any, source: str, index: int) -> FaultSpec:
    """One ``[[faults]]`` entry (errors name the file, the entry and the key)."""
    name = f"faults[{index}]"
    if not isinstance(table, dict):
        raise ConfigError(f"{source}: [[faults]] entry {index} must be a table")
    if "kind" not in table:
        raise ConfigError(f"{source}: [{name}] missing key 'kind' (one of: {', '.join(KINDS)})")
    _check_keys(table, f"{source}: [{name}]")
    return build(FaultSpec, table, source, name)


def _check_keys(table: dict[str, Any], where: str) -> None:
    """Refuse an unknown kind and the keys its kind does not use (they would be silently ignored)."""
    kind = table.get("kind")
    if not isinstance(kind, str) or kind not in KINDS:
        raise ConfigError(f"{where} kind: unknown fault {kind!r} (expected one of: {', '.join(KINDS)})")
    allowed = (*_COMMON_KEYS, *KIND_KEYS[kind])
    for key in table:
        if key not in allowed and key in _FIELD_TYPES:
            raise ConfigError(
                f"{where} {key}: not a parameter of {kind!r} (its keys: {', '.join(k for k in allowed if k != 'kind')})"
            )


#: The latest a fault may start or last [s]: the longest run ([loop] duration's bound); omit duration for "to the
#: end".
MAX_FAULT_TIME = 1e7


def check_fault_nodes(faults: Sequence[FaultSpec], nodes: Sequence[int], where: str) -> None:
    """Refuse a fault on a node that is not one of the drives ``nodes`` (it would never fire), naming both."""
    for i, f in enumerate(faults):
        if f.node != -1 and f.node not in nodes:
            have = ", ".join(str(n) for n in nodes)
            raise ConfigError(
                f"{where} faults[{i}] node: no drive has node id {f.node} (the drives are nodes {have}; -1: both)"
            )


def faults_from_list(items: Any, source: str) -> tuple[FaultSpec, ...]:
    """A scenario's ``faults`` array of tables."""
    if not isinstance(items, list):
        raise ConfigError(f"{source}: faults must be an array of tables ([[faults]])")
    return tuple(fault_from_table(t, source, i) for i, t in enumerate(items))


def parse_fault(text: str) -> FaultSpec:
    """``KIND[:key=value,...]`` from the command line, e.g. ``loss:rate=0.05`` or ``silent:node=1,start=2``."""
    kind, _, rest = text.partition(":")
    kind = kind.strip()
    table: dict[str, Any] = {"kind": kind}
    where = f"--fault {text!r}:"
    for item in filter(None, (p.strip() for p in rest.split(","))):
        key, eq, value = item.partition("=")
        if not eq:
            raise ConfigError(f"{where} expected key=value, got {item!r}")
        key = key.strip()
        if key == "kind":
            raise ConfigError(f"{where} the kind is the text before ':', not a key")
        if key in table:
            raise ConfigError(f"{where} {key}: given twice")
        table[key] = _cli_value(value.strip(), _FIELD_TYPES.get(key))
    _check_keys(table, where)
    return build(FaultSpec, table, f"--fault {text!r}", "")


_FIELD_TYPES = {f.name: str(f.type) for f in fields(FaultSpec)}


def _cli_value(value: str, field_type: str | None) -> Any:
    """The text as the field's type: a str field keeps it; a float field takes a number (an int in any base, ``0x10``,
    or a float; beyond the float range it is infinite, refused by the loader); else an int (``0x2000`` too), else a
    float, else the text (the loader names the type it expected)."""
    if field_type == "str":
        return value
    try:
        number: int | float = int(value, 0)
    except ValueError:
        try:
            return float(value)
        except ValueError:
            return value
    if field_type == "float":
        try:
            return float(number)
        except OverflowError:
            return math.inf if number > 0 else -math.inf
    return number


class _Pipe:
    """One direction of the bus with its frame faults: drop, delay, hold for reordering, duplicate, corrupt."""

    def __init__(self, sink: Callable[[int, bytes], None], rng: np.random.Generator) -> None:
        self.sink = sink
        self.rng = rng
        self.queue: list[tuple[float, int, int, bytes]] = []  # (release time, sequence, id, data)
        self.held: dict[int, tuple[int, bytes]] = {}  # node -> a frame sent after that node's next one
        self._seq = 0
        self.dropped = 0
        self.delayed = 0
        self.duplicated = 0
        self.corrupted = 0
        self.reordered = 0

    def push(self, now: float, can_id: int, data: bytes, active: Sequence[FaultSpec]) -> None:
        node = (can_id >> 5) & 0x3F
        mine = [f for f in active if f.node in (-1, node)]
        rng = self.rng
        delay = 0.0
        copies = 1
        for f in mine:
            if f.kind == "loss" and rng.random() < f.rate:
                self.dropped += 1
                return
            if f.kind == "corrupt" and (can_id & 0x1F) == _ENC and rng.random() < f.rate:
                data = _corrupt(data, f.mode)
                self.corrupted += 1
            elif f.kind == "duplicate" and rng.random() < f.rate:
                copies = 2
                self.duplicated += 1
            elif f.kind == "latency":
                delay += f.delay + (rng.random() * f.jitter if f.jitter > 0.0 else 0.0)
        reorder = any(f.kind == "reorder" and rng.random() < f.rate for f in mine)
        for _ in range(copies):
            if delay > 0.0:
                self._seq += 1
                heapq.heappush(self.queue, (now + delay, self._seq, can_id, data))
                self.delayed += 1
            elif reorder and node not in self.held:
                self.held[node] = (can_id, data)
                self.reordered += 1
            else:
                self._deliver(node, can_id, data)

    def _deliver(self, node: int, can_id: int, data: bytes) -> None:
        self.sink(can_id, data)
        held = self.held.pop(node, None)
        if held is not None:  # the held (older) frame goes out after this newer one
            self.sink(*held)

    def release(self, now: float) -> None:
        """Send the delayed frames that are due."""
        q = self.queue
        while q and q[0][0] <= now + 1e-12:
            _, _, can_id, data = heapq.heappop(q)
            self._deliver((can_id >> 5) & 0x3F, can_id, data)


def _corrupt(data: bytes, mode: str) -> bytes:
    if mode == "dlc":
        return data[:6]
    pos, vel = _ENC_STRUCT.unpack(data[:8])
    if mode == "nan":
        return _ENC_STRUCT.pack(math.nan, vel)
    if mode == "inf":
        return _ENC_STRUCT.pack(pos, math.inf)
    return _ENC_STRUCT.pack(pos, 1e9)  # "range": finite, but no motor turns a billion times a second


class FaultInjector:
    """The emulator's side of the bus, with faults. Build the :class:`~hil.emulator.DriveEmulator` with
    :meth:`to_robot` as its ``emit``, then :meth:`attach` it; give the port this object as its ``emulator`` and
    call :meth:`advance_to` instead of the emulator's. Faults act only once :meth:`arm` has set loop time 0."""

    def __init__(
        self,
        faults: Iterable[FaultSpec],
        emit: Callable[[int, bytes], None],
        seed: int = 0,
        auto_arm: bool = False,
        emit_at: Callable[[int, bytes, float], None] | None = None,
    ) -> None:
        """``emit_at(can_id, data, arrival)``: the bus's stamped send (the in-process bus's ``send_data``), for
        :meth:`to_robot_at`: a frame no fault touches keeps the wire's arrival stamp, as without an injector."""
        self.faults = tuple(faults)
        self._emit_at = emit_at
        self.auto_arm = auto_arm  # arm when the loop's commands start (an emulator in its own process)
        self._last_command: dict[int, float] = {}
        seeds = [f.seed for f in self.faults] or [0]
        rng = np.random.default_rng([seed, *seeds])
        self._emit = emit
        self.up = _Pipe(emit, rng)  # drives -> robot
        self.down = _Pipe(self._to_emulator, rng)  # robot -> drives
        self.emulator: Any = None
        self.t0: float | None = None  # emulator time of loop time 0
        self.dead = False
        self.robot_bus: FaultyBus | None = None
        self._state_on: set[int] = set()  # indices of state faults applied
        self.events: list[tuple[float, str]] = []  # (loop time, what happened), for the log and the campaign
        self.torques: list[tuple[float, float, float]] = []  # (loop time, right, left motor torque) per advance
        self._theta0: tuple[float, float, float] | None = None
        self._limits0: list[float] = []

    def attach(self, emulator: Any) -> None:
        self.emulator = emulator
        self._theta0 = tuple(emulator.plant.theta)
        self._limits0 = [a.cfg.torque_limit for a in emulator.axes]

    # --- the emulator's interface, as the harness and the port see it -------------------------------------

    @property
    def plant(self) -> Any:
        return self.emulator.plant

    @property
    def axes(self) -> Any:
        return self.emulator.axes

    @property
    def now(self) -> float:
        return float(self.emulator.now)

    @property
    def h(self) -> float:
        return float(self.emulator.h)

    def arm(self, t0: float | None = None) -> None:
        """Loop time 0 is emulator time ``t0`` (default: now), the controller's first tick."""
        self.t0 = self.emulator.now if t0 is None else t0

    def loop_time(self) -> float:
        return -math.inf if self.t0 is None else self.emulator.now - self.t0

    def _active(self, t: float, kinds: Sequence[str]) -> list[FaultSpec]:
        return [f for f in self.faults if f.kind in kinds and f.start <= t + 1e-9 < f.end]

    def to_robot(self, can_id: int, data: bytes) -> None:
        """An axis's frame on its way to the robot."""
        self._up(can_id, data, None)

    def to_robot_at(self, can_id: int, data: bytes, arrival: float) -> None:
        """An axis's frame off a profile's wire (the emulator's ``emit_at``), ``arrival`` its simulated arrival time:
        passed on with that stamp when no fault acts on it; a frame a fault delays, drops, reorders or corrupts goes
        through the fault's pipe and is stamped by the bus when the pipe lets it out."""
        self._up(can_id, data, arrival)

    def _up(self, can_id: int, data: bytes, arrival: float | None) -> None:
        if self.dead:
            return
        t = self.loop_time()
        active = [f for f in self._active(t, FRAME_KINDS) if f.direction in ("to_robot", "both")]
        if not active and not self.up.held:  # (a frame held for reordering goes out after the next one)
            if arrival is not None and self._emit_at is not None:
                self._emit_at(can_id, data, arrival)
            else:
                self._emit(can_id, data)
            return
        self.up.push(self.emulator.now, can_id, data, active)

    def on_frame(self, can_id: int, data: bytes, is_remote: bool = False) -> None:
        """A frame from the robot on its way to the axes."""
        if self.dead:
            return
        if is_remote:
            self.emulator.on_frame(can_id, data, True)
            return
        cmd = can_id & 0x1F
        if self.t0 is None and self.auto_arm and cmd in (_TORQUE, _VEL) and all(a.armed for a in self.axes):
            # Bring-up feeds zero commands every 10 ms while it waits for closed loop (Set_Input_Torque, or in
            # velocity mode Set_Input_Vel); the loop sends one every period. Loop time 0: the first command less
            # than 5 ms after the previous one to the same node.
            node = (can_id >> 5) & 0x3F
            last = self._last_command.get(node)
            now = self.emulator.now
            self._last_command[node] = now
            if last is not None and now - last < 0.005 - 1e-9:
                self.arm(last)
        t = self.loop_time()
        active = [f for f in self._active(t, FRAME_KINDS) if f.direction in ("to_drives", "both")]
        active = [f for f in active if f.kind != "corrupt"]  # corrupt models the drives' encoder frames
        if not active and not self.down.held:
            self.emulator.on_frame(can_id, data, False)
            return
        self.down.push(self.emulator.now, can_id, data, active)

    def _to_emulator(self, can_id: int, data: bytes) -> None:
        self.emulator.on_frame(can_id, data, False)

    def advance_to(self, t_emulator: float) -> None:
        """The emulator's ``advance_to`` with the faults' state changes and the delayed frames due by then."""
        if self.dead:
            return
        if not self._apply_states(t_emulator - self.t0 if self.t0 is not None else -math.inf):
            return  # died just now
        self.up.release(t_emulator)
        self.down.release(t_emulator)
        emu = self.emulator
        if self.t0 is not None:
            # The motor torques the drives hold now, stamped with this advance's time: a command that arrived
            # since the last advance counts from now (conservative; the plant applies it from the last advance).
            self.torques.append((t_emulator - self.t0, emu.axes[0].torque, emu.axes[1].torque))
        emu.advance_to(t_emulator)

    def _apply_states(self, t: float) -> bool:
        """Switch the state faults due at loop time ``t``; False once the emulator is dead."""
        for i, f in enumerate(self.faults):
            if f.kind in FRAME_KINDS or f.kind == "bus_off":
                continue
            on = f.start <= t + 1e-9 < f.end
            if on and i not in self._state_on:
                self._state_on.add(i)
                self._switch(f, True, t)
            elif not on and i in self._state_on and t >= f.end:
                self._state_on.discard(i)
                self._switch(f, False, t)
        return not self.dead

    def _axes_of(self, f: FaultSpec) -> list[Any]:
        return [a for a in self.emulator.axes if f.node in (-1, a.node_id)]

    def _switch(self, f: FaultSpec, on: bool, t: float) -> None:
        self.events.append((t, f"{'injected' if on else 'ended'}: {f.label()}"))
        if f.kind == "silent":
            for a in self._axes_of(f):
                a.silent = on
        elif f.kind == "node_error" and on:
            for a in self._axes_of(f):
                a.inject_error(f.error)
        elif f.kind == "emulator_death" and on:
            self.dead = True
        elif f.kind == "payload":
            assert self._theta0 is not None
            k = f.factor if on else 1.0
            self.emulator.plant.set_theta(tuple(k * x for x in self._theta0))
        elif f.kind == "floor":
            self.emulator.plant.set_friction_factor(f.factor if on else 1.0)
        elif f.kind == "saturation":
            for a, lim0 in zip(self.emulator.axes, self._limits0, strict=True):
                if f.node in (-1, a.node_id):
                    a.cfg.torque_limit = f.limit if on else lim0

    def on_robot_tick(self, t: float, drive: Any) -> None:
        """The robot side of the faults, at loop time ``t``: its own interface going down (bus-off)."""
        for f in self.faults:
            on = f.start <= t + 1e-9 < f.end
            if f.kind == "bus_off" and self.robot_bus is not None and self.robot_bus.down != on:
                self.robot_bus.down = on
                self.events.append((t, f"{'injected' if on else 'ended'}: {f.label()}"))

    def zero_torque_time(self, after: float) -> float:
        """The loop time (>= ``after``) from which both drives applied zero torque to the end of the record;
        NaN when they never did (or the record ends before ``after``)."""
        t_zero = math.nan
        for t, right, left in reversed(self.torques):
            if right != 0.0 or left != 0.0:
                break
            t_zero = t
        if math.isnan(t_zero):
            return math.nan
        return max(t_zero, after)

    def counts(self) -> dict[str, int]:
        """What the frame faults did, per direction."""
        out: dict[str, int] = {}
        for name, pipe in (("to_robot", self.up), ("to_drives", self.down)):
            for key in ("dropped", "delayed", "duplicated", "corrupted", "reordered"):
                n = getattr(pipe, key)
                if n:
                    out[f"{name}.{key}"] = n
        return out


class FaultyBus:
    """A python-can bus whose interface can be taken down: sends raise the kernel's ENETDOWN text, nothing is
    received. Everything else is the wrapped bus's."""

    def __init__(self, bus: Any) -> None:
        self._bus = bus
        self.down = False

    def send(self, msg: Any, timeout: float | None = None) -> None:
        if self.down:
            import can

            raise can.CanOperationError("Failed to transmit: [Errno 100] Network is down", 100)
        self._bus.send(msg, timeout)

    def recv(self, timeout: float | None = None) -> Any:
        if self.down:
            return None
        return self._bus.recv(timeout)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._bus, name)
