"""``[controller] kind = "hybrid"``: law (17)'s wheel speeds to the drives' velocity loops (Set_Input_Vel) with the
adaptive bank's B_bar^{-1} Y2 theta_hat_a as the frames' torque feed-forward (decision D84): the frames against
ODrive's DBC and hand-computed numbers, the drives' torques into the identification filter, the configuration, the
stop paths, and closed-loop lockstep runs on the ``geared`` and ``hoverboard`` profiles beside kind "velocity"."""

from __future__ import annotations

import csv
import math
import struct
from pathlib import Path
from typing import Any

import cantools
import numpy as np
import pytest

from hil import metrics
from hil.faults import parse_fault
from hil.hil_run import HilResult, run_lockstep
from hil.loopback_io import LoopbackIO
from hil.scenario import load_scenario, load_scenario_data, scenario_from_dict
from hil.simulator import simulate
from tests.test_velocity_mode import _check_zero_velocity_then_idle, _run, _stop_sequence, _Wire
from wmr_rt.cli.main import main
from wmr_rt.config.controller import VelocityLoopConfig, WheelConfig
from wmr_rt.config.loader import ConfigError
from wmr_rt.config.trajectory import make_trajectory
from wmr_rt.drive.odrive_can import ENCODER_ESTIMATES, GET_TORQUES_06, INPUT_VEL, AxisState, Cmd, arbitration_id
from wmr_rt.drive.wheels import DriveIO
from wmr_rt.law.controller import Controller
from wmr_rt.loop.control_loop import ControlLoop
from wmr_rt.status import Status

DBC = Path(__file__).resolve().parent / "data" / "odrive-cansimple-0.5.6.dbc"  # its origin: tests/data/README.md
F32 = struct.Struct("<f")


def f32(x: float) -> float:
    return float(F32.unpack(F32.pack(x))[0])


@pytest.fixture(scope="module")
def db() -> Any:
    assert DBC.is_file(), f"{DBC}: the vendor DBC is missing (tests/data)"
    return cantools.database.load_file(str(DBC))


def _hybrid_loop(torque_reports: bool = True) -> tuple[Controller, DriveIO, ControlLoop, LoopbackIO, Any]:
    """paper-hybrid (r = 0.15 m, b = 0.75 m, direct drive, the left motor mirrored; the bank's first model
    [29, 11, 5] active) over a loopback I/O, activated at its initial pose with the wheels at rest."""
    sc = load_scenario("paper-hybrid")
    io = LoopbackIO()
    ctrl = Controller(sc.robot, sc.controller, make_trajectory(sc.trajectory))
    drive = DriveIO(io, sc.wheels.right, sc.wheels.left, torque_reports=torque_reports, velocity=sc.controller.velocity)
    loop = ControlLoop(ctrl, drive)
    _feedback(io, 0.0, 0.0)
    io.poll(loop.on_frame)
    init = sc.initial
    loop.activate(init.x, init.y, init.heading)
    return ctrl, drive, loop, io, sc


def _feedback(io: LoopbackIO, w_right: float, w_left: float, torques: tuple[float, float] | None = None) -> None:
    """Encoder estimates for wheel speeds [rad/s] (node 0 right, node 1 left and mirrored: motor turns/s = +-w / 2 pi),
    and Get_Torques Torque_Target [N m at the motor] when given."""
    for node, turns in ((0, w_right / (2.0 * math.pi)), (1, -w_left / (2.0 * math.pi))):
        ENCODER_ESTIMATES.pack_into(io.inject(node, int(Cmd.GET_ENCODER_ESTIMATES), 8), 0, 0.0, turns)
    if torques is not None:
        for node, target in ((0, torques[0]), (1, torques[1])):
            GET_TORQUES_06.pack_into(io.inject(node, int(Cmd.GET_TORQUES), 8), 0, target, target)


# --- the feed-forward in the frames ------------------------------------------------------------------------------


def test_the_feed_forward_in_the_frames_is_b_bar_inverse_of_y2_theta_hat(db: Any) -> None:
    ctrl, _, loop, io, _ = _hybrid_loop()
    _feedback(io, 1.0, 0.8)  # w_R = 1.0, w_L = 0.8 rad/s
    assert loop.tick(0.0) == Status.OK
    kin = ctrl.kinematic
    # By hand, from literal values: v = r/2 (w_R + w_L), omega = r/(2b) (w_R - w_L); theta_hat = [29, 11, 5] (the
    # bank's first model, active, before its first update); D84: lambda = 0, so a_r = v_d_dot and v_r = v_d.
    v, w = 0.075 * 1.8, 0.1 * 0.2
    assert (ctrl.v, ctrl.w) == pytest.approx((v, w), rel=1e-6)
    tau_v = 29.0 * kin.v_d_dot + 5.0 * w * kin.w_d  # Y2 row 1: [a_r1, 0, omega v_r2] theta
    tau_w = 11.0 * kin.w_d_dot - 5.0 * w * kin.v_d  # Y2 row 2: [0, a_r2, -omega v_r1] theta
    tau_r = 0.075 * (tau_v + tau_w / 0.75)  # B_bar^{-1}: r/2 (tau_v +- tau_omega / b)
    tau_l = 0.075 * (tau_v - tau_w / 0.75)
    assert abs(tau_r) > 0.1 and abs(tau_l) > 0.1 and abs(tau_r - tau_l) > 0.1  # a test that can fail
    right, left = (
        db.get_message_by_name(f"Axis{n}_Set_Input_Vel").decode(
            bytes(io.sent(arbitration_id(n, Cmd.SET_INPUT_VEL)).data)
        )
        for n in (0, 1)
    )
    assert right["Input_Torque_FF"] == pytest.approx(f32(tau_r), rel=1e-6)
    assert left["Input_Torque_FF"] == pytest.approx(f32(-tau_l), rel=1e-6)  # the left motor is mirrored
    # The setpoints are law (17)'s wheel speeds, as kind "velocity" sends them: (v_d +- b omega_d) / r, in turns/s.
    assert right["Input_Vel"] == pytest.approx(f32((kin.v_d + 0.75 * kin.w_d) / 0.15 / (2 * math.pi)), rel=1e-6)
    assert left["Input_Vel"] == pytest.approx(f32(-(kin.v_d - 0.75 * kin.w_d) / 0.15 / (2 * math.pi)), rel=1e-6)
    assert arbitration_id(0, Cmd.SET_INPUT_TORQUE) not in io.slots


def test_the_feed_forward_respects_the_gear_and_the_torque_limit(db: Any) -> None:
    io = LoopbackIO()
    geared = WheelConfig(node_id=0, direction=-1, gear_ratio=10.0, torque_limit=0.9)
    other = WheelConfig(node_id=1, direction=1, gear_ratio=10.0, torque_limit=0.9)
    drive = DriveIO(io, geared, other, velocity=VelocityLoopConfig(vel_gain=0.2, vel_limit=40.0))
    drive.encode_velocity(0.0, 0.0, 4.0, 12.0)  # [N m at the wheel]: 0.4 N m at the motor; 1.2, clamped to 0.9
    right = db.get_message_by_name("Axis0_Set_Input_Vel").decode(bytes(drive.right.slot.data))
    assert right["Input_Torque_FF"] == pytest.approx(f32(-0.4)) and right["Input_Vel"] == 0.0
    assert drive.right.applied_ff == pytest.approx(4.0, rel=1e-6) and not drive.right.saturated
    assert INPUT_VEL.unpack(drive.left.slot.data) == (0.0, pytest.approx(0.9, rel=1e-7))
    assert drive.left.saturated and drive.left.applied_ff == pytest.approx(9.0, rel=1e-6)
    drive.encode_velocity(1.0, 1.0, math.nan, -math.inf)  # a non-finite feed-forward is sent as 0, counted
    assert INPUT_VEL.unpack(drive.right.slot.data)[1] == 0.0 and INPUT_VEL.unpack(drive.left.slot.data)[1] == 0.0
    assert drive.right.nonfinite_commands == 1.0 and drive.left.nonfinite_commands == 1.0
    assert INPUT_VEL.unpack(drive.right.slot.data)[0] == pytest.approx(-10.0 / (2 * math.pi), rel=1e-6)


# --- what the identification filter sees -------------------------------------------------------------------------


def test_the_identification_filter_sees_the_torques_the_drives_report() -> None:
    ctrl, _, loop, io, _ = _hybrid_loop()
    _feedback(io, 1.0, 0.8, torques=(2.5, 1.5))  # the right drive applies 2.5 N m, the (mirrored) left -1.5
    assert loop.tick(0.0) == Status.OK
    # Reported, mapped to the wheels (direct drive; the left mirrored): tau_R = 2.5, tau_L = -1.5 N m, so
    # tau_v = (2.5 - 1.5) / 0.15 and tau_omega = 0.75 (2.5 + 1.5) / 0.15; not the feed-forward.
    bank = ctrl.bank
    assert (ctrl.tau_right, ctrl.tau_left) == (2.5, -1.5)
    assert (bank.tau_v_applied, bank.tau_w_applied) == pytest.approx((1.0 / 0.15, 3.0 / 0.15), rel=1e-12)
    assert ctrl.tau_ff_right != pytest.approx(2.5, abs=0.1)
    # The next step's filter (29)/(36) takes them in: tau_bar_f moves from 0 towards them.
    _feedback(io, 1.0, 0.8, torques=(2.5, 1.5))
    assert loop.tick(0.001) == Status.OK
    assert 0.0 < bank.filter.tau_v_f < 1.0 / 0.15 and 0.0 < bank.filter.tau_w_f < 3.0 / 0.15


def test_without_torque_reports_the_drives_torques_are_estimated_from_their_pi() -> None:
    io = LoopbackIO()
    right = WheelConfig(node_id=0, direction=1, gear_ratio=10.0, torque_limit=0.9)
    left = WheelConfig(node_id=1, direction=-1, gear_ratio=10.0, torque_limit=0.9)
    vel = VelocityLoopConfig(vel_gain=0.5, vel_integrator_gain=10.0, vel_limit=40.0)
    drive = DriveIO(io, right, left, torque_reports=False, velocity=vel)
    # Sent: 2 turns/s and 0.1 N m feed-forward at the right motor; measured: 1.5 turns/s (wheel 0.15 turns/s).
    drive.encode_velocity(2.0 * 2 * math.pi / 10.0, 0.0, 1.0, 0.0)
    drive.right.speed = 1.5 * 2 * math.pi / 10.0
    drive.estimate_drive_torques(0.001)
    # ff + vel_gain v_err + integrator: 0.1 + 0.5 * 0.5 + 0; the integrator then 10 * 0.001 * 0.5.
    assert drive.right.torque_target == pytest.approx(0.35, rel=1e-6)
    assert drive.right.est_integrator == pytest.approx(0.005, rel=1e-6)
    drive.estimate_drive_torques(0.001)
    assert drive.right.torque_target == pytest.approx(0.355, rel=1e-6)
    drive.right.speed = -2.0 * 2 * math.pi / 10.0  # v_err = 4 turns/s: 2.1 N m, clamped to the limit 0.9
    drive.estimate_drive_torques(0.001)
    assert drive.right.torque_target == 0.9 and drive.right.est_integrator == pytest.approx(0.01, rel=1e-6)
    assert drive.left.torque_target == 0.0  # nothing sent, nothing measured
    reported = DriveIO(LoopbackIO(), right, left, torque_reports=True, velocity=vel)
    reported.right.torque_target = 0.25
    reported.estimate_drive_torques(0.001)  # the drives report: left as they said
    assert reported.right.torque_target == 0.25


def test_without_torque_reports_the_hybrid_identifies_from_the_estimate() -> None:
    ctrl, drive, loop, io, _ = _hybrid_loop(torque_reports=False)
    _feedback(io, 1.0, 0.8)
    assert loop.tick(0.0) == Status.OK
    # The estimate at this tick: nothing sent yet (0 turns/s, 0 N m), so vel_gain (0 - w / 2 pi) per motor.
    kp = ctrl.cfg.velocity.vel_gain
    t_r, t_l = kp * (0.0 - 1.0 / (2 * math.pi)), kp * (0.0 + 0.8 / (2 * math.pi))
    assert (drive.right.torque_target, drive.left.torque_target) == pytest.approx((t_r, t_l), rel=1e-6)
    assert ctrl.bank.tau_v_applied == pytest.approx((t_r - t_l) / 0.15, rel=1e-6)


# --- configuration -----------------------------------------------------------------------------------------------


def _variant(name: str, **controller: Any) -> Any:
    data = load_scenario_data(name)
    data["controller"].update(controller)
    return scenario_from_dict(data, f"{name}.toml")


def test_the_hybrid_kind_is_checked() -> None:
    with pytest.raises(ConfigError, match=r"kind: must be one of adaptive, fixed, velocity, hybrid, got 'hybird'"):
        _variant("paper-multi", kind="hybird")
    with pytest.raises(ConfigError, match=r"velocity.vel_gain: kind = \"hybrid\" needs it > 0"):
        _variant("paper-multi", kind="hybrid")  # no [controller.velocity]
    with pytest.raises(ConfigError, match=r"velocity.vel_limit: kind = \"hybrid\" needs it > 0"):
        _variant("paper-multi", kind="hybrid", velocity={"vel_gain": 1.0})
    sc = load_scenario("paper-hybrid")
    assert sc.controller.kind == "hybrid" and len(sc.controller.bank.models) == 10
    ctrl = Controller(sc.robot, sc.controller, make_trajectory(sc.trajectory))
    with pytest.raises(ValueError, match="kind 'hybrid' needs drives in velocity mode, got torque mode"):
        ControlLoop(ctrl, DriveIO(LoopbackIO(), sc.wheels.right, sc.wheels.left))
    with pytest.raises(ConfigError, match=r'kind = "hybrid" drives the wheels through the drives\' own'):
        simulate(sc, duration=0.01)


# --- the stop paths ----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def hybrid_run() -> tuple[HilResult, _Wire, Any]:
    return _run("paper-hybrid", 3.0)


def test_the_loop_sends_the_feed_forward_and_the_normal_end_zero_then_idle(hybrid_run: Any) -> None:
    res, wire, emu = hybrid_run
    assert res.result == "completed" and res.status == Status.OK
    end = res.t0 + res.sim.col("t")[-1]
    for axis in emu.axes:
        frames = wire.frames[axis.node_id]
        loop_ff = [INPUT_VEL.unpack(d)[1] for t, c, d in frames if c == Cmd.SET_INPUT_VEL and t < end - 1e-9]
        assert np.count_nonzero(loop_ff) > 0.9 * len(loop_ff) and max(abs(f) for f in loop_ff) > 0.1
        _check_zero_velocity_then_idle(wire, axis.node_id, end)  # Set_Input_Vel (0, 0): zero speed, zero ff
        assert axis.state == AxisState.IDLE and axis.input_torque == 0.0


def test_a_safe_stop_sends_zero_velocity_and_zero_feed_forward_then_idle() -> None:
    res, wire, emu = _run("paper-hybrid", 3.0, faults=[parse_fault("silent:node=1,start=1.5")])
    assert res.status == Status.STALE_FEEDBACK
    stop = res.t0 + res.stop_time
    for axis in emu.axes:
        frames = wire.frames[axis.node_id]
        before = [INPUT_VEL.unpack(d)[1] for t, c, d in frames if c == Cmd.SET_INPUT_VEL and t < stop - 1e-9]
        assert before[-1] != 0.0  # the feed-forward was on until the stop
        seq = _stop_sequence(wire, axis.node_id, stop)
        assert seq[0][0] == Cmd.SET_INPUT_VEL and INPUT_VEL.unpack(seq[0][1]) == (0.0, 0.0)
        _check_zero_velocity_then_idle(wire, axis.node_id, stop)
        assert axis.state == AxisState.IDLE and axis.torque == 0.0


def test_the_flight_log_records_the_feed_forward_each_drive_received(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A lockstep hybrid run's flight log read back: each step's ``tau_ff_right``/``tau_ff_left`` is the
    Input_Torque_FF of the Set_Input_Vel frame that step sent its wheel's drive (the first one on /can/tx at the
    step's log time), mapped back to the wheel (right direct, left mirrored: -1); and those frames are, payload
    for payload, the ones the emulated drives received."""
    from wmr_rt.flightlog.reader.reader import LogFile
    from wmr_rt.flightlog.recorder import TOPIC_TELEMETRY, TOPIC_TX

    path = tmp_path / "hybrid.mcap"
    wire = _Wire()
    res = run_lockstep(load_scenario("paper-hybrid"), duration=1.0, setup=wire.tap, log_path=path)
    assert res.result == "completed"
    times: list[float] = []
    ff: dict[int, list[float]] = {0: [], 1: []}
    sent: dict[int, list[tuple[float, bytes]]] = {0: [], 1: []}
    with LogFile(path) as log:
        for b in log.batches({TOPIC_TELEMETRY, TOPIC_TX}):
            if b.telemetry is not None and len(b.telemetry):
                times.extend(b.telemetry.log_time.tolist())
                ff[0].extend(b.telemetry.col("tau_ff_right").tolist())
                ff[1].extend(b.telemetry.col("tau_ff_left").tolist())
            if b.frames is not None:
                for fr in b.frames.rows():
                    node, cmd = fr.can_id >> 5, fr.can_id & 0x1F
                    if fr.tx and cmd == Cmd.SET_INPUT_VEL and node in sent:
                        sent[node].append((fr.t, fr.data))
    assert len(times) == len(ff[0]) >= 1000
    peak: dict[int, float] = {}
    for node, sign in ((0, 1.0), (1, -1.0)):
        # The emulated drive's input: the same Set_Input_Vel payloads, in the same order, as the log's /can/tx.
        received = [d for _, c, d in wire.frames[node] if c == Cmd.SET_INPUT_VEL]
        assert received == [d for _, d in sent[node]]
        frame_t = np.array([t for t, _ in sent[node]])
        frame_ff = np.array([INPUT_VEL.unpack(d)[1] for _, d in sent[node]])
        # The step's own frame: the first at its log time (the stop's zero frames follow the last step at the same
        # instant); log times are floats of epoch seconds (0.24 us apart), so "at" is within 10 us (a period: 1 ms).
        t = np.array(times)
        at = np.searchsorted(frame_t, t - 1e-5, side="left")
        assert np.all(at < frame_t.size) and np.all(np.abs(frame_t[at] - t) < 1e-5)
        logged = np.array(ff[node])
        np.testing.assert_array_equal(logged, frame_ff[at] / sign)
        assert np.count_nonzero(logged) > 0.9 * logged.size and np.max(np.abs(logged)) > 0.1  # it could fail
        assert np.unique(at).size == at.size  # one frame per step: no step paired with another's frame
        peak[node] = float(np.max(np.abs(logged)))
    # log info --full says what the feed-forward was, per wheel.
    capsys.readouterr()
    assert main(["log", "info", "--full", str(path)]) == 0
    line = next(x for x in capsys.readouterr().out.splitlines() if x.startswith("torque feed-forward"))
    assert "right RMS" in line and f"peak {peak[0]:.4f}" in line and f"peak {peak[1]:.4f}" in line
    # log export --telemetry writes them, every step, exactly.
    out = tmp_path / "tel.csv"
    assert main(["log", "export", str(path), "--csv", str(out), "--telemetry"]) == 0
    with out.open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == len(times)
    assert [float(r["tau_ff_right"]) for r in rows] == ff[0] and [float(r["tau_ff_left"]) for r in rows] == ff[1]


# --- closed loop on the hardware profiles, beside kind "velocity" ------------------------------------------------

COMPARE_DURATION = 20.0  # [s]; the RMS over the second half (the start's transient is the kinematic law's)


def _rms(res: HilResult, col: str | None = None) -> float:
    s = res.sim
    late = s.col("t") >= 0.5 * COMPARE_DURATION
    x = metrics.position_error(s) if col is None else s.col(col)
    return float(np.sqrt(np.mean(x[late] ** 2)))


@pytest.fixture(scope="module", params=["geared", "hoverboard"])
def pair(request: Any) -> tuple[str, HilResult, HilResult]:
    prof = request.param
    vel = run_lockstep(load_scenario(f"{prof}-velocity"), duration=COMPARE_DURATION)
    hyb = run_lockstep(load_scenario(f"{prof}-hybrid"), duration=COMPARE_DURATION)
    return prof, vel, hyb


def test_hybrid_beside_velocity_on_the_profiles(pair: tuple[str, HilResult, HilResult]) -> None:
    prof, vel, hyb = pair
    assert vel.result == hyb.result == "completed"
    h_vel, h_hyb = _rms(vel), _rms(hyb)
    ev = {k: (_rms(vel, c), _rms(hyb, c)) for k, c in (("e_v", "e_v"), ("e_omega", "e_omega"))}
    print(
        f"\n{prof}: RMS |h~| {COMPARE_DURATION / 2:g}-{COMPARE_DURATION:g} s: velocity {h_vel * 1e3:.3f} mm, hybrid"
        f" {h_hyb * 1e3:.3f} mm; RMS e_v {ev['e_v'][0]:.4g} / {ev['e_v'][1]:.4g} m/s, e_omega"
        f" {ev['e_omega'][0]:.4g} / {ev['e_omega'][1]:.4g} rad/s"
    )
    # Both settle to millimetres (the start is about 0.5 m off); |h~| with the true pose is bounded by the odometry's
    # drift (backlash, the halls), which neither kind sees: the hybrid is no worse than 1.25x the baseline.
    assert h_vel < 0.01 and h_hyb < 1.25 * h_vel
    # The feed-forward was on, and the bank adapted and switched (theta_hat moved from the initial model).
    ff = hyb.sim.col("tau_right")
    assert np.count_nonzero(ff) > 0.9 * ff.size
    assert hyb.sim.switches > 0
    th = hyb.sim.col("theta_hat_1")
    assert np.ptp(th) > 1.0
    if prof == "geared":
        # 8192-count encoders: the drives' PI leaves a velocity error the feed-forward of M_bar v_d_dot and the
        # Coriolis terms removes (measured about 3x in e_v, 4.6x in e_omega); with margin, 1.5x.
        assert ev["e_v"][1] < ev["e_v"][0] / 1.5 and ev["e_omega"][1] < ev["e_omega"][0] / 1.5
    else:
        # Hall sensors (90 counts per turn through the PLL): the velocity error is the estimate's quantisation,
        # which no feed-forward removes; the hybrid's stays within 1.2x of the baseline's.
        assert ev["e_v"][1] < 1.2 * ev["e_v"][0] and ev["e_omega"][1] < 1.2 * ev["e_omega"][0]


def test_the_hybrid_stays_off_the_torque_limit_on_a_random_payload_and_start() -> None:
    # geared-comparison's random-payloads seed 3 (payload 0.26, the start 0.46 m and 2.6 deg off the file's): with
    # the direct term Y2^T s in (37) (no K_v s in the torque to make it converge) theta_hat_2 reached its bound in
    # 3 s, its feed-forward of omega_d_dot drove the heading into oscillation and the drives sat at their torque
    # limit 45 s of 60 (RMS |h~| 0.25 m after 20 s). Without it (D84) the run settles as the baseline does.
    from hil.campaign.spec import load_spec, plan

    root = Path(__file__).resolve().parent.parent
    runs = plan(load_spec(root / "hil" / "campaigns" / "geared-comparison.toml"))
    (run,) = [r for r in runs if (r.scenario, r.controller, r.seed_index) == ("random-payloads", "geared-hybrid", 3)]
    res = run_lockstep(run.scenario_object(), duration=30.0)
    assert res.result == "completed"
    s = res.sim
    late = s.col("t") >= 20.0
    rms = float(np.sqrt(np.mean(metrics.position_error(s)[late] ** 2)))
    limit = 0.9 * 10.0  # [N m] at the wheel: the motor's 0.9 through the 10:1 gearbox
    at_limit = float(np.mean(np.abs(s.col("tau_right")[late]) >= 0.99 * limit))
    print(f"\ngeared random payload seed 3, hybrid: RMS |h~| 20-30 s {rms * 1e3:.3f} mm, at the limit {at_limit:.1%}")
    assert rms < 0.01 and at_limit < 0.05


def test_with_friction_the_feed_forward_carries_the_friction_estimate(db: Any) -> None:
    # kind = "hybrid" with [controller.dynamic] friction (D83, D84): the feed-forward is Y2 theta_hat_a with Y2's
    # friction columns at the reference wheel speeds (lambda = 0: v_r = v_d), so B_bar^{-1} maps each wheel's
    # expected friction torque f_v q_r + f_c tanh(q_r / w) straight onto that wheel's feed-forward.
    from tests.conftest import variant

    def with_friction(data: dict[str, Any]) -> None:
        dyn = data["controller"]["dynamic"]
        dyn["friction"] = True
        dyn["coulomb_width"] = 0.5
        dyn["Gamma"] = [*dyn["Gamma"], 0.0, 0.0, 0.0, 0.0]
        data["controller"]["bank"]["models"] = [[*m, 0.2, 0.1, 1.5, 0.5] for m in data["controller"]["bank"]["models"]]
        data["controller"].pop("projection", None)

    sc = variant("paper-hybrid", with_friction)
    io = LoopbackIO()
    ctrl = Controller(sc.robot, sc.controller, make_trajectory(sc.trajectory))
    drive = DriveIO(io, sc.wheels.right, sc.wheels.left, torque_reports=True, velocity=sc.controller.velocity)
    loop = ControlLoop(ctrl, drive)
    _feedback(io, 0.0, 0.0)
    io.poll(loop.on_frame)
    loop.activate(sc.initial.x, sc.initial.y, sc.initial.heading)
    _feedback(io, 1.0, 0.8)
    assert loop.tick(0.0) == Status.OK
    kin = ctrl.kinematic
    w = 0.1 * 0.2  # omega = r/(2b) (w_R - w_L)
    th = ctrl.bank.models[ctrl.bank.active].theta_hat
    assert list(th[3:]) == [0.2, 0.1, 1.5, 0.5]  # Gamma_f = 0: the friction estimates stay as configured
    tau_v = th[0] * kin.v_d_dot + th[2] * w * kin.w_d
    tau_w = th[1] * kin.w_d_dot - th[2] * w * kin.v_d
    q_r = (kin.v_d + 0.75 * kin.w_d) / 0.15  # the reference wheel speeds [rad/s]
    q_l = (kin.v_d - 0.75 * kin.w_d) / 0.15
    f_r = 0.2 * q_r + 1.5 * math.tanh(q_r / 0.5)  # each wheel's expected friction torque [N m]
    f_l = 0.1 * q_l + 0.5 * math.tanh(q_l / 0.5)
    tau_r = 0.075 * (tau_v + tau_w / 0.75) + f_r  # B_bar^{-1} of (tau_v + (f_R + f_L) / r, ...) adds f_i to wheel i
    tau_l = 0.075 * (tau_v - tau_w / 0.75) + f_l
    assert abs(f_r) > 0.5 and abs(f_r - f_l) > 0.3  # the friction part is large enough to be seen
    right, left = (
        db.get_message_by_name(f"Axis{n}_Set_Input_Vel").decode(
            bytes(io.sent(arbitration_id(n, Cmd.SET_INPUT_VEL)).data)
        )
        for n in (0, 1)
    )
    assert right["Input_Torque_FF"] == pytest.approx(f32(tau_r), rel=1e-6)
    assert left["Input_Torque_FF"] == pytest.approx(f32(-tau_l), rel=1e-6)  # the left motor is mirrored


def test_the_ascii_familys_flight_log_records_the_feed_forward_of_its_v_lines(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """On ODrive's ASCII protocol the hybrid's feed-forward is each ``v`` line's second number: the flight log's
    per-step ``tau_ff_right``/``tau_ff_left`` are, step by step, the numbers of the lines the emulated board took
    (axis 0 right, axis 1 left and mirrored: -1)."""
    from firmware_model.ascii_board import AsciiBoard
    from hil.ascii_rig import run_ascii_lockstep
    from wmr_rt.flightlog.reader.reader import load

    taken: dict[int, list[float]] = {0: [], 1: []}  # each v line's feed-forward, as the board's axis took it
    handler = AsciiBoard._COMMANDS["v"]

    def spy(board: AsciiBoard, cmd: str, use_checksum: bool) -> None:
        handler(board, cmd, use_checksum)
        axis = int(cmd.split()[1])
        assert board.axes[axis].input_torque == float(cmd.split()[3])
        taken[axis].append(board.axes[axis].input_torque)

    monkeypatch.setitem(AsciiBoard._COMMANDS, "v", spy)
    path = tmp_path / "ascii-hybrid.mcap"
    run = run_ascii_lockstep(load_scenario("paper-hybrid"), 0.5, log_path=path, baud=2_000_000)
    assert run.report.result == "completed", run.report.stop_reason
    log = load(path)
    n = log.telemetry["t"].size
    assert n == 501
    for axis, name, sign in ((0, "tau_ff_right", 1.0), (1, "tau_ff_left", -1.0)):
        logged = log.telemetry[name]
        lines = np.array(taken[axis])
        # The loop's lines start at the first feed-forward that is not bring-up's 0, one a step, in the steps' order;
        # the end's stop lines (0) follow the last step.
        first = int(np.flatnonzero(lines != 0.0)[0])
        np.testing.assert_array_equal(logged, lines[first : first + n] / sign)
        assert np.all(lines[first + n :] == 0.0) and lines.size > first + n
        assert np.count_nonzero(logged) > 0.9 * n and np.max(np.abs(logged)) > 0.1


def test_the_cia402_familys_flight_log_records_the_torque_offset_its_nodes_received(tmp_path: Path) -> None:
    """On CiA 402 drives the hybrid's feed-forward is the torque offset 0x60B2 in the RPDO (per mille of the rated
    torque): the flight log's per-step ``tau_ff_right``/``tau_ff_left`` are, step by step, the offsets the emulated
    node's two axes take from that step's RPDO (right axis 0, left axis 1 and mirrored: -1), in N m. A synchronous
    RPDO takes effect at the next SYNC, so the axes hold step k's offset after step k + 1."""
    from hil.cia402_rig import run_cia402_lockstep
    from wmr_rt.flightlog.reader.reader import load

    held: list[tuple[float, float]] = []

    def hook(t: float, loop: ControlLoop, drives: Any) -> None:
        scale = drives.rated / 1e6  # per mille of the rated torque [mN m] -> N m, as the emulated drive applies it
        right, left = (node.devices[axis].torque_offset * scale for node, axis in drives.wheel_axes)
        held.append((right, left))

    path = tmp_path / "cia402-hybrid.mcap"
    run = run_cia402_lockstep(load_scenario("paper-hybrid"), 0.3, log_path=path, on_tick_hook=hook)
    assert run.report.result == "completed", run.report.stop_reason
    log = load(path)
    got = np.column_stack([log.telemetry["tau_ff_right"], log.telemetry["tau_ff_left"]])
    want = np.array(held) * [1.0, -1.0]
    assert got.shape == want.shape == (301, 2)
    np.testing.assert_allclose(got[:-1], want[1:], rtol=1e-12, atol=0.0)
    assert np.count_nonzero(got[:, 0]) > 0.9 * len(got) and np.max(np.abs(got)) > 0.1
