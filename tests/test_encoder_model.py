"""The encoder model: ODrive's incremental encoder (counts) and PLL velocity estimator (fw 0.5.6 ``Encoder::update``)
in the firmware model, the emulator's drive cycles with it in both modes, the scenarios' ``[emulator]`` table, and
the ideal encoder (``encoder_cpr = 0``, the default) left exactly as it was."""

from __future__ import annotations

import math
import random
import struct
from typing import Any

import numpy as np
import pytest

from firmware_model.odrive_axis import (
    DEFAULT_PLL_BANDWIDTH,
    ODRIVE3_LOOP_RATE,
    ODRIVE_DEFAULT_CPR,
    AxisConfig,
    ODriveAxis,
)
from hil import metrics
from hil.emulator import DriveEmulator
from hil.hil_run import run_lockstep
from hil.scenario import Scenario, load_scenario, load_scenario_data, scenario_from_dict
from tools import tune_baseline
from wmr_rt.config.loader import ConfigError
from wmr_rt.drive.odrive_can import (
    ENCODER_ESTIMATES,
    INPUT_TORQUE,
    INPUT_VEL,
    SET_AXIS_STATE,
    SET_CONTROLLER_MODE,
    AxisState,
    Cmd,
    ControlMode,
    InputMode,
    arbitration_id,
)
from wmr_rt.loop.control_loop import ControlLoop
from wmr_rt.status import Status

CPR = ODRIVE_DEFAULT_CPR  # 8192
F32 = struct.Struct("<f")


def f32(x: float) -> float:
    """``x`` rounded to f32, as a frame carries it."""
    return float(F32.unpack(F32.pack(x))[0])


def _axis(cpr: int = CPR, bandwidth: float = DEFAULT_PLL_BANDWIDTH, **cfg: Any) -> tuple[ODriveAxis, list[Any]]:
    sent: list[tuple[int, bytes]] = []
    axis = ODriveAxis(
        AxisConfig(node_id=3, heartbeat_period=0.0, encoder_period=0.0, encoder_cpr=cpr, pll_bandwidth=bandwidth,
                   **cfg),
        lambda i, d: sent.append((i, d)),
    )  # fmt: skip
    return axis, sent


def _to(axis: ODriveAxis, cmd: Cmd, data: bytes) -> None:
    assert axis.on_frame(arbitration_id(axis.node_id, cmd), data)


def _arm(axis: ODriveAxis, mode: ControlMode) -> None:
    _to(axis, Cmd.SET_CONTROLLER_MODE, SET_CONTROLLER_MODE.pack(mode, InputMode.PASSTHROUGH))
    _to(axis, Cmd.SET_AXIS_STATE, SET_AXIS_STATE.pack(AxisState.CLOSED_LOOP_CONTROL))
    assert axis.armed


# --- the encoder and its PLL in the firmware model ------------------------------------------------------------------


def test_the_count_quantises_the_position() -> None:
    axis, _ = _axis()
    rng = random.Random(7)
    for _ in range(2000):
        pos = rng.uniform(-50.0, 50.0)
        axis.set_feedback(pos, 0.0)
        axis.encoder_update()
        counts = axis.encoder_pos * CPR
        assert counts == axis.shadow_count == math.floor(pos * CPR)  # a whole number of counts
        assert 0.0 <= pos - axis.encoder_pos < 1.0 / CPR  # the edge at or below the position
    # Below one count the encoder sees nothing move.
    axis.set_feedback(0.0, 0.0)
    axis.init_encoder()
    axis.set_feedback(0.99 / CPR, 0.0)
    axis.encoder_update()
    assert axis.shadow_count == 0 and axis.pos == 0.0 and axis.vel == 0.0
    # The ideal encoder (cpr = 0): the plant's values are the estimates, unquantised, and no PLL runs.
    ideal, _ = _axis(cpr=0)
    ideal.set_feedback(0.123456789, -1.5)
    ideal.encoder_update()
    assert (ideal.pos, ideal.vel, ideal.encoder_pos) == (0.123456789, -1.5, 0.123456789)


# The firmware's PLL (fw-v0.5.6 Firmware/MotorControl/encoder.cpp, Encoder::update, lines 772-801, incremental mode),
# stepped by hand in counts at the defaults: bandwidth 1000 rad/s, 8 kHz, so dt = 1/8000 s, pll_kp = 2 * 1000 = 2000
# (update_pll_gains), pll_ki = 0.25 * 2000^2 = 1e6, dt * pll_kp = 0.25, dt * pll_ki = 125 [counts/s per count], the
# snap-to-zero speed 0.5 * dt * pll_ki = 62.5 counts/s. Each cycle:
#   pos += dt * vel;  delta = shadow_count - floor(pos);  pos += 0.25 * delta;  vel += 125 * delta;  |vel| < 62.5 -> 0
# From power-on (count 0, estimates 0), the motor held at 4.5 counts (shadow_count = floor(4.5) = 4):
#   k=1: pos 0 + 0 = 0,              delta 4 - 0 = 4,  pos 0 + 1 = 1,                vel 0 + 500 = 500
#   k=2: pos 1 + 500/8000 = 1.0625,  delta 4 - 1 = 3,  pos 1.0625 + 0.75 = 1.8125,   vel 500 + 375 = 875
#   k=3: pos 1.8125 + 0.109375,      delta 4 - 1 = 3,  pos 1.921875 + 0.75 = 2.671875, vel 1250
#   k=4: pos 2.671875 + 0.15625,     delta 4 - 2 = 2,  pos 2.828125 + 0.5 = 3.328125,  vel 1500
#   k=5: pos 3.328125 + 0.1875,      delta 4 - 3 = 1,  pos 3.515625 + 0.25 = 3.765625, vel 1625
#   k=6: pos 3.765625 + 0.203125,    delta 4 - 3 = 1,  pos 3.96875 + 0.25 = 4.21875,   vel 1750
#   k=7..9: delta 4 - 4 = 0, pos grows by 1750/8000 = 0.21875 a cycle: 4.4375, 4.65625, 4.875, vel 1750
#   k=10: pos 4.875 + 0.21875 = 5.09375, delta 4 - 5 = -1, pos 4.84375, vel 1625 (the overshoot comes back)
#   k=11: pos 4.84375 + 0.203125 = 5.046875, delta -1, pos 4.796875, vel 1500
#   k=12: pos 4.796875 + 0.1875 = 4.984375, delta 0, vel 1500
HELD_AT_4_5_COUNTS = [
    (1.0, 500.0), (1.8125, 875.0), (2.671875, 1250.0), (3.328125, 1500.0), (3.765625, 1625.0), (4.21875, 1750.0),
    (4.4375, 1750.0), (4.65625, 1750.0), (4.875, 1750.0), (4.84375, 1625.0), (4.796875, 1500.0), (4.984375, 1500.0),
]  # fmt: skip
# The motor held at -1.5 counts: shadow_count = floor(-1.5) = -2 (encoder_model is floor, not truncation):
#   k=1: pos 0,                          delta -2 - 0 = -2,  pos -0.5,      vel -250
#   k=2: pos -0.5 - 250/8000 = -0.53125, delta -2 - floor(-0.53125) = -2 + 1 = -1 (truncation would give -2),
#        pos -0.78125, vel -375
#   k=3: pos -0.78125 - 0.046875 = -0.828125, delta -1, pos -1.078125, vel -500
#   k=4: pos -1.078125 - 0.0625 = -1.140625, delta -2 - (-2) = 0, vel -500
HELD_AT_MINUS_1_5_COUNTS = [(-0.5, -250.0), (-0.78125, -375.0), (-1.078125, -500.0), (-1.140625, -500.0)]


@pytest.mark.parametrize(
    ("held_at", "expected"), [(4.5, HELD_AT_4_5_COUNTS), (-1.5, HELD_AT_MINUS_1_5_COUNTS)], ids=["4.5", "-1.5"]
)
def test_the_pll_steps_as_the_firmware_stepped_by_hand(held_at: float, expected: list[tuple[float, float]]) -> None:
    axis, _ = _axis()
    assert (axis.pll_kp, axis.pll_ki) == (2000.0, 1e6)  # 2 * 1000 rad/s; 0.25 * pll_kp^2 (critically damped)
    got = []
    for _ in expected:
        axis.set_feedback(held_at / CPR, math.nan)  # the true velocity is not the encoder's business
        axis.encoder_update()
        got.append((axis.pos * CPR, axis.vel * CPR))  # [counts], [counts/s]: exact (CPR a power of two)
    assert got == expected


def test_the_pll_snaps_a_speed_under_half_a_quantum_to_zero() -> None:
    # init_encoder starts the PLL tracking the motor: pos_estimate = the count (0), vel_estimate = the true speed; then
    # one cycle with the motor at 0 (shadow_count 0), by hand as above:
    #   30 counts/s: pos 0 + 30/8000 = 0.00375, delta 0 - floor(0.00375) = 0, vel 30 < 62.5 -> snapped to 0
    #   70 counts/s: pos 0.00875, delta 0, vel 70 >= 62.5 -> kept
    #  -30 counts/s: pos -0.00375, delta 0 - floor(-0.00375) = 0 - (-1) = 1, pos -0.00375 + 0.25 = 0.24625,
    #                vel -30 + 125 = 95 -> kept (the estimate just below a count reads as the count below)
    for speed, pos, vel in ((30.0, 0.00375, 0.0), (70.0, 0.00875, 70.0), (-30.0, 0.24625, 95.0)):
        axis, _ = _axis()
        axis.set_feedback(0.0, speed / CPR)
        axis.init_encoder()
        assert axis.vel * CPR == speed
        axis.encoder_update()
        assert axis.pos * CPR == pytest.approx(pos, abs=1e-15)
        assert axis.vel * CPR == vel


def test_a_creeping_motor_dithers_and_a_stopped_one_snaps_to_zero() -> None:
    axis, _ = _axis()
    dt = 1.0 / ODRIVE3_LOOP_RATE
    # A motor that speeds up, cruises, reverses through zero, creeps under the PLL's snap-to-zero speed, and stops.
    positions = []
    x = 0.0
    for k in range(12000):
        t = k * dt
        v = 3.0 * math.sin(2.0 * math.pi * 0.8 * t) if t < 1.0 else (0.004 if t < 1.3 else 0.0)
        x += v * dt
        positions.append(x)
    got = []
    for x in positions:
        axis.set_feedback(x, math.nan)
        axis.encoder_update()
        got.append((axis.pos, axis.vel))
    vels = [v for _, v in got]
    # creep at 0.004 turns/s = 32.8 counts/s, under the snap speed of 62.5: the estimate dithers between 0 and a quantum
    quantum = 125.0 / CPR  # [turns/s]
    creep = vels[8000:10400]
    assert any(v == 0.0 for v in creep) and any(v != 0.0 for v in creep)
    assert all(abs(v) <= 2.0 * quantum for v in creep[800:])
    assert all(v == 0.0 for v in vels[-100:])  # stopped: snapped to zero
    assert abs(got[-1][0] - positions[-1]) < 1.0 / CPR  # and the position within a count


@pytest.mark.parametrize("speed", [1.3, 0.05, -0.4])
def test_a_constant_speed_ramp_converges_to_the_true_speed(speed: float) -> None:
    axis, _ = _axis()
    axis.set_feedback(0.2, 0.0)
    axis.init_encoder()
    dt = axis.period
    quantum = dt * axis.pll_ki / CPR  # one count of phase error moves vel_estimate by this [turns/s]
    vels = []
    for k in range(1, 8001):  # 1 s
        pos = 0.2 + speed * k * dt
        axis.set_feedback(pos, speed)
        axis.encoder_update()
        # The estimate moves by whole quanta only: from rest it lies on their lattice.
        assert axis.vel / quantum == pytest.approx(round(axis.vel / quantum), abs=1e-6)
        if k > 4000:  # after 0.5 s = 500 / bandwidth
            vels.append(axis.vel)
            assert abs(axis.vel - speed) < 2.0 * quantum  # the lattice points next to the speed (the dither)
            assert abs(axis.pos - pos) < 1.0 / CPR  # the position estimate within a count
    assert sum(vels) / len(vels) == pytest.approx(speed, rel=1e-4)  # on average, the true speed


@pytest.mark.parametrize("bandwidth", [1000.0, 500.0, 250.0])
def test_the_step_response_has_the_time_constant_of_the_bandwidth(bandwidth: float) -> None:
    # The PLL's velocity estimate to the true velocity is bandwidth^2 / (s + bandwidth)^2 (pll_ki = pll_kp^2 / 4, a
    # critically damped pair at -bandwidth): a speed step from rest gives 1 - exp(-bw t) (1 + bw t), no overshoot.
    axis, _ = _axis(bandwidth=bandwidth)
    speed = 10.0  # [turns/s]: ten counts a cycle, so quantisation is small against the step
    dt = axis.period
    reached = math.nan
    for k in range(1, round(10.0 / bandwidth / dt)):
        t = k * dt
        axis.set_feedback(speed * t, speed)
        axis.encoder_update()
        y = axis.vel / speed
        assert y == pytest.approx(1.0 - math.exp(-bandwidth * t) * (1.0 + bandwidth * t), abs=0.05)
        assert y < 1.0 + 2.0 * dt * axis.pll_ki / CPR / speed  # no overshoot beyond the dither
        if math.isnan(reached) and y >= 1.0 - 2.0 / math.e:  # the continuous response's value at t = 1 / bw
            reached = t
    assert reached == pytest.approx(1.0 / bandwidth, abs=1.5 * dt)
    # settled after 10 / bandwidth: the continuous response's 5e-4 short of it, plus the dither
    assert abs(axis.vel - speed) < 1e-3 * speed + 2.0 * dt * axis.pll_ki / CPR


def test_the_pi_and_the_encoder_frames_use_the_estimates() -> None:
    axis, sent = _axis(vel_gain=2.0, vel_integrator_gain=0.0)
    _arm(axis, ControlMode.VELOCITY_CONTROL)
    _to(axis, Cmd.SET_INPUT_VEL, INPUT_VEL.pack(1.0, 0.0))
    # The motor spins at 1 turn/s, but the PLL has not seen it yet: its estimate is 0, and the PI acts on that.
    axis.set_feedback(0.0, 1.0)
    axis.control_update()
    assert axis.vel == 0.0 and axis.torque == 2.0 * (1.0 - 0.0)
    for k in range(1, 400):
        axis.set_feedback(k * axis.period, 1.0)
        axis.encoder_update()
    axis.control_update()
    assert axis.vel != 1.0 and axis.torque == pytest.approx(2.0 * (1.0 - axis.vel))
    # Get_Encoder_Estimates (on request and cyclic) carries the PLL's estimates, not the motor's true state.
    axis.on_frame(arbitration_id(3, Cmd.GET_ENCODER_ESTIMATES), b"", is_remote=True)
    axis.cfg.encoder_period = 0.001
    axis.advance(0.05)
    frames = [d for i, d in sent if i == arbitration_id(3, Cmd.GET_ENCODER_ESTIMATES)]
    assert len(frames) == 2
    for data in frames:
        assert ENCODER_ESTIMATES.unpack(data) == (f32(axis.pos), f32(axis.vel))
    assert axis.pos != axis.motor_pos


def test_the_axis_refuses_an_unstable_pll_or_a_bad_cpr() -> None:
    # The firmware's ERROR_UNSTABLE_GAIN: current_meas_period * pll_kp must stay below 1.
    with pytest.raises(ValueError, match=r"pll_bandwidth 500 rad/s is unstable at the loop rate 1000 Hz"):
        _axis(bandwidth=500.0, loop_rate=1000.0)
    _axis(bandwidth=499.0, loop_rate=1000.0)
    _axis(cpr=0, bandwidth=500.0, loop_rate=1000.0)  # no encoder model, no PLL to be unstable
    with pytest.raises(ValueError, match="encoder_cpr must be a whole number"):
        _axis(cpr=-1)


# --- the scenarios' [emulator] table ---------------------------------------------------------------------------


def _with_emulator(name: str, table: Any, label: str | None = None) -> Scenario:
    data = load_scenario_data(name)
    data["emulator"] = table
    return scenario_from_dict(data, label or f"{name}.toml")


def test_the_emulator_table_defaults_to_the_ideal_encoder() -> None:
    assert load_scenario("paper-multi").emulator.encoder_cpr == 0
    for name in ("paper-velocity", "paper-fixed", "paper-adaptive", "paper-single-encoder", "paper-multi-encoder"):
        em = load_scenario(name).emulator
        assert (em.encoder_cpr, em.pll_bandwidth) == (8192, 1000.0), name
    # The encoder copies are the paper's scenarios with the encoder model, nothing else.
    for name in ("paper-single", "paper-multi"):
        plain, enc = load_scenario(name), load_scenario(f"{name}-encoder")
        assert (plain.controller, plain.plant, plain.trajectory, plain.initial, plain.sim, plain.wheels) == (
            enc.controller, enc.plant, enc.trajectory, enc.initial, enc.sim, enc.wheels
        )  # fmt: skip


@pytest.mark.parametrize(
    ("table", "message"),
    [
        ({"encoder_cpr": -1}, r"\[emulator\] encoder_cpr: must be in \[0, 262144\] counts/turn, got -1"),
        ({"encoder_cpr": 8192.0}, r"\[emulator\] encoder_cpr: expected an integer, got float 8192.0"),
        ({"encoder_cpr": True}, r"\[emulator\] encoder_cpr: expected an integer, got bool True"),
        ({"encoder_cpr": 1 << 19}, r"\[emulator\] encoder_cpr: must be in \[0, 262144\] counts/turn, got 524288"),
        (
            {"pll_bandwidth": 0.0},
            r"\[emulator\] pll_bandwidth: must be in \(0, 4000\) rad/s \(stable at 8 kHz\), got 0.0",
        ),
        ({"pll_bandwidth": 4000.0}, r"\[emulator\] pll_bandwidth: must be in \(0, 4000\) rad/s .*, got 4000.0"),
        ({"pll_bandwidth": -5}, r"\[emulator\] pll_bandwidth: must be in \(0, 4000\) rad/s .*, got -5"),
        ({"pll_bandwidth": "fast"}, r"\[emulator\] pll_bandwidth: expected a number, got str 'fast'"),
        ({"pll_bandwidth": math.nan}, r"\[emulator\] pll_bandwidth: must be finite, got nan"),
        ({"encoder_cprs": 8192}, r"\[emulator\] unknown key 'encoder_cprs' \(expected one of: encoder_cpr, pll_band"),
        (8192, r"\[emulator\] must be a table"),
    ],
)
def test_bad_emulator_values_are_refused_in_one_line(table: Any, message: str) -> None:
    with pytest.raises(ConfigError, match=message) as exc:
        _with_emulator("paper-multi", table)
    text = str(exc.value)
    assert "\n" not in text and text.startswith("paper-multi.toml: ")


# --- the ideal encoder left as it was ---------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["paper-multi", "paper-single"])
def test_cpr_0_runs_bit_identical_to_no_emulator_table(name: str, monkeypatch: pytest.MonkeyPatch) -> None:
    plain = run_lockstep(load_scenario(name), duration=1.0)

    def no_encoder(self: ODriveAxis) -> None:
        raise AssertionError("the ideal encoder must not run the encoder model")

    monkeypatch.setattr(ODriveAxis, "encoder_update", no_encoder)
    explicit = run_lockstep(_with_emulator(name, {"encoder_cpr": 0, "pll_bandwidth": 250.0}), duration=1.0)
    assert plain.result == explicit.result == "completed"
    assert plain.sim.data.shape == explicit.sim.data.shape and plain.sim.data.shape[0] > 1000
    assert np.array_equal(plain.sim.data, explicit.sim.data)  # every column of every tick, to the bit
    assert (plain.frames_to_drives, plain.frames_from_drives) == (
        explicit.frames_to_drives,
        explicit.frames_from_drives,
    )


def test_cpr_0_velocity_mode_is_bit_identical_too() -> None:
    data = load_scenario_data("paper-velocity")
    data.pop("emulator")  # the shipped file has the encoder model: without the table, and with cpr = 0
    plain = run_lockstep(scenario_from_dict(data, "paper-velocity.toml"), duration=1.0)
    explicit = run_lockstep(_with_emulator("paper-velocity", {"encoder_cpr": 0}), duration=1.0)
    assert plain.result == explicit.result == "completed"
    assert np.array_equal(plain.sim.data, explicit.sim.data)
    # and the encoder model changes the run (the same gains, the drives' estimates instead of the exact speeds)
    encoder = run_lockstep(load_scenario("paper-velocity"), duration=1.0)
    assert not np.array_equal(plain.sim.data, encoder.sim.data)


# --- the emulator with the encoder model ------------------------------------------------------------------------


def _arm_emulator(emu: DriveEmulator, mode: ControlMode) -> None:
    for axis in emu.axes:
        node = axis.node_id
        emu.on_frame(
            arbitration_id(node, Cmd.SET_CONTROLLER_MODE), SET_CONTROLLER_MODE.pack(mode, InputMode.PASSTHROUGH)
        )
        emu.on_frame(arbitration_id(node, Cmd.SET_AXIS_STATE), SET_AXIS_STATE.pack(AxisState.CLOSED_LOOP_CONTROL))


def test_torque_mode_with_the_encoder_runs_every_drive_cycle() -> None:
    sc = load_scenario("paper-single-encoder")
    frames: list[tuple[int, bytes]] = []
    emu = DriveEmulator(sc, lambda i, d: frames.append((i, d)), heartbeat_period=0.0, torques_period=0.0)
    assert emu.encoder_model and emu.cycles == 8
    calls = {"encoder": 0, "step": 0}
    dts: set[float] = set()
    for axis in emu.axes:
        inner = axis.encoder_update

        def counted(inner: Any = inner) -> None:
            calls["encoder"] += 1
            inner()

        axis.encoder_update = counted  # type: ignore[method-assign]
    step = emu.plant.step

    def counted_step(tau_right: float, tau_left: float, dt: float, substeps: int = 1) -> None:
        calls["step"] += 1
        dts.add(dt)
        step(tau_right, tau_left, dt, substeps)

    emu.plant.step = counted_step
    # Disarmed, the encoder runs anyway (as the firmware's does in IDLE), and the plant is integrated cycle by cycle.
    emu.advance_to(0.001)
    assert calls == {"encoder": 16, "step": 8} and dts == {sc.controller.period / 8}
    _arm_emulator(emu, ControlMode.TORQUE_CONTROL)
    for axis, wheel in zip(emu.axes, emu.wheels, strict=True):
        emu.on_frame(arbitration_id(axis.node_id, Cmd.SET_INPUT_TORQUE), INPUT_TORQUE.pack(20.0 * wheel.direction))
    for k in range(2, 201):
        emu.advance_to(k * 0.001)
    assert calls == {"encoder": 200 * 16, "step": 200 * 8}
    assert emu.plant.v > 0.1
    # The encoder frames at each period carry the PLL's estimates of that instant: close to the motor, not exact.
    right = emu.axes[0]
    last = [d for i, d in frames if i == arbitration_id(right.node_id, Cmd.GET_ENCODER_ESTIMATES)][-1]
    pos, vel = ENCODER_ESTIMATES.unpack(last)
    assert (pos, vel) == (f32(right.pos), f32(right.vel))
    assert vel != right.motor_vel and vel == pytest.approx(right.motor_vel, rel=0.05)
    assert abs(right.pos - right.motor_pos) < 2.0 / CPR


@pytest.fixture(scope="module")
def velocity_encoder_run() -> tuple[Any, list[tuple[float, float, float]]]:
    seen: list[tuple[float, float, float]] = []

    def on_tick(t: float, emu: DriveEmulator, loop: ControlLoop) -> None:
        right = emu.axes[0]
        # what the robot read this tick, what the drive estimated, and the motor's true speed [turns/s]
        seen.append((loop.drive.right.speed / loop.drive.right.to_wheel, right.vel, right.motor_vel))

    res = run_lockstep(load_scenario("paper-velocity"), duration=30.0, on_tick=on_tick)
    return res, seen


def test_the_velocity_baseline_with_the_encoder_tracks_the_figure_eight(
    velocity_encoder_run: tuple[Any, list[tuple[float, float, float]]],
) -> None:
    res, seen = velocity_encoder_run
    assert res.result == "completed" and res.status == Status.OK
    assert res.sim.scenario.emulator.encoder_cpr == CPR and res.sim.scenario.controller.kind == "velocity"
    m = metrics.compute(res.sim)
    err = metrics.position_error(res.sim)
    assert err[0] > 1.0  # it started 1.1 m off the reference
    # Tracks the figure-eight to about a millimetre (the pick of tools.tune_baseline on this emulator: 0.6 mm RMS).
    assert m.rms_h_20_end < 3e-3 and m.peak_h_20_end < 1e-2
    # The robot read the drives' PLL estimates (as f32 frames), not the motor's true speed.
    read = np.array([r for r, _, _ in seen[1:]])
    est = np.array([e for _, e, _ in seen[1:]])
    true = np.array([t for _, _, t in seen[1:]])
    assert np.allclose(read, est, rtol=1e-6, atol=1e-6)
    assert np.count_nonzero(est != true) > 0.99 * len(true)
    late = slice(len(true) // 2, None)
    assert np.max(np.abs(est[late] - true[late])) < 0.05  # close: within a few PLL quanta (0.015 turns/s)


def test_the_tuning_step_tests_follow_the_scenarios_emulator() -> None:
    # tools.tune_baseline's step tests run on the scenario's drives: with the encoder model the law and the PI see
    # the PLL's estimates, so the same gains respond differently from the ideal encoder's.
    for kind, name, p in (("velocity", "paper-velocity", 20.0), ("fixed", "paper-fixed", 300.0)):
        encoder = load_scenario(name)
        ideal = _with_emulator(name, {"encoder_cpr": 0})
        for a, b in zip(
            tune_baseline.step_tests(kind, encoder, p), tune_baseline.step_tests(kind, ideal, p), strict=True
        ):
            assert a.error != b.error
        # the ideal steps settle from one side; the encoder's dither around the 1 mm/s step
        assert not any(r.vibrates for r in tune_baseline.step_tests(kind, ideal, p))
