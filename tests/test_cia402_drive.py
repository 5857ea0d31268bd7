"""CiA 402 drives on the robot (issue 29 item 2): wmr_rt.drive.cia402_drive's frames byte by byte, its decoding of
TPDOs, EMCY and heartbeats, its canopen bring-up, [drive.cia402]'s validation, and closed-loop runs in lockstep over the
emulated nodes (hil.cia402_rig: canopen LocalNodes with the harness's EDS on the hardware profiles' motors and plant).
"""

from __future__ import annotations

import itertools
import math
import re
import struct
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest

from firmware_model.cia402_node import EDS
from hil.cia402_rig import cia402_config, run_cia402_lockstep
from hil.scenario import load_scenario
from wmr_rt.config.controller import VelocityLoopConfig, WheelConfig, WheelsConfig
from wmr_rt.config.loader import ConfigError
from wmr_rt.drive.bringup import BringupError
from wmr_rt.drive.cia402_drive import Cia402Drive
from wmr_rt.drive.family import check_drive
from wmr_rt.drive.frame_io import FrameHandler, FrameIO, TxSlot

ROOT = Path(__file__).resolve().parent.parent
RIGHT = WheelConfig(node_id=0, direction=1, torque_limit=10.0)
LEFT = WheelConfig(node_id=1, direction=-1, torque_limit=10.0)
TWO_PI = 2.0 * math.pi


class RecordingIO(FrameIO):
    """A FrameIO that keeps every frame sent and delivers the frames a test puts in ``inbox``."""

    def __init__(self) -> None:
        super().__init__()
        self.sent: list[tuple[int, bytes]] = []
        self.inbox: list[tuple[int, bytes]] = []

    def tx_slot(self, can_id: int, dlc: int) -> TxSlot:
        return TxSlot(can_id, bytearray(dlc), None)

    def _send(self, slot: TxSlot) -> int:
        self.sent.append((slot.can_id, bytes(slot.data)))
        return 0

    def _send_frame(self, can_id: int, data: bytes, remote: bool, dlc: int | None) -> int:
        self.sent.append((can_id, bytes(data)))
        return 0

    def _poll(self, handler: FrameHandler) -> int:
        for can_id, data in self.inbox:
            self.rx_time = 1.5
            handler(can_id >> 5, can_id & 0x1F, data, len(data))
        n = len(self.inbox)
        self.inbox.clear()
        return n


def faulted(w: Any) -> bool:
    """A wheel's fault (a call, so that mypy does not narrow it across the polls a test makes)."""
    return bool(w.fault)


def dual(io: RecordingIO, kind: str = "torque", **kw: Any) -> Cia402Drive:
    """One dual-axis drive, node 5, rated torque 2 N m, 65536 increments per turn."""
    vel = VelocityLoopConfig(vel_gain=1.0, vel_limit=50.0) if kind != "torque" else None
    return Cia402Drive(io, RIGHT, LEFT, (5, 5), kind=kind, velocity=vel, rated_torque=2.0, **kw)


# --- the frames of a tick ---------------------------------------------------------------------------------------


def test_a_torque_tick_is_both_rpdos_then_the_sync_and_every_nth_tick_the_masters_heartbeat() -> None:
    io = RecordingIO()
    d = dual(io, heartbeat_every=3)
    d.encode(1.0, 0.5)  # right: +1 N m = +500 per mille of 2 N m; left mounted mirrored: -0.5 N m = -250
    assert d.send() == 0
    assert io.sent == [
        (0x205, bytes([0x0F, 0x00, 0xF4, 0x01])),  # RPDO1: controlword enable operation, 0x6071 = 500
        (0x305, bytes([0x0F, 0x00, 0x06, 0xFF])),  # RPDO2 (axis 1: 0x6840, 0x6871) = -250
        (0x080, b""),  # SYNC
        (0x77F, bytes([0x05])),  # the master's heartbeat (node 127, OPERATIONAL)
    ]
    assert io.sent[0][1] == struct.pack("<Hh", 0x0F, 500) and io.sent[1][1] == struct.pack("<Hh", 0x0F, -250)
    assert (d.right.applied, d.left.applied) == (1.0, 0.5)
    io.sent.clear()
    for _ in range(3):
        d.send()
    assert [c for c, _ in io.sent] == [0x205, 0x305, 0x080] * 3 + [0x77F]  # sends 2, 3, 4: the heartbeat at 4


def test_torques_are_rounded_to_per_mille_and_clamped_to_the_limit() -> None:
    io = RecordingIO()
    d = dual(io)
    d.encode(0.003, -100.0)  # 1.5 per mille rounds away from zero to 2; -100 N m clamps to the 10 N m limit
    assert struct.unpack("<h", d.right.data[2:4])[0] == 2 and d.right.applied == pytest.approx(0.004)
    assert struct.unpack("<h", d.left.data[2:4])[0] == 5000  # mirrored: -10 N m at the wheel is +10 at the motor
    assert d.left.saturated and d.left.applied == -10.0
    d.encode(math.nan, math.inf)
    assert bytes(d.right.data[2:4]) == bytes(d.left.data[2:4]) == b"\x00\x00"
    assert d.right.nonfinite_commands == d.left.nonfinite_commands == 1.0


def test_the_rated_torque_caps_the_limit_at_int16s_range() -> None:
    io = RecordingIO()
    d = Cia402Drive(io, RIGHT, LEFT, (5, 5), rated_torque=0.1)  # 32767 per mille = 3.2767 N m < 10 N m
    d.encode(5.0, 0.0)
    assert struct.unpack("<h", d.right.data[2:4])[0] == 32767 and d.right.saturated


def test_csv_rpdos_carry_the_target_velocity_and_hybrids_the_torque_offset() -> None:
    io = RecordingIO()
    d = dual(io, kind="velocity")
    d.encode_velocity(TWO_PI, -0.5 * TWO_PI, 1.0, 1.0)  # 1 turn/s; mirrored left: +0.5 turn/s; no feed-forward
    assert bytes(d.right.data) == struct.pack("<Hi", 0x0F, 65536)
    assert bytes(d.left.data) == struct.pack("<Hi", 0x0F, 32768) and d.right.motor_ff == 0.0
    io = RecordingIO()
    h = dual(io, kind="hybrid")
    h.encode_velocity(TWO_PI, 0.0, 1.0, -0.25)  # feed-forward: 500 per mille; mirrored left 0.25 N m: 125
    assert bytes(h.right.data) == struct.pack("<Hih", 0x0F, 65536, 500)
    assert bytes(h.left.data) == struct.pack("<Hih", 0x0F, 0, 125)
    assert h.left.applied_ff == -0.25 and h.right.applied_vel == pytest.approx(TWO_PI)


def test_zero_is_the_zero_target_then_the_quick_stop() -> None:
    io = RecordingIO()
    d = dual(io)
    d.encode(1.0, 1.0)
    d.send()
    io.sent.clear()
    d.zero()
    assert io.sent == [
        (0x205, bytes([0x0F, 0, 0, 0])),
        (0x305, bytes([0x0F, 0, 0, 0])),
        (0x080, b""),
        (0x205, bytes([0x02, 0, 0, 0])),  # controlword quick stop
        (0x305, bytes([0x02, 0, 0, 0])),
        (0x080, b""),
    ]


# --- what is received --------------------------------------------------------------------------------------------


def test_tpdos_become_the_wheels_feedback_state_and_torque() -> None:
    io = RecordingIO()
    d = dual(io)
    io.inbox += [
        (0x185, struct.pack("<ii", 3 * 65536, -32768)),  # axis 0: 3 turns, -0.5 turn/s
        (0x385, struct.pack("<ii", 3 * 65536, -32768)),  # axis 1 (TPDO3): the left wheel, mirrored
        (0x285, struct.pack("<HhH", 0x0237, 250, 0)),  # OPERATION ENABLED, torque actual 0.5 N m
        (0x485, struct.pack("<HhH", 0x0237, -1000, 0)),
    ]
    d.right.age = d.left.age = 1.0
    assert d.poll() == 4
    assert d.right.angle == pytest.approx(3 * TWO_PI) and d.right.speed == pytest.approx(-0.5 * TWO_PI)
    assert d.left.angle == pytest.approx(-3 * TWO_PI) and d.left.speed == pytest.approx(0.5 * TWO_PI)
    assert (d.right.age, d.right.rx_time, d.right.received) == (0.0, 1.5, 1.0)
    assert d.right.torque_target == 0.5 and d.left.torque_target == -2.0
    assert not (d.right.fault or d.left.fault) and d.right.axis_state == 4 and d.fault_text() == ""


def test_the_feedback_is_stamped_with_the_sync_it_answers() -> None:
    # Both axes sample at the SYNC: their feedback's time is the SYNC's (on the session clock), not each TPDO's
    # arrival, so the two wheels' angles are of one instant (D91's alignment moves neither).
    io = RecordingIO()
    t = [10.0]
    io.set_clock(lambda: t[0])
    d = dual(io)
    d.encode(0.0, 0.0)
    d.send()
    t[0] = 10.0007
    io.inbox += [(0x185, struct.pack("<ii", 0, 0)), (0x385, struct.pack("<ii", 0, 0))]
    d.poll()
    assert d.right.rx_time == d.left.rx_time == 10.0


def test_a_statusword_out_of_operation_enabled_is_a_fault_naming_node_axis_and_state() -> None:
    io = RecordingIO()
    d = dual(io)
    io.inbox.append((0x285, struct.pack("<HhH", 0x0218, 0, 0x2310)))  # FAULT, error code over-current
    d.poll()
    assert faulted(d.right) and d.right.axis_error and not faulted(d.left)
    assert d.fault_text() == "node 5 axis 0 (right wheel): statusword 0x0218: FAULT, error code 0x2310"
    io.inbox.append((0x485, struct.pack("<HhH", 0x0217, 0, 0)))  # QUICK STOP ACTIVE: no error bit, still a stop
    d.poll()
    assert faulted(d.left) and not d.left.axis_error
    assert "node 5 axis 1 (left wheel): statusword 0x0217: QUICK STOP" in d.fault_text()


def test_an_emcy_faults_the_nodes_wheels_and_names_its_code() -> None:
    io = RecordingIO()
    d = Cia402Drive(io, replace(RIGHT, node_id=3), replace(LEFT, node_id=4), (3, 4), rated_torque=2.0)
    io.inbox.append((0x084, struct.pack("<HB5x", 0x0000, 0)))  # error reset: nothing
    d.poll()
    assert not faulted(d.left)
    io.inbox.append((0x084, struct.pack("<HB5x", 0x3210, 0x05)))  # node 4: DC link over-voltage
    d.poll()
    assert faulted(d.left) and not faulted(d.right) and d.emcy_frames == 2.0
    assert d.fault_text() == "node 4 (left wheel): EMCY error code 0x3210"
    io.inbox.append((0x284, struct.pack("<HhH", 0x0237, 0, 0)))  # a later OPERATION ENABLED does not clear it
    d.poll()
    assert d.left.fault


def test_a_silent_heartbeat_ages_the_feedback_past_the_limit_and_a_non_operational_one_faults() -> None:
    io = RecordingIO()
    d = Cia402Drive(
        io,
        replace(RIGHT, node_id=3),
        replace(LEFT, node_id=4),
        (3, 4),
        rated_torque=2.0,
        consumer_ticks=3,
        stale_periods=5,
    )
    for _ in range(4):
        io.inbox.append((0x704, b"\x05"))  # node 4 beats, node 3 does not
        d.poll()
    assert d.silent == [True, False] and d.right.age == 6.0 and d.left.age == 0.0
    assert "node 3 (right wheel): no heartbeat for longer than the consumer time (3 periods)" in d.fault_text()
    io.inbox.append((0x704, b"\x7f"))  # node 4 says PRE-OPERATIONAL: its PDOs have stopped
    d.poll()
    assert d.left.fault and "node 4 (left wheel): NMT PRE-OPERATIONAL" in d.fault_text()


def test_frames_of_other_ids_and_short_frames_are_counted_not_taken() -> None:
    io = RecordingIO()
    d = dual(io)
    io.inbox += [(0x186, bytes(8)), (0x185, bytes(7)), (0x285, bytes(5))]
    d.poll()
    assert (d.other_frames, d.bad_dlc, d.right.received) == (1.0, 2.0, 0.0)


# --- closed loop in lockstep -------------------------------------------------------------------------------------


def test_paper_multi_tracks_on_one_dual_axis_node_as_on_the_other_families() -> None:
    run = run_cia402_lockstep(load_scenario("paper-multi"), 20.0, dual=True)
    assert run.report.result == "completed" and run.ticks == 20001
    # CAN Simple and ASCII give 0.76-0.78 mm RMS here (tools.bench_drive --tracking); the bound leaves room
    assert run.rms_error < 1.5e-3 and run.max_error < 3e-3
    assert run.report.counters["missed_feedback"] <= 2.0
    bring = "\n".join(run.report.bringup)
    assert "node 1 axis 0 (right wheel): OPERATION ENABLED, CST, rated torque 3.334 N m" in bring
    assert run.states == ["node 1 axis 0: SWITCH_ON_DISABLED", "node 1 axis 1: SWITCH_ON_DISABLED"]  # shut down


def test_geared_multi_tracks_on_two_single_axis_nodes() -> None:
    run = run_cia402_lockstep(load_scenario("geared-multi"), 15.0, dual=False)
    assert run.report.result == "completed"
    assert run.rms_error < 3e-3  # ASCII 1.15 mm, the dual-axis node 1.13 mm; CAN Simple 4.7 mm
    assert run.states == ["node 1 axis 0: SWITCH_ON_DISABLED", "node 2 axis 0: SWITCH_ON_DISABLED"]


def test_paper_velocity_runs_in_csv() -> None:
    run = run_cia402_lockstep(load_scenario("paper-velocity"), 12.0, dual=False, record_frames=True)
    assert run.report.result == "completed" and run.rms_error < 1.5e-3
    rpdos = [d for _, c, d in run.frames if c == 0x201]
    assert rpdos and all(len(d) == 6 for d in rpdos)  # controlword + 0x60FF (int32)
    assert run.drives.nodes[0].device.mode == 9 and "CSV" in "\n".join(run.report.bringup)


def test_a_ticks_frames_on_the_wire_are_the_drives_buffers() -> None:
    run = run_cia402_lockstep(load_scenario("paper-multi"), 0.5, dual=True, record_frames=True)
    syncs = [i for i, (_, c, _) in enumerate(run.frames) if c == 0x080]
    # a tick mid-run: the axis 0 RPDO, the axis 1 RPDO, the SYNC (the master's heartbeat after it every 20 ticks)
    i = syncs[len(syncs) // 2]
    (_, c0, d0), (_, c1, d1), _ = run.frames[i - 2 : i + 1]
    assert (c0, c1) == (0x201, 0x301) and d0[:2] == d1[:2] == b"\x0f\x00" and len(d0) == len(d1) == 4
    assert run.frames[i][2] == b""
    beats = [t for t, c, _ in run.frames if c == 0x77F and t > 0.2]  # the loop's (bring-up's pump beats before)
    gaps = [b - a for a, b in itertools.pairwise(beats)]
    assert len(beats) > 10 and all(abs(g - 0.02) < 1e-6 for g in gaps)  # every 20 ticks: heartbeat_ms 20


# --- the stops ---------------------------------------------------------------------------------------------------


def test_an_emcy_stops_the_robot_with_a_quick_stop_then_disable_voltage() -> None:
    run = run_cia402_lockstep(load_scenario("paper-multi"), 4.0, dual=True, emcy_at=2.0, record_frames=True)
    assert run.report.result == "safe stop: node_error"
    assert abs(run.report.stop_time - 2.001) < 1e-9  # the tick after the EMCY
    assert "node 1 axis 0 (right wheel): EMCY error code 0x2310" in run.report.stop_reason
    frames = [(c, d) for _, c, d in run.frames]
    quick = next(i for i, (c, d) in enumerate(frames) if c == 0x201 and d[0] == 0x02)
    # the zero target at a SYNC, then the quick stop at the next
    assert frames[quick - 3 : quick + 3] == [
        (0x201, b"\x0f\x00\x00\x00"),
        (0x301, b"\x0f\x00\x00\x00"),
        (0x080, b""),
        (0x201, b"\x02\x00\x00\x00"),
        (0x301, b"\x02\x00\x00\x00"),
        (0x080, b""),
    ]
    later = frames[quick + 3 :]
    assert (0x201, b"\x00\x00\x00\x00") in later  # shutdown: disable voltage on the RPDOs
    sdo = [d for c, d in later if c == 0x601]
    assert any(d[1:3] == b"\x40\x60" and d[0] & 0xE0 == 0x20 for d in sdo)  # and over SDO: a download of 0x6040
    assert run.session.shutdown_log[-1] == "node 1 (right wheel and left wheel): NMT pre-operational"
    assert run.states[0] == "node 1 axis 0: FAULT"


def test_a_node_that_stops_its_heartbeat_stops_the_robot() -> None:
    run = run_cia402_lockstep(load_scenario("paper-multi"), 4.0, dual=False, silent_at=2.0)
    assert run.report.result == "safe stop: stale_feedback"
    assert "node 1 (right wheel): no heartbeat for longer than the consumer time (60 periods)" in run.report.stop_reason
    assert 2.04 <= run.report.stop_time <= 2.08  # the consumer time: three heartbeats of 20 ms


def test_a_node_that_stops_answering_sync_stops_the_robot() -> None:
    run = run_cia402_lockstep(load_scenario("paper-multi"), 4.0, dual=False, sync_lost_at=2.0)
    assert run.report.result == "safe stop: stale_feedback"
    assert "node 1 (right wheel): no encoder estimate for 6 periods (limit 5)" in run.report.stop_reason
    assert "node 2" not in run.report.stop_reason


def test_a_node_in_fault_at_bring_up_is_reset_then_enabled() -> None:
    run = run_cia402_lockstep(load_scenario("paper-multi"), 1.0, dual=True, fault_at_bringup=True)
    assert run.report.result == "completed"
    assert "node 1 axis 0 (right wheel): FAULT (error code 0x2310) at bring-up: fault reset" in run.report.bringup
    numbers = [n for _, _, n in run.drives.nodes[0].devices[0].transitions]
    assert numbers[:6] == [13, 14, 15, 2, 3, 4]  # the fault, its reaction, the reset, the standard path


# --- bring-up and configuration refusals -------------------------------------------------------------------------


def _strip(tmp_path: Path, *indices: str) -> Path:
    """The harness's EDS without the objects ``indices`` (as "6076"): a user's drive lacking them."""
    text = EDS.read_text()
    for index in indices:
        text = re.sub(rf"\n\[{index}(sub\d+)?\]\n(?:[^\[]*\n)", "\n", text, flags=re.IGNORECASE)
        text = re.sub(rf"\n\d+=0x{index}\n", "\n", text, flags=re.IGNORECASE)
    out = tmp_path / "user.eds"
    out.write_text(text)
    return out


def test_a_missing_node_stops_bring_up_naming_it() -> None:
    sc = load_scenario("paper-multi")
    cfg = cia402_config(sc, 1.0, dual=False)
    cfg = replace(
        cfg,
        wheels=WheelsConfig(right=cfg.wheels.right, left=replace(cfg.wheels.left, node_id=3)),
        drive=replace(cfg.drive, cia402=replace(cfg.drive.cia402, nodes=(1, 3))),
    )
    with pytest.raises(BringupError, match=r"node 3 \(left wheel\): no boot-up message within 1 s of NMT reset"):
        run_cia402_lockstep(sc, 1.0, dual=False, cfg=cfg)


def test_an_eds_without_rated_torque_needs_the_override(tmp_path: Path) -> None:
    sc = load_scenario("paper-multi")
    eds = _strip(tmp_path, "6076", "6876")
    cfg = cia402_config(sc, 0.5, dual=True)
    cfg = replace(cfg, drive=replace(cfg.drive, cia402=replace(cfg.drive.cia402, eds=str(eds))))
    with pytest.raises(BringupError, match=r"node 1 axis 0 \(right wheel\): its EDS has no rated torque 0x6076: give"):
        run_cia402_lockstep(sc, 0.5, dual=True, cfg=cfg)
    cfg = replace(cfg, drive=replace(cfg.drive, cia402=replace(cfg.drive.cia402, rated_torque=3.334)))
    run = run_cia402_lockstep(sc, 0.5, dual=True, cfg=cfg)  # the user's EDS, the configured rated torque
    assert run.report.result == "completed"


def test_hybrid_needs_the_torque_offset_in_the_eds_and_a_dual_axis_drive_its_second_axis(tmp_path: Path) -> None:
    sc = load_scenario("paper-hybrid")
    cfg = cia402_config(sc, 1.0, dual=False)
    check_drive(cfg)  # the harness's EDS maps 0x60B2
    no_offset = replace(
        cfg, drive=replace(cfg.drive, cia402=replace(cfg.drive.cia402, eds=str(_strip(tmp_path, "60B2"))))
    )
    with pytest.raises(ConfigError, match=r'\[controller\] kind: "hybrid" sends its torque feed-forward as the torque'):
        check_drive(no_offset)
    one_axis = _strip(tmp_path, "6871", "6840")
    cfg = cia402_config(load_scenario("paper-multi"), 1.0, dual=True)
    cfg = replace(cfg, drive=replace(cfg.drive, cia402=replace(cfg.drive.cia402, eds=str(one_axis))))
    with pytest.raises(ConfigError, match=r"\[drive.cia402\] eds: user.eds has no object 0x6840 \(the second axis's"):
        check_drive(cfg)
    missing = replace(cfg, drive=replace(cfg.drive, cia402=replace(cfg.drive.cia402, eds=str(tmp_path / "none.eds"))))
    with pytest.raises(ConfigError, match=r"\[drive.cia402\] eds: no such file"):
        check_drive(missing)


def _robot_toml(tmp_path: Path, drive: str, wheels: tuple[int, int] = (0, 1)) -> Path:
    text = (ROOT / "configs" / "robot.toml").read_text()
    text = text.replace('protocol = "0.6"', 'protocol = "cia402"')
    text = text.replace("[wheels.right]\nnode_id = 0", f"[wheels.right]\nnode_id = {wheels[0]}")
    text = text.replace("[wheels.left]\nnode_id = 1", f"[wheels.left]\nnode_id = {wheels[1]}")
    path = tmp_path / "r.toml"
    path.write_text(text + "\n[drive.cia402]\n" + drive + "\n")
    return path


@pytest.mark.parametrize(
    ("drive", "wheels", "message"),
    [
        (
            'nodes = [1, 2]\neds = "x.eds"',
            (0, 1),
            r"\[wheels.right\] node_id: 0, but the right wheel's drive is node 1",
        ),
        ('node = 3\neds = "x.eds"', (0, 1), r"\[drive.cia402\] node: one node drives both wheels only as a dual-axis"),
        ('node = 3\naxes = 2\nnodes = [1, 2]\neds = "x.eds"', (0, 1), r"\[drive.cia402\] nodes: a dual-axis drive"),
        ("node = 3\naxes = 2", (0, 1), r"\[drive.cia402\] eds: protocol \"cia402\" needs the drive's EDS"),
        ('nodes = [2, 2]\neds = "x.eds"', (2, 3), r"\[drive.cia402\] nodes: both wheels on node 2"),
        ('nodes = [1, 200]\neds = "x.eds"', (1, 2), r"\[drive.cia402\] nodes: node ids are 1-127, got 200"),
        ('node = 3\naxes = 2\nmaster_id = 3\neds = "x.eds"', (0, 1), r"\[drive.cia402\] master_id: 3 is a drive's"),
        ('node = 3\naxes = 2\nheartbeat_ms = 100\neds = "x.eds"', (0, 1), r"heartbeat_ms: 100 ms must be under"),
        ('node = 3\naxes = 2\nconsumer_ms = 20\neds = "x.eds"', (0, 1), r"consumer_ms: 20 ms must be longer than"),
        ('node = 3\naxes = 2\nnode_id = 3\neds = "x.eds"', (0, 1), r"\[drive.cia402\] unknown key 'node_id'"),
        (
            'node = 3\naxes = 2\neds = "x.eds"',
            (1, 2),
            r"\[wheels.right\] node_id: 1, but the right wheel's drive is axis 0",
        ),
    ],
)
def test_drive_cia402_is_validated_at_load_naming_the_key(
    tmp_path: Path, drive: str, wheels: tuple[int, int], message: str
) -> None:
    from wmr_rt.config.robot import load_robot_config

    with pytest.raises(ConfigError, match=message):
        load_robot_config(_robot_toml(tmp_path, drive, wheels))


def test_a_cia402_config_loads_and_its_eds_is_the_config_folders(tmp_path: Path) -> None:
    from wmr_rt.config.robot import load_robot_config
    from wmr_rt.drive.family import cia402_eds

    cfg = load_robot_config(_robot_toml(tmp_path, 'node = 4\naxes = 2\nheartbeat_ms = 50\neds = "drive.eds"'))
    c = cfg.drive.cia402
    assert (cfg.drive.family, c.node_ids(), c.consumer_time, c.master_id) == ("cia402", (4, 4), 0.15, 127)
    assert cia402_eds(cfg) == tmp_path / "drive.eds"
    single = load_robot_config(_robot_toml(tmp_path, 'nodes = [5, 6]\neds = "/abs.eds"', (5, 6)))
    assert single.drive.cia402.node_ids() == (5, 6) and cia402_eds(single) == Path("/abs.eds")
    text = (ROOT / "configs" / "robot.toml").read_text() + '\n[drive.cia402]\nnode = 3\naxes = 2\neds = "x.eds"\n'
    (tmp_path / "c.toml").write_text(text)
    with pytest.raises(ConfigError, match=r'\[drive.cia402\]: only for protocol = "cia402", not \'0.6\''):
        load_robot_config(tmp_path / "c.toml")


def test_every_familys_bringup_logs_and_tells_each_line_on_the_sessions_clock_and_default_timeouts() -> None:
    """What the three families' bring-ups share (wmr_rt.drive.bringup.BringupSession): the drive and its link, the
    session's clock and sleep, Timeouts() when given none, each line said kept in the log and told to on_line."""
    import socket

    from hil.loopback_io import LoopbackIO
    from wmr_rt.drive.ascii_drive import AsciiDrive, SerialLink
    from wmr_rt.drive.bringup import Timeouts
    from wmr_rt.drive.wheels import DriveIO

    robot, board = socket.socketpair()
    try:
        drives = [
            DriveIO(LoopbackIO(), RIGHT, LEFT),
            AsciiDrive(SerialLink(robot.fileno(), "serial:test"), RIGHT, LEFT),
            dual(RecordingIO()),
        ]
        for drive in drives:
            heard: list[str] = []

            def clock() -> float:
                return 7.25

            def sleep(dt: float) -> None:
                raise AssertionError("no wait here")

            b: Any = drive.bringup(clock, sleep, None, heard.append)
            assert b.drive is drive and b.io is drive.io, drive.family
            assert b.clock is clock and b.sleep is sleep, drive.family
            assert b.timeouts == Timeouts() and b.timeouts.heartbeat == 1.0, drive.family
            assert b.log == [] and heard == [], drive.family
            b.say("first line")
            b.say("second line")
            assert b.log == heard == ["first line", "second line"], drive.family
            quiet: Any = drive.bringup(clock, sleep, Timeouts(heartbeat=0.25), None)
            quiet.say("only logged")
            assert quiet.log == ["only logged"] and quiet.timeouts.heartbeat == 0.25, drive.family
            assert heard == ["first line", "second line"], drive.family
    finally:
        robot.close()
        board.close()


def test_families_is_one_table() -> None:
    from wmr_rt.config import robot
    from wmr_rt.drive import interface

    assert interface.FAMILIES is robot.FAMILIES == ("cansimple", "cia402", "ascii")


def test_the_flight_log_records_every_canopen_frame_and_log_frames_names_them(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # Issue 29 item 5: bring-up's NMT and SDO, the loop's RPDOs, SYNCs and TPDOs, the heartbeats both ways, in the
    # log, read back by `wmr-rt log frames` and named by COB-ID; the protocol from the recorded configuration.
    from wmr_rt.cli.log import recorded_protocol
    from wmr_rt.cli.main import main
    from wmr_rt.flightlog.reader.reader import LogFile

    log_path = tmp_path / "cia402.mcap"
    run = run_cia402_lockstep(load_scenario("paper-multi"), 0.5, dual=False, log_path=log_path)
    assert run.report.exit_code == 0, run.report.result
    assert main(["log", "frames", str(log_path), "--protocol", "cia402"]) == 0
    lines = capsys.readouterr().out.splitlines()
    text = "\n".join(lines)
    for expected in (
        "NMT reset comm (node 1)",
        "NMT start (node 2)",
        "node 1 heartbeat BOOT-UP",
        "node 1 SDO request download 0x6060:0",  # the mode of operation
        "node 2 SDO response upload 0x6076:0",  # the rated torque read
        "node 1 SDO request download 0x1016:1",  # the drives' consumer of the robot's heartbeat
        "node 127 heartbeat OPERATIONAL",  # the robot's own heartbeat
        "node 1 axis 0 TPDO OPERATION_ENABLED (0x0237)",
        "node 2 heartbeat OPERATIONAL",
    ):
        assert expected in text, expected
    rpdo = [ln for ln in lines if " TX 201 [4] " in ln]
    syncs = [ln for ln in lines if " TX 080 [0] " in ln and ln.endswith("SYNC")]
    assert len(rpdo) >= 400 and len(syncs) >= len(rpdo)  # a tick's RPDO and SYNC, 0.5 s at 1 kHz
    assert all("RPDO controlword 0x000f target torque" in ln for ln in rpdo[:-5])
    assert any("controlword 0x0002" in ln for ln in rpdo[-5:])  # the quick stop at the end
    assert any(" RX 181 [8] " in ln and "TPDO position" in ln for ln in lines)
    with LogFile(log_path) as log:
        assert recorded_protocol(log) == "0.6"  # this harness run recorded no robot configuration


def test_log_frames_takes_the_protocol_from_the_recorded_configuration() -> None:
    from wmr_rt.cli.log import recorded_protocol

    class Log:
        def __init__(self, contents: str) -> None:
            self.metadata = {"wmr_rt.versions": {"python": "3.11"}, "config:robot.toml": {"contents": contents}}

    assert recorded_protocol(Log('[drive]\nprotocol = "cia402"\n')) == "cia402"  # type: ignore[arg-type]
    assert recorded_protocol(Log('[drive]\nprotocol = "cansimple"\nversion = "0.5"\n')) == "0.5"  # type: ignore[arg-type]
    assert recorded_protocol(Log('[drive]\nprotocol = "0.5"\n')) == "0.5"  # type: ignore[arg-type]
    assert recorded_protocol(Log("not toml [")) == "0.6"  # type: ignore[arg-type]
    assert recorded_protocol(Log("[robot]\n")) == "0.6"  # type: ignore[arg-type]
