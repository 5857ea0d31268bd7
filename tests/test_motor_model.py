"""The emulated drive's motor and current loop (firmware_model.motor), against the firmware's own formulas with
literal numbers: the current limit, the current loop's lag at its bandwidth, the voltage left over the back-EMF,
the torque-mode velocity limit (``limitVel``), cogging; and the axis's drive cycle in each mode."""

from __future__ import annotations

import math

import pytest

from firmware_model.motor import MODULATION_LIMIT, MotorConfig, MotorModel
from firmware_model.odrive_axis import AxisConfig, ODriveAxis
from wmr_rt.drive.odrive_can import AxisState, ControlMode, InputMode

HUB = MotorConfig(
    torque_constant=0.5,
    torque_constant_true=0.55,
    current_lim=10.0,
    phase_resistance=0.2,
    phase_inductance=0.0,  # no omega L term: the voltage bound is linear and easy to state
    pole_pairs=15,
    current_control_bandwidth=100.0,
    vbus_voltage=36.0,
)


def test_modulation_limit_is_the_firmwares() -> None:
    # foc.cpp: |mod| <= 0.80 * sqrt(3)/2 and mod_to_V = 2/3 vbus: 0.4619 of vbus
    assert pytest.approx(0.46188, abs=1e-5) == MODULATION_LIMIT
    assert HUB.v_max == pytest.approx(16.628, abs=1e-3)


def test_current_limit_and_true_torque_constant() -> None:
    m = MotorModel(HUB, dt=1.0)  # a long cycle: the lag settles at once (1 - e^-100)
    tau = m.cycle(20.0, True, 0.0, 0.0)  # asks 40 A with the configured 0.5 N m/A
    assert m.iq_setpoint == 10.0  # clamped to current_lim
    assert tau == pytest.approx(5.5)  # 10 A x the true 0.55 N m/A
    assert m.cycle(-20.0, True, 0.0, 0.0) == pytest.approx(-5.5)
    assert m.cycle(1.0, False, 0.0, 0.0) == 0.0  # disarmed: no current


def test_current_loop_is_a_first_order_lag_at_its_bandwidth() -> None:
    dt = 1.0 / 8000.0
    m = MotorModel(HUB, dt)
    n = round(0.01 / dt)  # one time constant of 100 rad/s
    for _ in range(n):
        m.cycle(2.5, True, 0.0, 0.0)  # 5 A asked
    assert m.iq_measured == pytest.approx(5.0 * (1.0 - math.exp(-1.0)), rel=1e-9)


def test_voltage_bounds_torque_against_back_emf() -> None:
    m = MotorModel(HUB, dt=1.0)
    # e = 2/3 * 0.55 * omega; at 2 turns/s: omega = 12.566 rad/s, e = 4.608 V; iq max = (16.628 - 4.608) / 0.2
    tau = m.cycle(20.0, True, 2.0, 0.0)
    assert tau == pytest.approx(5.5)  # the current limit still binds: (16.628 - 4.608) / 0.2 = 60 A
    no_load = HUB.no_load_speed  # V_max / (2/3 Kt_true) / 2 pi
    assert no_load == pytest.approx(16.628 / (2.0 / 3.0 * 0.55) / (2 * math.pi), rel=1e-4)
    assert no_load == pytest.approx(7.217, abs=1e-3)
    # at 7 turns/s only (16.628 - 2/3 * 0.55 * 2 pi * 7 = 16.628 - 16.1268 = 0.5012 V) / 0.2 = 2.506 A is left:
    # 0.55 * 2.506 = 1.3782 N m
    assert m.cycle(20.0, True, 7.0, 0.0) == pytest.approx(1.3782, rel=1e-3)
    assert m.voltage_limited == 1.0
    # beyond the no-load speed the back-EMF drives current against the command: the motor brakes
    assert m.cycle(20.0, True, 8.0, 0.0) < 0.0
    assert HUB.max_torque_at(0.0) == pytest.approx(5.5)
    assert HUB.max_torque_at(no_load) == pytest.approx(0.0, abs=1e-9)


def test_limit_vel_as_controller_cpp() -> None:
    m = MotorModel(HUB, dt=1e-3)
    # limitVel(vel_limit=10, vel_estimate=9, vel_gain=0.93, torque=5): Tmax = (10 - 9) * 0.93 = 0.93
    assert m.limit_torque_mode_vel(5.0, 10.0, 9.0, 0.93) == pytest.approx(0.93)
    # Tmin = (-10 - 9) * 0.93 = -17.67: a braking torque is left alone
    assert m.limit_torque_mode_vel(-5.0, 10.0, 9.0, 0.93) == -5.0
    # beyond the limit the setpoint turns into a brake: (10 - 12) * 0.93 = -1.86
    assert m.limit_torque_mode_vel(5.0, 10.0, 12.0, 0.93) == pytest.approx(-1.86)
    assert m.vel_limited == 2.0


def test_cogging_is_periodic_in_the_rotor_angle() -> None:
    cfg = MotorConfig(**{**HUB.__dict__, "cogging_torque": 0.1, "cogging_periods": 270})
    m = MotorModel(cfg, dt=1.0)
    assert m.cycle(0.0, False, 0.0, 0.25 / 270) == pytest.approx(-0.1)  # a quarter cogging period: -A sin(pi/2)
    assert m.cycle(0.0, False, 0.0, 1.0 / 270) == pytest.approx(0.0, abs=1e-12)


def test_bad_motor_config_is_refused() -> None:
    with pytest.raises(ValueError, match="current_lim"):
        MotorModel(MotorConfig(**{**HUB.__dict__, "current_lim": 0.0}), dt=1e-3)


def _armed_axis(mode: ControlMode, vel_limit: float = 10.0) -> ODriveAxis:
    frames: list[tuple[int, bytes]] = []
    axis = ODriveAxis(
        AxisConfig(node_id=0, torque_limit=5.0, vel_limit=vel_limit, vel_gain=0.93, loop_rate=8000.0, motor=HUB),
        lambda i, d: frames.append((i, d)),
    )
    axis.control_mode, axis.input_mode = int(mode), int(InputMode.PASSTHROUGH)
    axis._request_state(AxisState.CLOSED_LOOP_CONTROL)
    assert axis.state == AxisState.CLOSED_LOOP_CONTROL
    return axis


def test_drive_cycle_torque_mode_goes_through_the_motor() -> None:
    axis = _armed_axis(ControlMode.TORQUE_CONTROL)
    axis.input_torque = 2.0
    axis.set_feedback(0.0, 0.0)
    for _ in range(8000):  # one second: the lag has settled
        tau = axis.drive_cycle()
    assert tau == pytest.approx(2.0 * 0.55 / 0.5, rel=1e-6)  # 4 A through the true constant: 2.2 N m
    assert axis.torque == pytest.approx(2.0, rel=1e-6)  # Get_Torques' estimate: configured Kt x Iq
    # at the velocity limit the torque-mode limit takes the setpoint down: (10 - 10) * 0.93 = 0
    axis.set_feedback(0.0, 10.0)
    for _ in range(8000):
        tau = axis.drive_cycle()
    assert axis.torque_setpoint == pytest.approx(0.0, abs=1e-9)
    axis._request_state(AxisState.IDLE)
    assert axis.drive_cycle() == 0.0


def test_drive_cycle_inlines_the_same_arithmetic_as_its_parts() -> None:
    """ODriveAxis.drive_cycle inlines encoder_update, limit_torque_mode_vel and MotorModel.cycle: run the parts on a
    twin axis and compare every cycle, over a speed ramp that crosses the velocity limit and the voltage bound."""
    cfg = MotorConfig(**{**HUB.__dict__, "phase_inductance": 3e-4, "cogging_torque": 0.05, "cogging_periods": 270})

    def make() -> ODriveAxis:
        return ODriveAxis(
            AxisConfig(
                node_id=0,
                torque_limit=5.0,
                vel_limit=6.0,
                vel_gain=0.9,
                loop_rate=2000.0,
                encoder_cpr=90,
                pll_bandwidth=100.0,
                motor=cfg,
            ),
            lambda i, d: None,
        )

    fast, twin = make(), make()
    for a in (fast, twin):
        a.control_mode, a.input_mode = int(ControlMode.TORQUE_CONTROL), int(InputMode.PASSTHROUGH)
        a._request_state(AxisState.CLOSED_LOOP_CONTROL)
        a.input_torque = 4.0
    assert twin.motor is not None
    pos = 0.0
    for k in range(4000):  # 2 s at 2 kHz, up to 8 turns/s
        vel = 8.0 * k / 4000
        pos += vel / 2000.0
        for a in (fast, twin):
            a.set_feedback(pos, vel)
        tau = fast.drive_cycle()
        twin.encoder_update()
        sp = twin.motor.limit_torque_mode_vel(twin.input_torque, twin.vel_limit, twin.vel, twin.vel_gain)
        expected = twin.motor.cycle(sp, True, vel, pos)
        assert tau == expected and fast.vel == twin.vel, k
    assert fast.motor is not None and fast.motor.vel_limited > 0 and fast.motor.voltage_limited > 0
