"""One control tick over the bus: feedback frames -> control step -> torque frames.

``ControlLoop.tick(t)`` is the function the :class:`~wmr_rt.loop.scheduler.FixedRateScheduler` calls every period.
Per tick it (0) checks the time since its last torque command (a stalled loop: zero torque and a safe stop
``command_gap``), (1) ages the feedback, (2) delivers every frame received since the last tick to the drive
decoder, (3) checks that both wheels' feedback is fresh, (4) runs :meth:`Controller.step`, (5) encodes the
wheel torques into the preallocated command frames, hands the drive-applied torques back to the identification
filter, checks the time since the last send again (a stall inside this tick, after (0): a late command is not
sent, the stop's zero torque is) and sends the frames, time-stamping the send. So ``command_gap`` is the gap
between consecutive sends, wherever in the tick they fall. It raises nothing for expected faults and allocates
nothing in steady state (test: ``tests/test_allocation.py``). A fault (stale feedback, a failed send, a NaN)
commands zero torque, latches the controller's safe stop and returns its status, which ends the scheduler's loop.

The drives are any family of the drive interface (:class:`~wmr_rt.drive.interface.Drive`: CAN Simple's frames,
ODrive ASCII's lines); step (2) is the family's :meth:`~wmr_rt.drive.interface.Drive.poller`, bound once.

With ``[controller.odometry] align`` (decision D91) step (4) hands the controller each wheel's angle brought to one
instant, the later of the two feedback receive times (or the tick's start, ``instant = "tick"``), by
:func:`~wmr_rt.law.odometry.wheel_angle_at`: the drives sample their wheels on their own clocks.

With ``[controller] kind = "velocity"`` (drives in velocity mode) step (5) encodes the
controller's wheel speed setpoints into Set_Input_Vel frames instead, and records the torques the drives report;
every stop path then commands zero velocity (zero torque feedforward) where it commanded zero torque, and the
session's shutdown follows with IDLE as in torque mode. ``kind = "hybrid"`` is the same with the controller's torque
feedforward in those frames (clamped to the drives' torque limits) and the drives' reported torques (estimated
where the drives report none) handed to the identification filter.

Under a scheduler with ``tick_on = "feedback"`` (decision D85) the scheduler calls :meth:`ControlLoop.wait_feedback`
before each tick: it does (1) and (2) itself, from half a period before the deadline, until both wheels have a new
encoder estimate (one received since the last tick's poll: "the new cycle") or the fallback instant, blocking on the
bus (:meth:`FrameIO.wait`) between polls; the tick then polls once more and goes on from (3). The scheduler's stop
request wakes the wait (:meth:`FrameIO.wake`). Either way each tick's feedback age goes to the scheduler's
:class:`~wmr_rt.loop.stats.LoopStats` (:meth:`~wmr_rt.loop.stats.LoopStats.record_age`) and to the telemetry.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from wmr_rt import status
from wmr_rt.drive.interface import Drive
from wmr_rt.flightlog.producer.telemetry import TelemetrySource
from wmr_rt.law.controller import Controller
from wmr_rt.law.odometry import wheel_angle_at
from wmr_rt.loop.scheduler import FixedRateScheduler, LoopResult
from wmr_rt.loop.stats import LoopStats
from wmr_rt.status import Status

#: :attr:`Status.OK` as a module global for the per-step path: an IntEnum member looked up on its class costs about
#: 70 ns on CPython 3.11, a global about 20 (the same member under a private name, not a second code).
_OK = Status.OK

Hook = Callable[[float, "ControlLoop"], None]
_NAN = float("nan")
_INF = float("inf")


class ControlLoop:
    """The controller and its two drives, driven one tick at a time."""

    def __init__(
        self,
        controller: Controller,
        drive: Drive,
        stale_ticks: int = 5,
        command_gap: float = float("inf"),
        telemetry: TelemetrySource | None = None,
        stop_on_recorder_failure: bool = True,
    ) -> None:
        """``telemetry``: where every step is recorded (the flight recorder's source; None: not recorded).
        ``stop_on_recorder_failure``: a recorder failure is a safe stop (RECORDER_FAILED), else the loop drives on
        without a log."""
        if stale_ticks < 1:
            raise ValueError(f"stale_ticks must be >= 1, got {stale_ticks}")
        if not command_gap > 0.0:
            raise ValueError(f"command_gap must be > 0 s, got {command_gap}")
        if controller.velocity_kind != drive.velocity_mode:
            raise ValueError(
                f"the controller's kind {controller.cfg.kind!r} needs drives in "
                f"{'velocity' if controller.velocity_kind else 'torque'} mode, got "
                f"{'velocity' if drive.velocity_mode else 'torque'} mode"
            )
        self.controller = controller
        self.drive = drive
        self.velocity = drive.velocity_mode  # Set_Input_Vel commands instead of Set_Input_Torque
        self.hybrid = controller.hybrid  # kind = "hybrid": the torque feedforward, the drives' torques to the bank
        self.period = controller.period  # [s] for the drives' torque estimate (estimate_drive_torques)
        self.io = drive.io
        self.stale_ticks = float(stale_ticks)  # feedback older than this many periods is stale
        # [s] on the scheduler's clock: the longest time allowed since the last torque command sent; the time is
        # read only under a scheduler (run()), so a tick called by hand does not check it.
        self.command_gap = float(command_gap)
        self._clock: Callable[[], float] | None = None
        self._last_command = 0.0  # the clock when the last torque command was sent
        self.max_command_gap = 0.0  # [s] the longest time between two torque commands seen this run
        self.stop_gap = 0.0  # [s] the gap that stopped the loop (command_gap)
        self.frames_in = 0.0
        self.missed_feedback = 0.0  # wheel-ticks without a new encoder estimate (not yet stale)
        self.saturated_ticks = 0.0  # ticks with either command clamped to its drive's torque limit
        self.ticks = 0.0
        self.stop_time = 0.0  # loop time [s] of the safe stop
        # The wheels as the stop found them (shutdown's frames change them afterwards): for describe_stop().
        self.stop_age_right = self.stop_age_left = 0.0
        self.stop_fault_right = self.stop_fault_left = False
        self.stop_error_right = self.stop_error_left = False
        self.stop_state_right = self.stop_state_left = 0
        self._poll: Callable[[], int] = drive.poller()  # bound once: no method object per tick
        # [controller.odometry] (D91): each wheel's angle brought to one instant (the later of the two receive times,
        # or the tick's start) before the odometry integrates it, by at most max_age periods.
        odo = controller.cfg.odometry
        self.align_odometry = odo.align
        self.align_to_tick = odo.instant == "tick"
        self.align_max_age = odo.max_age * controller.period  # [s]
        self.status: int = Status.NOT_ACTIVE
        self.telemetry = telemetry  # records every step (flight recorder)
        # What a recorder failure does: stop (a safe stop, RECORDER_FAILED) or drive on without a log.
        self.stop_on_recorder_failure = stop_on_recorder_failure
        self.recorder_failed_at = float("nan")  # loop time [s] the loop first saw the recorder's failure
        self.stats: LoopStats | None = None  # the scheduler's accounting, for the telemetry
        self._t = 0.0
        # [us] per wheel: the tick's start on the session's clock less the receive time of the encoder estimate the
        # step used (FrameIO.rx_time; NaN for a tick called by hand, without the scheduler's clock, or before any
        # estimate). A frame that arrived between the tick's start and its poll gives a small negative age.
        self.feedback_age_right = _NAN
        self.feedback_age_left = _NAN
        self._aged = False  # wait_feedback() did this tick's age_tick() already
        self._scheduler: FixedRateScheduler | None = None  # under run(): whose stop request ends a feedback wait
        self._sleep: Callable[[float], None] | None = None  # the scheduler's sleep (a wait on a bus that cannot block)

    def on_frame(self, node_id: int, cmd_id: int, data: Any, dlc: int) -> int:
        """A frame handler for a harness's own poll (CAN Simple): the drives' decoder
        (:meth:`DriveIO.on_frame <wmr_rt.drive.wheels.DriveIO.on_frame>`)."""
        on_frame: Callable[[int, int, Any, int], int] = getattr(self.drive, "on_frame")  # noqa: B009 - CAN only
        return on_frame(node_id, cmd_id, data, dlc)

    @property
    def other_frames(self) -> float:
        """Frames for other nodes or commands since :meth:`activate` (counted, left alone)."""
        return self.drive.other_frames

    def activate(self, x_a: float, y_a: float, phi: float) -> None:
        """Start the controller from the pose of Pa and the wheels' current feedback."""
        d = self.drive
        self.controller.activate(x_a, y_a, phi, d.right.angle, d.left.angle)
        d.reset_counters()  # what bring-up's frames did is not the loop's
        d.right.age = d.left.age = 0.0
        d.right.received = float(0)
        d.left.received = float(0)
        # float(0), not the literal: each counter owns its float, so its first += frees the old object (the
        # shared 0.0 constant would stay alive and the new float could cost a malloc mid-run).
        self.missed_feedback = float(0)
        self.saturated_ticks = float(0)
        self.ticks = float(0)
        self.status = Status.OK

    def tick(self, t: float) -> int:
        """One period at time t [s]. Returns a :mod:`wmr_rt.status` code (non-zero: stop)."""
        drive = self.drive
        ctrl = self.controller
        self._t = t
        clock = self._clock
        start = _NAN
        if clock is not None:
            start = clock()
            gap = start - self._last_command
            if gap > self.max_command_gap:  # noqa: PLR1730 - no max(): it allocates nothing new
                self.max_command_gap = gap
            if gap > self.command_gap:  # the loop stalled: the drives have had no command for too long
                self.stop_gap = gap
                return self._stop(Status.COMMAND_GAP)
        if self._aged:  # wait_feedback() aged the wheels and polled: what came since is this tick's too
            self._aged = False
        else:
            drive.age_tick()
        self.frames_in += self._poll()
        self.ticks += 1.0
        right = drive.right
        left = drive.left
        age_right = start - right.rx_time
        age_left = start - left.rx_time
        self.feedback_age_right = age_right * 1e6
        self.feedback_age_left = age_left * 1e6
        stats = self.stats
        if stats is not None and clock is not None:
            stats.record_age(age_right, age_left)
        stale = self.stale_ticks
        if right.age > stale or left.age > stale:
            return self._stop(Status.STALE_FEEDBACK)
        if right.age > 0.0:
            self.missed_feedback += 1.0
        if left.age > 0.0:
            self.missed_feedback += 1.0
        if right.fault or left.fault:
            return self._stop(Status.NODE_ERROR)
        tele = self.telemetry
        if tele is not None and tele.failed and self.recorder_failed_at != self.recorder_failed_at:  # NaN: first
            self.recorder_failed_at = t
            if self.stop_on_recorder_failure:
                return self._stop(Status.RECORDER_FAILED)
        if self.align_odometry:
            # D91: both wheels' angles at one instant before the odometry integrates them (wheel_angle_at).
            # The later receive time (NaN if either is: then neither angle is moved), or the tick's start.
            rx_r = right.rx_time
            rx_l = left.rx_time
            t_ref = start if self.align_to_tick else (rx_r if rx_r > rx_l else rx_l)
            max_age = self.align_max_age
            st = ctrl.step(
                t,
                wheel_angle_at(right.angle, right.speed, rx_r, t_ref, max_age),
                wheel_angle_at(left.angle, left.speed, rx_l, t_ref, max_age),
                right.speed,
                left.speed,
            )
        else:
            st = ctrl.step(t, right.angle, left.angle, right.speed, left.speed)
        if st != _OK:
            return self._stop(st)
        if self.velocity:
            if self.hybrid:
                # The drive I/O's estimate of the torques applied over the last period, where the drives report
                # none (0.5), for the identification filter; reported (0.6 Get_Torques), it does nothing.
                drive.estimate_drive_torques(self.period)
            # The feedforward is 0 but with kind = "hybrid" (B_bar^{-1} Y2 theta_hat_a, decision D84).
            drive.encode_velocity(ctrl.w_right_d, ctrl.w_left_d, ctrl.tau_ff_right, ctrl.tau_ff_left)
            if right.saturated or left.saturated:
                self.saturated_ticks += 1.0
            # What the drives' velocity loops last reported applying (0.6 Get_Torques), as the wheel's N m.
            ctrl.set_drive_torques(
                right.torque_target / right.to_motor_torque, left.torque_target / left.to_motor_torque
            )
        else:
            drive.encode(ctrl.tau_right, ctrl.tau_left)
            if right.saturated or left.saturated:
                self.saturated_ticks += 1.0
            ctrl.set_applied(right.applied, left.applied)
        if clock is not None:
            # The gap between consecutive sends, wherever in the tick they fall: a stall inside this tick (after
            # the poll, in the step) shows here, before its late command goes out, not only at the next tick.
            gap = clock() - self._last_command
            if gap > self.max_command_gap:  # noqa: PLR1730 - as above
                self.max_command_gap = gap
            if gap > self.command_gap:
                self.stop_gap = gap
                return self._stop(Status.COMMAND_GAP)
        if drive.send() != 0:
            return self._stop(Status.BUS_ERROR)
        if clock is not None:
            self._last_command = clock()  # each send time-stamped as it completes
        if tele is not None:  # _record, inlined: every tick of a logged run
            # The torque feed-forward each drive received (kind "hybrid"; 0 in the others), at the wheel.
            if stats is not None:
                tele.record_step(
                    t,
                    _OK,
                    stats.last_duration,
                    stats.last_lateness,
                    self.feedback_age_right,
                    self.feedback_age_left,
                    right.applied_ff,
                    left.applied_ff,
                )
            else:
                tele.record_step(
                    t, _OK, 0.0, 0.0, self.feedback_age_right, self.feedback_age_left, right.applied_ff, left.applied_ff
                )
        return _OK

    def wait_feedback(self, opens: float, fallback: float) -> float:
        """The scheduler's wait of ``tick_on = "feedback"`` (D85): from ``opens`` [s, the scheduler's clock] until
        both wheels have an encoder estimate of the new cycle (received since the last tick's poll), polling what
        arrives and blocking on the bus in between; at ``fallback`` or on a stop request it gives up. Returns the
        cycle's completion (the later of the two estimates' receive times; +inf when more estimates than one a wheel
        came, a drive sending faster than the loop or a backlog: no phase for the scheduler to follow) or NaN.
        Allocation-free."""
        drive = self.drive
        clock = self._clock
        sleep = self._sleep
        sched = self._scheduler
        assert clock is not None and sleep is not None and sched is not None
        drive.age_tick()
        self._aged = True
        right = drive.right
        left = drive.left
        count = right.received + left.received
        now = clock()
        if now < opens:
            sleep(opens - now)  # frames that come before the window opens are polled below: new all the same
        io = self.io
        poll = self._poll
        blocks = io.can_wait
        while True:
            self.frames_in += poll()
            if right.age == 0.0 and left.age == 0.0:
                if right.received + left.received - count > 2.0:  # more than one a wheel: no phase to follow
                    return _INF
                a = right.rx_time
                b = left.rx_time
                return a if a > b else b
            if sched.stop_requested:
                return _NAN
            now = clock()
            if now >= fallback:
                return _NAN
            if blocks:
                io.wait(fallback)
            else:  # nothing to block on: the fallback's poll is the last look
                sleep(fallback - now)

    def _record(self, tele: TelemetrySource, t: float, code: int) -> None:
        stats = self.stats
        ff_right = self.drive.right.applied_ff  # the feed-forward last encoded: the stop's 0 after drive.zero()
        ff_left = self.drive.left.applied_ff
        if stats is not None:
            tele.record_step(
                t,
                code,
                stats.last_duration,
                stats.last_lateness,
                self.feedback_age_right,
                self.feedback_age_left,
                ff_right,
                ff_left,
            )
        else:
            tele.record_step(t, code, 0.0, 0.0, self.feedback_age_right, self.feedback_age_left, ff_right, ff_left)

    def run(
        self,
        scheduler: FixedRateScheduler,
        max_ticks: float = float("inf"),
        on_tick: Hook | None = None,
        before_tick: Hook | None = None,
        until: float = float("inf"),
    ) -> int:
        """Tick under ``scheduler`` until it ends; an overrun limit takes the safe-stop path. A harness's hooks:
        ``before_tick(t, loop)`` runs before every tick (inject a fault), ``on_tick(t, loop)`` after it (advance an
        emulator, record the plant).

        Returns the scheduler's result (a :class:`wmr_rt.loop.scheduler.LoopResult`). Whatever ends the loop,
        both drives are sent zero torque (velocity mode: zero velocity) before this returns.
        """
        self.stats = scheduler.stats
        self._clock = scheduler.clock
        self._sleep = scheduler.sleep
        self._scheduler = scheduler
        self._aged = False
        feedback = scheduler.tick_on == "feedback"
        if feedback:
            scheduler.wake = self.io.wake  # a stop request ends the wait on the bus at once
        self.max_command_gap = 0.0
        # The first tick comes one start delay after this: bring-up's zero torque was the last command until then.
        self._last_command = scheduler.clock()
        tick = self.tick
        if on_tick is not None or before_tick is not None:
            inner = tick

            def tick(t: float) -> int:
                if before_tick is not None:
                    before_tick(t, self)
                st = inner(t)
                if on_tick is not None:
                    on_tick(t, self)
                return st

        try:
            result = scheduler.run(tick, max_ticks, until, self.wait_feedback if feedback else None)
        finally:
            self._clock = None
            self._scheduler = None
            scheduler.wake = None
            self.drive.zero()
        if result == LoopResult.OVERRUN_LIMIT:
            self._stop(Status.OVERRUN_LIMIT)
        return result

    @property
    def last_t(self) -> float:
        """Loop time [s] of the last tick."""
        return self._t

    def stop(self, code: int = Status.SAFE_STOP) -> int:
        """Safe stop from outside the tick (a signal, the scheduler's overrun limit, a supervisor)."""
        return self._stop(code)

    def counters(self) -> dict[str, float]:
        """The loop's fault counters (read after the run, or from another thread between ticks)."""
        d = self.drive
        return {
            "ticks": self.ticks,
            "feedback_frames": d.right.received + d.left.received,  # 2 per tick when nothing is lost
            "missed_feedback": self.missed_feedback,
            "extra_feedback": d.extra_feedback,
            "bad_dlc": d.bad_dlc,
            "nonfinite": d.nonfinite,
            "out_of_range": d.out_of_range,
            "saturated_ticks": self.saturated_ticks,
            "drive_clamped": d.drive_clamped,
            "nonfinite_commands": d.right.nonfinite_commands + d.left.nonfinite_commands,
            "other_frames": d.other_frames,
            "send_errors": self.io.send_errors,
            "rx_errors": self.io.rx_errors,
            "rx_dropped": self.io.dropped,
            "max_command_gap_ms": 1e3 * self.max_command_gap,
        }

    def describe_stop(self) -> str:
        """Why the loop stopped, in words (for the report and the log's events; not for the hot path)."""
        code = self.status
        d = self.drive
        name = status.name(code)
        wheels = (
            (
                d.right,
                "right",
                self.stop_age_right,
                self.stop_fault_right,
                self.stop_error_right,
                self.stop_state_right,
            ),
            (d.left, "left", self.stop_age_left, self.stop_fault_left, self.stop_error_left, self.stop_state_left),
        )
        if code == Status.STALE_FEEDBACK:
            parts = [
                f"node {w.node_id} ({side} wheel): no encoder estimate for {age:.0f} periods"
                for w, side, age, _, _, _ in wheels
                if age > self.stale_ticks
            ]
            bus = self.io.last_error
            said = d.fault_text()  # a family's own words (a CiA 402 node's silent heartbeat)
            return (
                f"{name}: {'; '.join(parts)} (limit {self.stale_ticks:.0f})"
                + (f"; drive: {said}" if said else "")
                + (f"; bus: {bus}" if bus else "")
            )
        if code == Status.NODE_ERROR:
            parts = [
                f"node {w.node_id} ({side} wheel): {'error reported' if err else 'left closed loop'}, axis state {st}"
                for w, side, _, fault, err, st in wheels
                if fault
            ]
            link = self.io.last_error  # a family's link fault behind it (a garbled serial reply)
            said = d.fault_text()  # a family's own words (a CiA 402 node's state, its EMCY)
            return (
                f"{name}: {'; '.join(parts)}"
                + (f"; drive: {said}" if said else "")
                + (f"; link: {link}" if link else "")
            )
        if code == Status.BUS_ERROR:
            return f"{name}: {self.io.last_error or 'send failed'}"
        if code == Status.COMMAND_GAP:
            return (
                f"{name}: {self.stop_gap * 1e3:.1f} ms since the last torque command"
                f" (limit {self.command_gap * 1e3:.1f} ms): the loop stalled"
            )
        return name

    def _stop(self, code: int) -> int:
        """Zero torque (velocity mode: zero velocity) to both drives and latch ``code``."""
        self.controller.safe_stop(code)
        self.drive.zero()
        if self.status in (Status.OK, Status.NOT_ACTIVE):
            self.stop_time = self._t
            r = self.drive.right
            lw = self.drive.left
            self.stop_age_right = r.age
            self.stop_age_left = lw.age
            self.stop_fault_right = r.fault
            self.stop_fault_left = lw.fault
            self.stop_error_right = r.axis_error
            self.stop_error_left = lw.axis_error
            self.stop_state_right = r.axis_state
            self.stop_state_left = lw.axis_state
            self.status = code  # latched: a later stop (the overrun limit, a signal) keeps the first cause
        tele = self.telemetry
        if tele is not None:
            self._record(tele, self._t, code)
        return code
