"""The plant emulator: the robot plant plus two emulated ODrive axes on one CAN bus.

:class:`DriveEmulator` owns the plant (true parameters, RK4) and the two :class:`~firmware_model.odrive_axis.ODriveAxis`
nodes. Its time moves only through :meth:`DriveEmulator.advance_to`, so the same object runs

- in **lockstep** (simulated time: the caller advances it one control period after that period's commands have
  arrived, then the axes publish feedback; deterministic, faster than real time), or
- in **real time** (:class:`RealtimeEmulator`: its own thread and fixed-rate scheduler on the wall clock, as
  hardware runs).

Torque mode integrates the plant one control period at a time with the drives' torques held (they change only
with a frame). In velocity mode an axis's torque follows the wheel's velocity at the drive's own loop rate (8 kHz),
so :meth:`DriveEmulator.advance_to` interleaves the axes' velocity PI (:meth:`ODriveAxis.control_update`) with plant
steps of one drive cycle each: feedback to the axes, their PI, one cycle of the plant with those torques.

With the scenario's encoder model (``[emulator] encoder_cpr`` > 0) every drive cycle runs, in either mode and armed
or not (the firmware's encoder runs in every state): the axes' PI (velocity mode only), one cycle of the plant, the
true motor positions to the axes and their encoder PLL (:meth:`ODriveAxis.encoder_update`), so the estimates the PI
uses and the encoder frames carry are the PLL's at the drive's rate. Without it (``encoder_cpr = 0``, the default)
the two loops above run exactly as before.

Transports: :class:`PythonCanPort` (any python-can bus: the in-process one of :mod:`hil.inprocess_bus`, the
built-in ``virtual`` one, ``socketcan``) and, in
:mod:`hil.slcan_server`, an slcan (Lawicel) adapter presented on a pseudo-terminal.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Mapping
from dataclasses import replace
from typing import Any

from firmware_model.odrive_axis import ODRIVE3_LOOP_RATE, AxisConfig, ODriveAxis
from hil.plant import DiffDrivePlant
from hil.profiles import HardwareProfile, get_profile
from hil.scenario import Scenario
from wmr_rt.config.controller import VELOCITY_LOOP_KINDS, WheelConfig
from wmr_rt.drive.odrive_can import BROADCAST_NODE_ID, AxisState, Version
from wmr_rt.loop.scheduler import FixedRateScheduler

_TWO_PI = 2.0 * math.pi
_CLOSED_LOOP = AxisState.CLOSED_LOOP_CONTROL

Emit = Callable[[int, bytes], None]


class DriveEmulator:
    """Plant + two axes. ``emit`` puts the axes' frames on the bus; :meth:`on_frame` takes the bus's frames."""

    def __init__(
        self,
        sc: Scenario,
        emit: Emit,
        version: Version = Version.V0_6,
        encoder_period: float | None = None,
        heartbeat_period: float = 0.1,
        watchdog_timeout: float = 0.0,
        torques_period: float = 0.01,
        loop_rate: float = ODRIVE3_LOOP_RATE,
        emit_at: Callable[[int, bytes, float], None] | None = None,
        saved: Mapping[str, Any] | None = None,
    ) -> None:
        """``watchdog_timeout`` [s]: the axes' watchdog (0, the vendor's default: off). ``saved``: fields of
        :class:`~firmware_model.odrive_axis.AxisConfig` that replace the axes' saved configuration (e.g.
        ``control_mode``, ``startup_closed_loop_control``; default: torque control with PASSTHROUGH input, as
        odrivetool configures a drive for torque control).

        ``loop_rate`` [Hz]: the drives' controller rate (a whole multiple of the control rate). With ``[controller]
        kind = "velocity"`` the axes are configured with its ``vel_limit``, as odrivetool would configure the
        robot's drives; their gains come over the bus (bring-up's Set_Vel_Gains). ``emit_at(can_id, data, t)``: how a
        frame reaches the robot with its arrival time off the profile's wire (the in-process bus's ``send_data``
        with a timestamp); without it such frames go out through ``emit``, stamped by the bus."""
        self.scenario = sc
        self._emit = emit
        self._emit_at = emit_at
        self.wire: Any = None  # a hardware profile's bus (hil.wire.CanWire), set up with the axes' clocks
        robot = sc.robot
        self.h = sc.controller.period
        self.substeps = sc.sim.plant_substeps
        cycles = self.h * loop_rate
        if not (round(cycles) >= 1 and abs(cycles - round(cycles)) <= 1e-6 * cycles):
            raise ValueError(
                f"the drives' loop rate {loop_rate:g} Hz must be a whole multiple of the control rate {1 / self.h:g} Hz"
            )
        self.cycles = round(cycles)  # drive cycles per control period
        self.cycle = self.h / self.cycles  # [s]
        # RK4 steps per drive cycle (velocity mode, the encoder model): at least the torque mode's per period, spread
        # over the cycles.
        self.cycle_substeps = max(1, -(-self.substeps // self.cycles))
        ctrl = sc.controller
        vel_limit = ctrl.velocity.vel_limit if ctrl.kind in VELOCITY_LOOP_KINDS else math.inf
        #: the hardware profile (hil.profiles): ``ideal`` runs the paths below as they always ran
        self.profile: HardwareProfile = get_profile(sc.profile)
        prof = self.profile
        #: a profile with a motor model: every drive cycle through the firmware's torque path (_advance_profile)
        self.realistic = not prof.ideal
        if self.realistic:
            version = prof.firmware
            loop_rate = prof.drive_rate
            cycles = self.h * loop_rate
            if not (round(cycles) >= 1 and abs(cycles - round(cycles)) <= 1e-6 * cycles):
                raise ValueError(
                    f"profile {prof.name}: the drives' loop rate {loop_rate:g} Hz must be a whole multiple of the "
                    f"control rate {1 / self.h:g} Hz"
                )
            self.cycles = round(cycles)
            self.cycle = self.h / self.cycles
        em = sc.emulator
        #: the axes run the encoder model (``[emulator] encoder_cpr`` > 0): every drive cycle is emulated
        self.encoder_model = em.encoder_cpr > 0
        self.plant: Any = DiffDrivePlant(sc.theta_true, robot.r, robot.b, robot.a)
        if self.realistic:
            self.plant = make_plant(sc, prof)
        init = sc.initial
        self.plant.reset(init.x, init.y, init.heading, init.v, init.omega)
        self.wheels: tuple[WheelConfig, WheelConfig] = (sc.wheels.right, sc.wheels.left)
        enc = self.h if encoder_period is None else encoder_period
        self.axes = [
            ODriveAxis(
                AxisConfig(
                    node_id=w.node_id,
                    version=version,
                    torque_limit=w.torque_limit,
                    heartbeat_period=heartbeat_period,
                    encoder_period=enc,
                    torques_period=torques_period,  # 0.6 only: the torque setpoint the drive applies
                    watchdog_timeout=watchdog_timeout,
                    vel_limit=vel_limit,
                    loop_rate=loop_rate,
                    encoder_cpr=em.encoder_cpr,
                    pll_bandwidth=em.pll_bandwidth,
                    **(saved or {}),
                ),
                emit,
            )
            if not self.realistic
            else ODriveAxis(
                replace(
                    _profile_axis(prof, w, version, heartbeat_period, watchdog_timeout, torques_period, encoder_period),
                    **(saved or {}),
                ),
                self._axis_emit,
            )
            for w in self.wheels
        ]
        # wheel rad -> motor turns, per wheel (what publish_feedback multiplies by)
        self._to_turns = tuple(w.direction * w.gear_ratio / _TWO_PI for w in self.wheels)
        self.now = 0.0
        self._lock = threading.Lock()  # real-time mode: bus thread and emulator thread
        # Bound once: ``with lock`` builds two method objects per use (an allocation each, every frame).
        self._acquire = self._lock.acquire
        self._release = self._lock.release
        self.publish_feedback()
        for axis in self.axes:
            axis.init_encoder()  # the encoder model, if any, starts on the plant's initial state
        if self.realistic:
            self._setup_profile_timing()

    @property
    def right(self) -> ODriveAxis:
        """The right wheel's axis."""
        return self.axes[0]

    @property
    def left(self) -> ODriveAxis:
        """The left wheel's axis."""
        return self.axes[1]

    def publish_feedback(self) -> None:
        """Tell each axis its motor's true position and velocity from the plant's wheels."""
        p = self.plant
        k_right, k_left = self._to_turns
        v = p.v
        bw = p.b * p.omega
        r = p.r
        right, left = self.axes
        # The plant's w_right and w_left, inlined (the same expressions, so the same floats).
        right.set_feedback(k_right * p.theta_right, k_right * ((v + bw) / r))
        left.set_feedback(k_left * p.theta_left, k_left * ((v - bw) / r))

    def wheel_torques(self) -> tuple[float, float]:
        """The wheel torques the two motors apply now [N m]."""
        right, left = self.wheels
        return (
            self.axes[0].torque * right.direction * right.gear_ratio,
            self.axes[1].torque * left.direction * left.gear_ratio,
        )

    def advance_to(self, t: float) -> None:
        """Integrate the plant in control periods up to ``t`` [s] with the torques being applied, then let the
        axes run their watchdogs and cyclic messages at ``t``. With an axis armed in velocity mode, each period is
        :attr:`cycles` drive cycles (:meth:`_advance_cycles`); with the encoder model, always."""
        self._acquire()
        try:
            h = self.h
            limit = t - 0.5 * h
            if self.now < limit:
                right, left = self.axes
                if self.realistic:
                    self._advance_profile(limit)
                elif self.encoder_model:
                    self._advance_cycles(limit, encoder=True)
                elif right.velocity_mode or left.velocity_mode:
                    self._advance_cycles(limit, encoder=False)
                else:
                    tau_r, tau_l = self.wheel_torques()
                    step = self.plant.step
                    substeps = self.substeps
                    now = self.now
                    while now < limit:
                        step(tau_r, tau_l, h, substeps)
                        now += h
                        self.now = now
            if self.realistic:
                self._advance_clocks(t)  # the axes on their own clocks; the plant's feedback is theirs already
                self._wire_deliver(t)
            else:
                self.publish_feedback()
                right, left = self.axes
                right.advance(t)
                left.advance(t)
        finally:
            self._release()

    def _advance_cycles(self, limit: float, encoder: bool) -> None:
        """Control periods until ``limit`` [s], each of :attr:`cycles` drive cycles: the one loop of the velocity
        PI and of the encoder model. Each cycle: each axis's velocity PI (:meth:`ODriveAxis.control_update`: nothing
        for an axis in torque mode or disarmed), one cycle of the plant with the torques the axes apply (torque
        mode: the held torque inputs), then the plant's wheels to the axes (:meth:`publish_feedback`).

        Without the encoder model (``encoder`` False: an axis armed in velocity mode) the PI sees the plant's state
        at the cycle's start: published before the first cycle and at the end of each (the next one's start). With
        it, each cycle is the firmware's control cycle at its start instant, and at its end the axes' encoder PLL
        runs too (:meth:`ODriveAxis.encoder_update`): the estimates at a period's end, which the encoder frames carry,
        are the PLL's of that instant, and the next period's first PI cycle sees the robot's new command, as the
        ideal velocity loop does."""
        right, left = self.axes
        k_right = self.wheels[0].direction * self.wheels[0].gear_ratio  # motor N m -> wheel N m
        k_left = self.wheels[1].direction * self.wheels[1].gear_ratio
        step = self.plant.step
        publish = self.publish_feedback
        update_right = right.control_update
        update_left = left.control_update
        encoder_right = right.encoder_update
        encoder_left = left.encoder_update
        cycles = self.cycles
        dt = self.cycle
        sub = self.cycle_substeps
        h = self.h
        now = self.now
        if not encoder:
            publish()
        while now < limit:
            k = 0
            while k < cycles:
                update_right()
                update_left()
                step(right.torque * k_right, left.torque * k_left, dt, sub)
                publish()
                if encoder:
                    encoder_right()
                    encoder_left()
                k += 1
            now += h
            self.now = now

    # --- hardware profiles (hil.profiles): every drive cycle, the drives on their own clocks --------------------

    def _setup_profile_timing(self) -> None:
        """The drives' own clocks (:func:`hil.wire.drive_clocks`: a phase within the control period and a drift, drawn
        from the profile's seed) and the wire (:class:`hil.wire.CanWire` at the profile's bit rate) between the drives
        and the robot: every frame either way takes its time on it, by arbitration. From here on the axes' frames go
        straight onto the wire (``emit`` is :meth:`hil.wire.CanWire.send`, ready at its ``t_send``: the instant the
        emulator sends at, set before every call that may send)."""
        from hil.wire import CanWire, drive_clocks

        prof = self.profile
        bus = prof.bus
        assert bus is not None
        self.clocks = drive_clocks(bus.seed, 2, bus.drift_ppm, period=self.h)
        self.wire = wire = CanWire(bus.bitrate)
        for axis in self.axes:
            axis.emit = wire.send
        # The wire's sinks: frames to the robot straight to the bus's send_data when it takes a timestamp.
        self._robot_sink: Callable[[int, bytes, float], None] = (
            self._emit_at if self._emit_at is not None else self._to_robot
        )
        self._due = [0.0, 0.0]  # each axis's next cyclic message, in emulator time
        self._advance_clocks(self.now)

    def _advance_clocks(self, t: float) -> None:
        """The axes' watchdogs and cyclic messages at emulator time ``t`` (a control period's end), each on its own
        clock; their next due instants in emulator time. Their frames go onto the wire at ``t``.
        (:class:`hil.wire.DriveClock`'s ``local`` and ``global_``, inlined.)

        An axis with nothing due by its own clock (no message within :meth:`ODriveAxis.advance`'s 1e-9 s of
        tolerance, its watchdog not expiring) only takes its time (``axis.now``: what a frame's arrival feeds the
        watchdog with): :meth:`ODriveAxis.advance` would do nothing else, and the call is most of this method's
        cost. Otherwise :meth:`ODriveAxis.advance` runs, as it did every period."""
        self.wire.t_send = t
        due = self._due
        axes = self.axes
        clocks = self.clocks
        for i in (0, 1):  # a constant tuple: no range object per call
            axis = axes[i]
            clock = clocks[i]
            local = (t - clock.phase) * clock.rate
            nxt = axis.next_due()
            wd = axis.cfg.watchdog_timeout
            if local >= nxt - 1e-9 or (wd > 0.0 and axis.state == _CLOSED_LOOP and local - axis.last_fed > wd + 1e-12):
                axis.advance(local)
                nxt = axis.next_due()
            else:
                axis.now = local
            due[i] = clock.phase + nxt / clock.rate if nxt < math.inf else math.inf

    def _advance_due(self, t: float) -> None:
        """Within a control period, at a drive cycle's instant ``t``: the axes whose next cyclic message is due by
        ``t`` (:attr:`_due`) advance to it on their own clocks (:meth:`_advance_clocks` for one axis)."""
        self.wire.t_send = t
        due = self._due
        axes = self.axes
        clocks = self.clocks
        for i in (0, 1):  # a constant tuple: no range object per call
            axis = axes[i]
            if t >= due[i]:
                clock = clocks[i]
                axis.advance((t - clock.phase) * clock.rate)
                nxt = axis.next_due()
                due[i] = clock.phase + nxt / clock.rate if nxt < math.inf else math.inf

    def _axis_emit(self, can_id: int, data: bytes) -> None:
        """An axis's frame before the wire is set up (during construction: the axes do not send then)."""
        self._emit(can_id, data)

    def _to_robot(self, can_id: int, data: bytes, arrival: float) -> None:
        """A frame off the wire to the robot, through a bus that stamps it itself (no ``emit_at``)."""
        self._emit(can_id, data)

    def _to_drives(self, can_id: int, data: bytes, is_remote: bool) -> None:
        """A frame off the wire to the drives: the axis it addresses takes it now."""
        right, left = self.axes
        wire = self.wire
        wire.t_send = wire.resolved  # its replies are sent now
        if (can_id >> 5) & 0x3F == right.node_id:
            right.on_frame(can_id, data, is_remote)
        else:
            left.on_frame(can_id, data, is_remote)

    def _wire_deliver(self, t: float) -> None:
        """The wire up to emulator time ``t``: every frame whose transmission ended by then reaches its side. Before
        the wire's next event nothing ends or starts: only its resolved time moves (what
        :meth:`hil.wire.CanWire.deliver` would do then)."""
        wire = self.wire
        # The cycles' summed instants may round a hair past the period's end: time never goes back on the wire.
        t = max(t, wire.resolved)
        if t >= wire.next_due:
            wire.deliver(t, self._to_drives, self._robot_sink)
        else:
            wire.resolved = t

    def _advance_profile(self, limit: float) -> None:
        """A hardware profile: control periods until ``limit`` [s], each of :attr:`cycles` drive cycles and one step
        of the plant (decision D76).

        Each drive cycle is the firmware's (:meth:`ODriveAxis.drive_cycle`: the encoder PLL on the motor's position
        at the cycle's instant, the torque path, the motor model); whatever cyclic message an axis's own clock has
        due goes out at its instant. The plant then integrates the period with the rotor torques' mean over its
        cycles, through the gearbox (ratio, efficiency; backlash is the plant's). Within the period the motors'
        positions the PLL reads are the period's start state moved on at its speed (the plant's exact state again at
        the period's end): at the profiles' accelerations that is far below one encoder count."""
        right, left = self.axes
        k_right = self.wheels[0].direction * self.wheels[0].gear_ratio * self.profile.gear_efficiency / self.cycles
        k_left = self.wheels[1].direction * self.wheels[1].gear_ratio * self.profile.gear_efficiency / self.cycles
        to_right, to_left = self._to_turns
        p = self.plant
        step = p.step
        cycle_right = right.drive_cycle
        cycle_left = left.drive_cycle
        due = self._due
        wire = self.wire
        cycles = self.cycles
        dt = self.cycle
        h = self.h
        now = self.now
        while now < limit:
            pos_r = right.motor_pos
            pos_l = left.motor_pos
            vel_r = right.motor_vel
            vel_l = left.motor_vel
            sum_r = 0.0
            sum_l = 0.0
            k = 0
            t = now
            while k < cycles:
                sum_r += cycle_right()
                sum_l += cycle_left()
                k += 1
                t += dt
                if k < cycles:
                    tau = k * dt
                    right.motor_pos = pos_r + vel_r * tau
                    left.motor_pos = pos_l + vel_l * tau
                if t >= wire.next_due:
                    self._wire_deliver(t)
                if t >= due[0] or t >= due[1]:
                    self._advance_due(t)
            step(sum_r * k_right, sum_l * k_left, h)
            right.motor_pos = to_right * p.theta_right  # set_feedback (with an encoder model), inlined
            right.motor_vel = to_right * p.w_right
            left.motor_pos = to_left * p.theta_left
            left.motor_vel = to_left * p.w_left
            now += h
            self.now = now

    def on_frame(self, can_id: int, data: bytes | bytearray, is_remote: bool = False) -> None:
        """A frame from the bus, for whichever axis it addresses (``data`` is read during the call only: it may be
        the sender's own buffer, see :meth:`PythonCanPort.direct`)."""
        self._acquire()
        try:
            wire = self.wire
            if wire is not None:  # a profile's bus: the frame takes its time on the wire first (_to_drives)
                if is_remote:
                    wire.submit(self.now, can_id, data, False, True)
                else:
                    wire.submit(self.now, can_id, data, False)
                return
            right, left = self.axes
            # The first axis the frame addresses takes it (ODriveAxis.on_frame answers False for another node).
            node = (can_id >> 5) & 0x3F
            if node == right.node_id:
                right.on_frame(can_id, data, is_remote)
                if node == BROADCAST_NODE_ID:  # the right ODrive is unaddressed: a broadcast is the left's too
                    left.on_frame(can_id, data, is_remote)
            elif node == BROADCAST_NODE_ID:  # 0.6: every ODrive takes it (discovery, addressing, reboot)
                right.on_frame(can_id, data, is_remote)
                left.on_frame(can_id, data, is_remote)
            else:
                left.on_frame(can_id, data, is_remote)
        finally:
            self._release()


def _profile_axis(
    prof: HardwareProfile,
    w: WheelConfig,
    version: Version,
    heartbeat_period: float,
    watchdog_timeout: float,
    torques_period: float,
    encoder_period: float | None,
) -> AxisConfig:
    """The axis configuration of a hardware profile's drive: its firmware, saved configuration, encoder and motor;
    the node id, torque limit and watchdog as the robot's configuration has them set."""
    saved = prof.saved
    enc = prof.encoder
    assert saved is not None and enc is not None and prof.motor is not None
    return AxisConfig(
        node_id=w.node_id,
        version=version,
        torque_limit=w.torque_limit,
        heartbeat_period=saved.heartbeat_period if heartbeat_period > 0.0 else 0.0,
        encoder_period=saved.encoder_period if encoder_period is None else encoder_period,
        torques_period=torques_period,
        watchdog_timeout=watchdog_timeout,
        firmware=prof.firmware_version,
        bus_voltage=prof.motor.vbus_voltage,
        vel_gain=saved.vel_gain,
        vel_integrator_gain=saved.vel_integrator_gain,
        vel_limit=saved.vel_limit,
        loop_rate=prof.drive_rate,
        torque_constant=prof.motor.torque_constant,
        encoder_cpr=enc.cpr,
        pll_bandwidth=enc.bandwidth,
        motor=prof.motor,
    )


def make_plant(sc: Scenario, prof: HardwareProfile) -> Any:
    """The plant of a hardware profile: the rigid body of the scenario's ``[plant]`` with the profile's realism
    (:class:`hil.plant_real.RealPlant`), stepped one drive cycle at a time (``step(tau_right, tau_left, dt)``)."""
    from hil.plant_real import PlantRealism, RealPlant

    robot = sc.robot
    return RealPlant(sc.theta_true, robot.r, robot.b, robot.a, PlantRealism(**prof.plant))


class PythonCanPort:
    """Connects a :class:`DriveEmulator` to a python-can bus. On an :class:`~hil.inprocess_bus.InProcessBus`,
    the axes' frames go out through its ``send_data`` (the same frame, without a Message in between): :attr:`emit`
    is that method itself, and the bus counts them."""

    def __init__(self, bus: Any) -> None:
        import can

        self._can = can
        self.bus = bus
        self.emulator: DriveEmulator | None = None
        self._frames_out = 0
        self._frames_in = 0
        self._delivered: Callable[[], int] | None = None  # direct(): the bus's count of the frames it handed over
        self._messages: dict[int, Any] = {}
        send_data = getattr(bus, "send_data", None)
        self._bus_counts = send_data is not None
        if send_data is not None:
            self.emit = send_data  # type: ignore[method-assign]
        self._drain: Callable[[Callable[[int, bytes, bool], object]], int] | None = getattr(bus, "drain_frames", None)

    @property
    def frames_in(self) -> int:
        """Frames delivered to the emulator (:meth:`pump`; after :meth:`direct`, the bus counts them too)."""
        return self._frames_in + (0 if self._delivered is None else self._delivered())

    @frames_in.setter
    def frames_in(self, n: int) -> None:
        self._frames_in = n - (0 if self._delivered is None else self._delivered())

    @property
    def frames_out(self) -> int:
        """Frames sent to the bus (:meth:`emit`, or the in-process bus's ``send_data`` counting them)."""
        return self._frames_out + (int(self.bus.data_frames_sent) if self._bus_counts else 0)

    def emit(self, can_id: int, data: bytes) -> None:
        """Send an axis's frame (one reused Message per id: python-can copies it on send anyway)."""
        msg = self._messages.get(can_id)
        if msg is None or len(msg.data) != len(data):
            msg = self._can.Message(arbitration_id=can_id, data=data, is_extended_id=False)
            self._messages[can_id] = msg
        else:
            msg.data[:] = data
        self.bus.send(msg)
        self._frames_out += 1

    def direct(self) -> bool:
        """On an :class:`~hil.inprocess_bus.InProcessBus`, take each frame for the emulator at its send, in the
        sender's thread (:meth:`~hil.inprocess_bus.InProcessBus.deliver_to`): for lockstep, where :meth:`pump` would
        hand over the same frames in the same order right after; returns whether the bus could."""
        deliver_to = getattr(self.bus, "deliver_to", None)
        if deliver_to is None:
            return False
        emulator = self.emulator
        assert emulator is not None
        n = self.frames_in
        bus = self.bus
        self._delivered = lambda: bus.frames_delivered  # the bus counts the frames it hands over
        self.frames_in = n
        # The emulator's own handler, with no call in between. A DriveEmulator reads each payload during the call: it
        # gets the sender's buffer, uncopied; a fault injector keeps frames (delays them): it gets copies.
        deliver_to(emulator.on_frame, copy=not isinstance(emulator, DriveEmulator))
        return True

    def pump(self, timeout: float = 0.0) -> int:
        """Deliver every received frame to the emulator; waits up to ``timeout`` for the first one."""
        emulator = self.emulator
        assert emulator is not None
        on_frame = emulator.on_frame
        drain = self._drain
        if drain is not None and timeout == 0.0:  # an in-process bus: the same frames, without the Messages
            n = drain(on_frame)
            self._frames_in += n
            return n
        recv = self.bus.recv
        n = 0
        msg = recv(timeout)
        while msg is not None:
            if not (msg.is_extended_id or msg.is_error_frame):
                on_frame(msg.arbitration_id, bytes(msg.data), msg.is_remote_frame)
                n += 1
            msg = recv(0.0)
        self._frames_in += n
        return n


class RealtimeEmulator:
    """Runs a :class:`DriveEmulator` on the wall clock in its own thread, at its own fixed rate."""

    def __init__(self, emulator: DriveEmulator, pump: Callable[[], int], period: float | None = None) -> None:
        self.emulator = emulator
        self.pump = pump
        self.period = emulator.h if period is None else period
        self.scheduler = FixedRateScheduler(self.period, max_consecutive_overruns=1 << 30)
        self.thread = threading.Thread(target=self._run, name="wmr-rt-emulator", daemon=True)
        self.error: BaseException | None = None
        self._t0 = 0.0

    def _tick(self, t: float) -> int:
        self.pump()
        self.emulator.advance_to(t)
        return 0

    def _run(self) -> None:
        try:
            self.scheduler.run(self._tick)
        except BaseException as exc:  # reported by stop()
            self.error = exc

    def start(self) -> None:
        """Start the emulator thread."""
        self.thread.start()

    @property
    def max_gap(self) -> float:
        """The longest time [s] between two of the emulator's ticks so far: its worst stall plus a period."""
        return self.scheduler.stats.max_gap

    def stop(self) -> None:
        """Stop the thread and re-raise anything it died of."""
        self.scheduler.request_stop()
        self.thread.join(timeout=5.0)
        if self.error is not None:
            raise RuntimeError(f"emulator thread failed: {self.error!r}") from self.error
