"""CANopen CiA 402 drives as a drive family (issue 29 item 2, D88; the bring-up's choices are D90).

``[drive] protocol = "cia402"`` with ``[drive.cia402]``: two single-axis drives (``nodes = [right, left]``) or one
dual-axis drive (``node = n``, ``axes = 2``: the second axis's objects at the CiA 402 multi-axis offset +0x800), on
the CAN bus the loop already has (a :class:`~wmr_rt.drive.frame_io.FrameIO`).

Per tick (the hot path, this module's own encoding; canopen's objects are bring-up's only):

- one RPDO per axis, transmission type 1 (applied at the next SYNC), packed into its preallocated slot: the
  controlword 0x6040 (enable operation 0x0F; quick stop 0x02 after :meth:`Cia402Drive.zero`), then in torque mode
  (cyclic synchronous torque, CST) the target torque 0x6071 [int16, per mille of the rated torque 0x6076], in
  velocity mode (``kind = "velocity"``, CSV) the target velocity 0x60FF [int32, increments/s] and for ``kind =
  "hybrid"`` the torque offset 0x60B2 [int16, per mille] as the feed-forward;
- then a SYNC (0x080, no data): the loop is the SYNC producer at the loop rate; each axis answers it with two TPDOs,
  the feedback (position actual 0x6064 and velocity actual 0x606C, int32 increments and increments/s) and the state
  (statusword 0x6041, torque actual 0x6077 [per mille], error code 0x603F);
- every ``heartbeat_ms`` the master's own heartbeat (0x700 + ``master_id``, OPERATIONAL): the family's watchdog, the
  drives' heartbeat consumer 0x1016 (set to ``[drive] watchdog_timeout`` at bring-up) faults them when the robot is
  gone.

Received (:meth:`Cia402Drive.on_frame`, through the FrameIO's CAN Simple split of the id, looked up in a table of
small ints): the feedback into the wheels' angle and speed (:class:`~wmr_rt.drive.interface.WheelState`, motor turns
by ``increments_per_turn``), the state (a statusword out of OPERATION ENABLED is the drive fault ``node_error``;
:meth:`Cia402Drive.fault_text` names the node, the axis and the state), the torque actual as ``torque_target`` [N m at
the motor] (the drives report what they apply: ``torque_reports``), an EMCY (0x080 + node, error code not 0) faults
the node's wheels (``node_error``, the code named), a heartbeat saying anything but OPERATIONAL faults them, and a node
whose heartbeat is older than ``consumer_ms`` ages its wheels' feedback past the limit (``stale_feedback``, named).

Every number is written and read byte by byte with float arithmetic (the bytes are small ints, which CPython caches;
a statusword or a position as one int would allocate): nothing is allocated per tick.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from wmr_rt.config.controller import VelocityLoopConfig, WheelConfig
from wmr_rt.drive import cia402 as co
from wmr_rt.drive.cia402 import AXIS_OFFSET, NMT_STATES, PdoLayout, State, pdo_cobs, rpdo_layout
from wmr_rt.drive.interface import Bringup, Drive, WheelState, bounded

if TYPE_CHECKING:
    from wmr_rt.config.robot import RobotConfig
    from wmr_rt.drive.frame_io import FrameIO, TxSlot

_OPERATIONAL = 5
#: |position| above this many motor turns is implausible (as wheels.POSITION_LIMIT).
POSITION_LIMIT = 8388608.0
_ENABLED = int(State.OPERATION_ENABLED)
_TWO31 = 2147483648.0
_TWO32 = 4294967296.0
_fmod = math.fmod
# on_frame's routes (small ints): what a received id is
_OTHER, _FB_R, _FB_L, _ST_R, _ST_L, _EMCY_0, _EMCY_1, _HB_0, _HB_1 = range(9)


class Cia402Wheel(WheelState):
    """One wheel on one axis of a CiA 402 drive: the wheel state and the axis's wire side."""

    def __init__(
        self, cfg: WheelConfig, node: int, axis: int, dual: bool, rpdo: PdoLayout, slot: TxSlot, vel_limit: float
    ) -> None:
        self.node = node
        self.axis = axis
        self.dual = dual
        self.rpdo = rpdo  # the RPDO's mapping (bring-up writes it)
        self.offset = axis * AXIS_OFFSET
        self.slot = slot
        self.data = slot.data
        self.rated = math.nan  # [N m] 0x6076 (bring-up's, or [drive.cia402] rated_torque)
        self.to_permille = 0.0  # motor N m -> per mille (0 until the rated torque is known: zero targets)
        self.from_permille = 0.0  # per mille -> motor N m
        super().__init__(cfg, vel_limit)
        self.node_id = node  # the CANopen node (the wheel's node_id is a dual-axis drive's axis): the stop names it

    def reset(self) -> None:
        super().reset()
        self.status_lo = 0  # the statusword's low byte (the state's bits)
        self.status_hi = 0
        self.error_lo = 0  # 0x603F's bytes
        self.error_hi = 0
        self.emcy_code = 0  # the last EMCY's error code (0: none)
        self.nmt_state = _OPERATIONAL  # the node's last heartbeat

    def set_rated(self, rated: float) -> None:
        """The rated torque [N m]: the scale of the per mille torques; the torque limit within int16's range."""
        if not (math.isfinite(rated) and rated > 0.0):
            raise ValueError(f"node {self.node} axis {self.axis}: the rated torque must be > 0 N m, got {rated!r}")
        self.rated = rated
        self.to_permille = 1000.0 / rated
        self.from_permille = rated / 1000.0
        self.limit = min(self.cfg.torque_limit, 32767.0 * self.from_permille)

    @property
    def state(self) -> State:
        return co.decode_state(self.status_lo)

    @property
    def where(self) -> str:
        """``node N`` (``node N axis A`` on a dual-axis drive)."""
        return f"node {self.node} axis {self.axis}" if self.dual else f"node {self.node}"


def _put_i16(data: Any, at: int, q: float) -> None:
    """An integer-valued float within int16 as two little-endian bytes (two's complement)."""
    if q < 0.0:
        q += 65536.0
    b = _fmod(q, 256.0)
    data[at] = int(b)
    data[at + 1] = int((q - b) / 256.0)


def _put_i32(data: Any, at: int, q: float) -> None:
    """An integer-valued float within int32 as four little-endian bytes (two's complement)."""
    if q < 0.0:
        q += _TWO32
    b = _fmod(q, 256.0)
    data[at] = int(b)
    q = (q - b) / 256.0
    b = _fmod(q, 256.0)
    data[at + 1] = int(b)
    q = (q - b) / 256.0
    b = _fmod(q, 256.0)
    data[at + 2] = int(b)
    data[at + 3] = int((q - b) / 256.0)


def _round(x: float) -> float:
    """``x`` to the nearest integer (halves away from zero), as a float."""
    q = x + 0.5 if x >= 0.0 else x - 0.5
    return q - _fmod(q, 1.0)


class Cia402Drive(Drive):
    """Both wheels on CiA 402 drives over a :class:`~wmr_rt.drive.frame_io.FrameIO` (module docstring)."""

    family = "cia402"
    io: FrameIO
    right: Cia402Wheel
    left: Cia402Wheel
    torque_reports = True  # the state TPDO carries 0x6077, the torque the drive applies

    def __init__(
        self,
        io: FrameIO,
        right: WheelConfig,
        left: WheelConfig,
        nodes: tuple[int, int],
        kind: str = "torque",
        velocity: VelocityLoopConfig | None = None,
        rated_torque: float = 0.0,
        increments_per_turn: float = 65536.0,
        master_id: int = 127,
        heartbeat_every: int = 100,
        consumer_ticks: float = 300.0,
        stale_periods: int = 5,
        watchdog_timeout: float = 0.0,
        heartbeat_ms: int = 100,
        eds: str | Path = "",
    ) -> None:
        """``nodes``: the right and the left wheel's node ids (equal: one dual-axis drive, the wheels' node_id its
        axes 0 and 1); ``kind``: ``[controller] kind`` (the velocity kinds drive CSV, with ``velocity`` their
        loop's configuration); ``rated_torque`` [N m] (0: bring-up reads 0x6076); ``heartbeat_every`` [ticks]:
        the master's heartbeat period; ``consumer_ticks``: a node's heartbeat older than this stops the robot."""
        dual = nodes[0] == nodes[1]
        axes = (right.node_id, left.node_id) if dual else (0, 0)
        if dual and sorted(axes) != [0, 1]:
            raise ValueError(f"a dual-axis drive's wheels are its axes 0 and 1, got {axes}")
        for n in nodes:
            if not 1 <= n <= 127:
                raise ValueError(f"CANopen node ids are 1-127, got {n}")
        if velocity is None and kind in ("velocity", "hybrid"):
            raise ValueError(f"kind {kind!r} needs the velocity loop's configuration")
        self.io = io
        self.kind = kind
        self.velocity = velocity if kind in ("velocity", "hybrid") else None
        self.velocity_mode = self.velocity is not None
        self.hybrid = kind == "hybrid"
        self.mode = co.Mode.CSV if self.velocity_mode else co.Mode.CST
        self.nodes = nodes
        self.dual = dual
        self.master_id = master_id
        self.increments_per_turn = increments_per_turn
        self._inc = 1.0 / increments_per_turn  # increments -> turns
        self.watchdog_timeout = watchdog_timeout
        self.heartbeat_ms = heartbeat_ms
        self.eds = str(eds)
        self.rated_override = rated_torque
        lim = self.velocity.vel_limit if self.velocity is not None else 0.0
        wheels = []
        for cfg, node, axis in ((right, nodes[0], axes[0]), (left, nodes[1], axes[1])):
            layout = rpdo_layout(kind, axis)
            slot = io.tx_slot(pdo_cobs(node, axis)[0], layout.size)
            w = Cia402Wheel(cfg, node, axis, dual, layout, slot, lim)
            if rated_torque > 0.0:
                w.set_rated(rated_torque)
            wheels.append(w)
        self.right, self.left = wheels
        self._sync = io.tx_slot(co.SYNC, 0)
        # When the last SYNC went out [s, session clock]: both axes sample at it, so it is their feedback's time.
        self.sync_time = math.nan
        self._hb = io.tx_slot(co.HEARTBEAT + master_id, 1)
        self._hb.data[0] = _OPERATIONAL
        self._hb_every = float(heartbeat_every)
        self._consumer = float(consumer_ticks)
        self._silent_age = float(stale_periods) + 1.0
        self._route = [[_OTHER] * 32 for _ in range(64)]
        for code, w in ((_FB_R, self.right), (_FB_L, self.left)):
            _, fb, st = pdo_cobs(w.node, w.axis)
            self._route[fb >> 5][fb & 0x1F] = code
            self._route[st >> 5][st & 0x1F] = code + 2
        for k, node in enumerate(nodes[:1] if dual else nodes):
            for base, code in ((co.EMCY, _EMCY_0), (co.HEARTBEAT, _HB_0)):
                cob = base + node
                self._route[cob >> 5][cob & 0x1F] = code + k
        self.set_controlword(co.Command.ENABLE_OPERATION)
        self._on_frame = self.on_frame  # bound once
        self._io_poll = io.poll
        self._poll_bound = self.poll
        self._polls = float(0)
        self._sends = float(0)
        self._hb_due = float(0)
        self.silent = [False, False]  # per node: its heartbeat went quiet (stale)
        self.reset_counters()

    @classmethod
    def from_config(cls, io: FrameIO, cfg: RobotConfig) -> Cia402Drive:
        """The drives a robot configuration states (``[drive.cia402]``, ``[controller] kind``)."""
        c = cfg.drive.cia402
        h = cfg.controller.period
        eds = Path(c.eds)
        if not eds.is_absolute():
            eds = Path(cfg.source).parent / eds
        return cls(
            io,
            cfg.wheels.right,
            cfg.wheels.left,
            c.node_ids(),
            kind=cfg.controller.kind,
            velocity=cfg.controller.velocity,
            rated_torque=c.rated_torque,
            increments_per_turn=c.increments_per_turn,
            master_id=c.master_id,
            heartbeat_every=max(1, round(c.heartbeat_ms / 1000.0 / h)),
            consumer_ticks=c.consumer_time / h,
            stale_periods=cfg.drive.stale_periods,
            watchdog_timeout=cfg.drive.watchdog_timeout,
            heartbeat_ms=c.heartbeat_ms,
            eds=eds,
        )

    def reset_counters(self) -> None:
        super().reset_counters()
        self.emcy_frames = float(0)
        self._hb_at0 = self._polls  # the heartbeats' ages count from here
        self._hb_at1 = self._polls

    # --- commands ---------------------------------------------------------------------------------------------

    def set_controlword(self, cw: int) -> None:
        """The controlword both RPDOs carry from now on (enable operation; quick stop; disable voltage)."""
        for w in (self.right, self.left):
            w.data[0] = cw & 0xFF
            w.data[1] = cw >> 8

    def _torque(self, w: Cia402Wheel, tau: float) -> None:
        m = bounded(w, tau * w.to_motor_torque, w.limit)
        q = _round(m * w.to_permille)
        _put_i16(w.data, 2, q)
        m = q * w.from_permille  # what the drive decodes
        w.prev_motor_torque = w.motor_torque
        w.motor_torque = m
        w.applied = m / w.to_motor_torque

    def encode(self, tau_right: float, tau_left: float) -> None:
        """CST: the wheel torques [N m] as target torques (per mille of the rated torque, clamped to the torque
        limit; non-finite: 0); ``applied`` is what the RPDO carries mapped back to the wheel."""
        self._torque(self.right, tau_right)
        self._torque(self.left, tau_left)

    def _velocity(self, w: Cia402Wheel, speed: float, ff: float) -> None:
        data = w.data
        if self.hybrid:
            f = bounded(w, ff * w.to_motor_torque, w.limit)
            ff_sat = w.saturated
            q = _round(f * w.to_permille)
            _put_i16(data, 6, q)
            f = q * w.from_permille
        else:
            f = 0.0
            ff_sat = False
        v = bounded(w, speed * w.to_motor_vel, w.vel_limit)
        q = _round(v * self.increments_per_turn)
        _put_i32(data, 2, q)
        if ff_sat:
            w.saturated = True
        m = q * self._inc
        w.motor_vel = m
        w.applied_vel = m * w.to_wheel
        w.motor_ff = f
        w.applied_ff = f / w.to_motor_torque

    def encode_velocity(self, w_right: float, w_left: float, ff_right: float = 0.0, ff_left: float = 0.0) -> None:
        """CSV: the wheel speeds [rad/s] as target velocities [increments/s] (clamped to vel_limit; non-finite: 0),
        and with ``kind = "hybrid"`` the wheel torque feed-forwards [N m] as torque offsets 0x60B2 [per mille]."""
        self._velocity(self.right, w_right, ff_right)
        self._velocity(self.left, w_left, ff_left)

    def send(self) -> int:
        """Both RPDOs, the SYNC, and every ``heartbeat_every`` ticks the master's heartbeat; failed sends."""
        io = self.io
        failed = io.send(self.right.slot) + io.send(self.left.slot) + io.send(self._sync)
        self.sync_time = io.now()
        self._sends += 1.0
        if self._sends >= self._hb_due:
            self._hb_due = self._sends + self._hb_every
            failed += io.send(self._hb)
        return failed

    def send_heartbeat(self) -> int:
        """The master's heartbeat now (bring-up's waits)."""
        return self.io.send(self._hb)

    def zero(self) -> int:
        """The safe stop: the zero target (zero torque; zero velocity and offset) applied at a SYNC, then the
        controlword quick stop (0x02) at the next: the drives brake on their quick stop ramp (0x605A). Every later
        send carries the quick stop."""
        failed = Drive.zero(self)
        self.set_controlword(co.Command.QUICK_STOP)
        return failed + self.io.send(self.right.slot) + self.io.send(self.left.slot) + self.io.send(self._sync)

    # --- received ---------------------------------------------------------------------------------------------

    def feedback_frames(self) -> tuple[int, ...]:
        """Each axis's two TPDOs per SYNC: the feedback (position, velocity) and the state (statusword, torque,
        error code)."""
        return (co.feedback_layout(0).size, co.state_layout(0).size) * 2

    def poller(self) -> Callable[[], int]:
        return self._poll_bound

    def poll(self) -> int:
        """What arrived (:meth:`on_frame`), then the nodes' heartbeat ages against the consumer time."""
        n: int = self._io_poll(self._on_frame)
        polls = self._polls + 1.0
        self._polls = polls
        if polls - self._hb_at0 > self._consumer:
            self._quiet(0)
        if not self.dual and polls - self._hb_at1 > self._consumer:
            self._quiet(1)
        return n

    def _quiet(self, k: int) -> None:
        """Node ``k``'s heartbeat is older than the consumer time: its wheels' feedback counts as stale."""
        self.silent[k] = True
        for w in (self.right, self.left) if self.dual else ((self.right, self.left)[k],):
            w.age = max(w.age, self._silent_age)

    def on_frame(self, node_id: int, cmd_id: int, data: Any, dlc: int) -> int:
        """One received frame (the FrameIO's split of its id): routed by a table of small ints."""
        code = self._route[node_id][cmd_id]
        if code == _OTHER:
            self.other_frames += 1.0
            return 0
        if code <= _FB_L:
            if dlc < 8:
                self.bad_dlc += 1.0
                return 0
            w = self.right if code == _FB_R else self.left
            pos = data[0] + 256.0 * (data[1] + 256.0 * (data[2] + 256.0 * data[3]))
            if pos >= _TWO31:
                pos -= _TWO32
            vel = data[4] + 256.0 * (data[5] + 256.0 * (data[6] + 256.0 * data[7]))
            if vel >= _TWO31:
                vel -= _TWO32
            inc = self._inc
            pos *= inc
            vel *= inc
            if abs(vel) > w.speed_limit or abs(pos) > POSITION_LIMIT:
                self.out_of_range += 1.0
                return 0
            if w.age == 0.0:
                self.extra_feedback += 1.0
            k = w.to_wheel
            w.angle = k * pos
            w.speed = k * vel
            # The sampling instant is the SYNC the TPDO answers (both wheels at one instant, so time-aligned odometry,
            # D91, moves neither); before the loop's first SYNC, the receive time.
            t = self.sync_time
            w.rx_time = self.io.rx_time if math.isnan(t) else t
            w.age = 0.0
            w.received += 1.0
            return 1
        if code <= _ST_L:
            if dlc < 6:
                self.bad_dlc += 1.0
                return 0
            w = self.right if code == _ST_R else self.left
            lo = data[0]
            w.status_lo = lo
            w.status_hi = data[1]
            w.error_lo = data[4]
            w.error_hi = data[5]
            tq = data[2] + 256.0 * data[3]
            if tq >= 32768.0:
                tq -= 65536.0
            w.torque_target = tq * w.from_permille
            w.heartbeats += 1.0
            w.axis_error = lo & 0x08 != 0  # fault (and fault reaction active)
            if lo & 0x6F == 0x27:  # OPERATION ENABLED
                w.axis_state = _ENABLED
                w.fault = w.emcy_code != 0 or w.nmt_state != _OPERATIONAL
            else:
                w.axis_state = int(co.decode_state(lo))
                w.fault = True
            return 1
        if code <= _EMCY_1:
            self.emcy_frames += 1.0
            if dlc < 2:
                self.bad_dlc += 1.0
                return 0
            error = data[0] | (data[1] << 8)
            if error != 0:  # 0x0000: error reset (no error)
                for w in self._node_wheels(code - _EMCY_0):
                    w.emcy_code = error
                    w.fault = True
                    w.axis_error = True
            return 1
        k = code - _HB_0  # a heartbeat
        if k == 0:
            self._hb_at0 = self._polls
        else:
            self._hb_at1 = self._polls
        state = data[0] & 0x7F if dlc >= 1 else 0
        if state != _OPERATIONAL:
            for w in self._node_wheels(k):
                w.nmt_state = state
                w.fault = True
        return 1

    def _node_wheels(self, k: int) -> tuple[Cia402Wheel, ...]:
        if self.dual:
            return (self.right, self.left)
        return (self.right,) if k == 0 else (self.left,)

    def fault_text(self) -> str:
        """What the drives report, in words (the stop's reason): per faulted or silent wheel its node, axis, state,
        EMCY and heartbeat; "" if nothing."""
        parts = []
        for side, w in (("right", self.right), ("left", self.left)):
            bits = []
            if w.emcy_code:
                bits.append(f"EMCY error code 0x{w.emcy_code:04X}")
            if w.fault and w.axis_state != _ENABLED and w.heartbeats > 0.0:  # a state TPDO came
                sw = w.status_lo | (w.status_hi << 8)
                bits.append(f"statusword 0x{sw:04X}: {w.state.name.replace('_', ' ')}")
                err = w.error_lo | (w.error_hi << 8)
                if err:
                    bits.append(f"error code 0x{err:04X}")
            if w.nmt_state != _OPERATIONAL:
                bits.append(f"NMT {NMT_STATES.get(w.nmt_state, str(w.nmt_state))}")
            k = 0 if self.dual or side == "right" else 1
            if self.silent[k]:
                bits.append(f"no heartbeat for longer than the consumer time ({self._consumer:.0f} periods)")
            if bits:
                parts.append(f"{w.where} ({side} wheel): {', '.join(bits)}")
        return "; ".join(parts)

    def bringup(
        self,
        clock: Callable[[], float],
        sleep: Callable[[float], None],
        timeouts: Any,
        on_line: Callable[[str], None] | None = None,
    ) -> Bringup:
        from wmr_rt.drive.cia402_bringup import Cia402Bringup

        return Cia402Bringup(self, clock, sleep, timeouts, on_line)
