"""Faults and bad input: the injection layer, the controller's reactions, and the reduced fault campaign.

The campaign asserts the issue's goals on every case: detected, zero torque at the drives within 3 periods of
detecting stale feedback, no crash, a complete and readable MCAP log (``python -m tools.fault_campaign`` prints
the full table).
"""

from __future__ import annotations

import math
import struct
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.campaign.faults import PERIODS_GOAL, cases, format_table, legend, run_campaign
from hil.faults import KIND_KEYS, KINDS, FaultInjector, FaultSpec, FaultyBus, parse_fault
from hil.hil_run import run_lockstep
from hil.loopback_io import LoopbackIO
from hil.scenario import load_scenario, scenario_from_dict
from tests.conftest import scenario_dict
from wmr_rt.config.controller import WheelConfig
from wmr_rt.config.loader import ConfigError
from wmr_rt.drive.odrive_can import ENCODER_ESTIMATES, Cmd, ODriveError06, arbitration_id
from wmr_rt.drive.wheels import FRAME_OUT_OF_RANGE, FRAME_USED, DriveIO
from wmr_rt.status import Status

ENC0 = arbitration_id(0, Cmd.GET_ENCODER_ESTIMATES)
ENC1 = arbitration_id(1, Cmd.GET_ENCODER_ESTIMATES)


# --- specs: command line and scenario files ---------------------------------------------------------------


def test_cli_fault_specs_parse_with_their_types() -> None:
    f = parse_fault("corrupt:mode=nan,rate=0.25,start=3,node=1")
    assert (f.kind, f.mode, f.rate, f.start, f.node) == ("corrupt", "nan", 0.25, 3.0, 1)
    assert parse_fault("node_error:error=0x2000").error == int(ODriveError06.MOTOR_OVER_TEMP)
    assert parse_fault("silent").label() == "silent"
    assert parse_fault("loss:rate=0.1,start=2").label() == "loss(start=2, rate=0.1)"


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("meteor", r"kind: unknown fault 'meteor'"),
        ("loss:rat=0.1", r"unknown key 'rat'"),
        ("loss:rate=1.5", r"rate: a probability must be <= 1"),
        ("loss:rate", r"expected key=value, got 'rate'"),
        ("loss:direction=sideways", r"direction: expected one of to_robot, to_drives, both"),
        ("corrupt:mode=shuffle", r"mode: expected one of dlc, nan, inf, range"),
        ("silent:node=99", r"node: a node id 0..63 or -1"),
        ("latency:delay=-1", r"delay: must be >= 0"),
        ("node_error:error=0x1ffffffff", r"'node_error:error=0x1ffffffff': error: error bits 0x1\.\.0xFFFFFFFF"),
        ("node_error:error=-1", r"error: error bits"),
        ("node_error:error=0", r"error: error bits"),
        ("loss:seed=-1", r"seed: must be in 0 \.\. 2\*\*64 - 1"),
        ("payload:factor=1e-300", r"factor: must be in \[0\.1, 10\]"),
        ("loss:rate=0.5,rate=0.7", r"rate: given twice"),
        ("loss:kind=silent", r"the kind is the text before ':'"),
        ("silent:rate=0.5", r"rate: not a parameter of 'silent'"),
        ("bus_off:node=1", r"node: not a parameter of 'bus_off'"),
        ("corrupt:direction=both", r"direction: not a parameter of 'corrupt'"),
        ("loss:start=1" + "0" * 400, r"start: must be finite"),
    ],
)
def test_bad_cli_fault_specs_name_the_problem(text: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        parse_fault(text)


@pytest.mark.parametrize("kind", KINDS)
def test_every_kind_takes_its_keys_and_refuses_the_others(kind: str) -> None:
    valid = {
        "node": "1",
        "direction": "both",
        "rate": "0.5",
        "delay": "0.01",
        "jitter": "0.01",
        "mode": "dlc",
        "error": "0x2000",
        "factor": "2",
        "limit": "0.5",
    }
    for key in ("start", "duration", "seed", *KIND_KEYS[kind]):
        value = valid.get(key, "1")
        assert parse_fault(f"{kind}:{key}={value}").kind == kind
    for key in set(valid) - set(KIND_KEYS[kind]):
        with pytest.raises(ConfigError, match=f"{key}: not a parameter of '{kind}'"):
            parse_fault(f"{kind}:{key}={valid[key]}")
    data = scenario_dict("paper-multi")
    for key in set(valid) - set(KIND_KEYS[kind]):  # a scenario's [[faults]] the same way
        data["faults"] = [{"kind": kind, key: 1}]
        with pytest.raises(ConfigError, match=rf"with-faults\.toml: \[faults\[0\]\] {key}: not a parameter"):
            scenario_from_dict(data, "with-faults.toml")


def test_scenario_faults_table_loads_and_drives_the_run() -> None:
    data = scenario_dict("paper-multi")
    data["faults"] = [{"kind": "silent", "node": 1, "start": 0.5}]
    sc = scenario_from_dict(data, "with-faults.toml")
    assert sc.faults == (FaultSpec("silent", node=1, start=0.5),)
    res = run_lockstep(sc, duration=2.0)  # the scenario's faults are the default
    assert res.result == "safe stop: stale_feedback"
    assert res.stop_time == pytest.approx(0.505)
    assert "node 1 (left wheel)" in res.stop_reason


@pytest.mark.parametrize(
    ("faults", "message"),
    [
        ({"kind": "loss", "rat": 0.1}, r"with-faults\.toml: \[faults\[0\]\] unknown key 'rat'"),
        ({"rate": 0.1}, r"with-faults\.toml: \[faults\[0\]\] missing key 'kind'"),
        ("loss", r"with-faults\.toml: \[\[faults\]\] entry 0 must be a table"),
    ],
)
def test_bad_scenario_faults_name_the_file_entry_and_key(faults: Any, message: str) -> None:
    data = scenario_dict("paper-multi")
    data["faults"] = [faults]
    with pytest.raises(ConfigError, match=message):
        scenario_from_dict(data, "with-faults.toml")


# --- the injection layer, frame by frame ------------------------------------------------------------------


class _FakeAxis:
    def __init__(self, node_id: int) -> None:
        self.node_id = node_id
        self.torque = 1.0
        self.silent = False
        self.armed = True
        self.errors = 0

        class Cfg:
            torque_limit = 200.0

        self.cfg = Cfg()

    def inject_error(self, bits: int) -> None:
        self.errors |= bits
        self.torque = 0.0


class _FakeEmulator:
    """Just enough of a DriveEmulator: time, two axes, a plant with theta, a frame sink."""

    def __init__(self) -> None:
        self.now = 0.0
        self.h = 0.001
        self.axes = [_FakeAxis(0), _FakeAxis(1)]
        self.received: list[tuple[int, bytes]] = []

        class Plant:
            theta = (38.0, 20.0, 10.8)

            def set_theta(self, theta: tuple[float, ...]) -> None:
                self.theta = theta  # type: ignore[assignment]

        self.plant = Plant()

    def advance_to(self, t: float) -> None:
        self.now = t

    def on_frame(self, can_id: int, data: bytes, is_remote: bool = False) -> None:
        self.received.append((can_id, data))


def _injector(*faults: FaultSpec) -> tuple[FaultInjector, list[tuple[int, bytes]], _FakeEmulator]:
    sent: list[tuple[int, bytes]] = []
    inj = FaultInjector(faults, lambda i, d: sent.append((i, d)))
    emu = _FakeEmulator()
    inj.attach(emu)
    inj.arm(0.0)
    return inj, sent, emu


def _enc(pos: float) -> bytes:
    return ENCODER_ESTIMATES.pack(pos, 0.5)


def _periods(inj: FaultInjector, n: int, node_ids: tuple[int, ...] = (0,)) -> None:
    for k in range(n):
        inj.advance_to(k * 0.001)
        for node in node_ids:
            inj.to_robot(arbitration_id(node, Cmd.GET_ENCODER_ESTIMATES), _enc(float(k)))


@pytest.mark.parametrize("cmd", [Cmd.SET_INPUT_TORQUE, Cmd.SET_INPUT_VEL])
def test_auto_arm_starts_loop_time_at_the_loops_first_command(cmd: Cmd) -> None:
    # An emulator in its own process: bring-up's zero commands every 10 ms, then the loop's every period. Loop
    # time 0 is the loop's first command, in torque mode and in velocity mode alike; other frames do not arm.
    inj = FaultInjector((FaultSpec("loss", start=0.5),), lambda i, d: None, auto_arm=True)
    emu = _FakeEmulator()
    inj.attach(emu)

    def to_drives(t: float, c: Cmd) -> None:
        emu.now = t
        for node in (0, 1):
            inj.on_frame(arbitration_id(node, c), bytes(8))

    for k in range(6):  # bring-up
        to_drives(0.01 * k, cmd)
    for k in range(5):  # axis-state requests 1 ms apart are not the loop's commands
        to_drives(0.0505 + 0.001 * k, Cmd.SET_AXIS_STATE)
    assert inj.t0 is None
    for k in range(3):  # the loop, from 0.06 s
        to_drives(0.06 + 0.001 * k, cmd)
    assert inj.t0 == pytest.approx(0.06)


def test_loss_rate_is_the_probability_and_a_seed_repeats_it() -> None:
    inj, sent, _ = _injector(FaultSpec("loss", rate=0.1, seed=7))
    _periods(inj, 5000)
    assert inj.up.dropped == 5000 - len(sent)
    assert 0.08 < inj.up.dropped / 5000 < 0.12
    again, sent2, _ = _injector(FaultSpec("loss", rate=0.1, seed=7))
    _periods(again, 5000)
    assert sent2 == sent


def test_a_burst_drops_everything_in_its_window_only() -> None:
    inj, sent, _ = _injector(FaultSpec("loss", start=0.010, duration=0.005))
    _periods(inj, 30)
    positions = [struct.unpack("<ff", d)[0] for _, d in sent]
    assert positions == [float(k) for k in range(30) if not 10 <= k < 15]


def test_latency_delays_by_whole_periods_in_lockstep_and_jitter_reorders() -> None:
    inj, sent, _ = _injector(FaultSpec("latency", delay=0.002))
    _periods(inj, 10)
    # Frame k goes out at the advance of period k + 2.
    assert [struct.unpack("<ff", d)[0] for _, d in sent] == [float(k) for k in range(8)]
    inj, sent, _ = _injector(FaultSpec("latency", delay=0.0, jitter=0.005, seed=1))
    _periods(inj, 400)
    positions = [struct.unpack("<ff", d)[0] for _, d in sent]
    assert sorted(positions) != positions  # some overtook others
    assert sorted(positions) == [float(k) for k in range(len(positions))]  # none lost


def test_reorder_sends_the_held_frame_after_the_next_and_duplicate_twice() -> None:
    inj, sent, _ = _injector(FaultSpec("reorder", rate=1.0, start=0.002, duration=0.001))
    _periods(inj, 5)
    assert [struct.unpack("<ff", d)[0] for _, d in sent] == [0.0, 1.0, 3.0, 2.0, 4.0]
    inj, sent, _ = _injector(FaultSpec("duplicate", rate=1.0, node=1))
    _periods(inj, 3, node_ids=(0, 1))
    assert [i for i, _ in sent] == [ENC0, ENC1, ENC1] * 3


@pytest.mark.parametrize(
    ("mode", "check"),
    [
        ("dlc", lambda d: len(d) == 6),
        ("nan", lambda d: math.isnan(struct.unpack("<ff", d)[0])),
        ("inf", lambda d: math.isinf(struct.unpack("<ff", d)[1])),
        ("range", lambda d: struct.unpack("<ff", d)[1] == 1e9),
    ],
)
def test_corrupt_modes(mode: str, check: Any) -> None:
    inj, sent, _ = _injector(FaultSpec("corrupt", mode=mode))
    inj.to_robot(ENC0, _enc(1.0))
    inj.to_robot(arbitration_id(0, Cmd.HEARTBEAT), bytes(8))  # only encoder estimates are corrupted
    assert check(sent[0][1]) and sent[1][1] == bytes(8)


def test_state_faults_switch_on_and_back_off_at_their_window() -> None:
    inj, _, emu = _injector(
        FaultSpec("silent", node=1, start=0.002, duration=0.003),
        FaultSpec("payload", start=0.001, factor=1.5),
        FaultSpec("saturation", start=0.001, limit=20.0, node=0),
    )

    def silent() -> list[bool]:
        return [a.silent for a in emu.axes]

    inj.advance_to(0.0)
    assert silent() == [False, False] and emu.plant.theta == (38.0, 20.0, 10.8)
    inj.advance_to(0.002)
    assert silent() == [False, True]
    assert emu.plant.theta == pytest.approx((57.0, 30.0, 16.2))
    assert (emu.axes[0].cfg.torque_limit, emu.axes[1].cfg.torque_limit) == (20.0, 200.0)
    inj.advance_to(0.006)
    assert silent() == [False, False]
    assert [what for _, what in inj.events][-1] == "ended: silent(start=0.002, duration=0.003, node=1)"


def _drag_torque(plant: Any, v0: float, h: float = 1e-5) -> float:
    """The friction's total drag, as the torque per wheel [N m] that would cause the deceleration: the plant
    reset to a straight run at ``v0`` [m/s], one step of ``h`` [s] with no torque; m_eff a r / 2 with m_eff from
    the plant's effective mass (rigid body plus the wheels' spin inertia, both wheels)."""
    from hil.plant_real import effective_theta

    plant.reset(0.0, 0.0, 0.0, v0, 0.0)
    plant.step(0.0, 0.0, h)
    m_eff = effective_theta(plant.theta, plant.r, plant.b, plant.realism)[0]
    return float(m_eff * (v0 - plant.v) / h * plant.r / 2.0)


def test_floor_change_multiplies_the_plants_friction_from_its_start() -> None:
    # "Friction doubles at t = 30 s" on the geared profile's realistic plant (axle Coulomb and viscous, the
    # wheels' and caster's rolling resistance, scrub): the drag torque of a straight coast doubles at 30 s,
    # whatever the speed, and is back to the plant's own when the window ends.
    from hil.plant_real import PlantRealism, RealPlant
    from hil.profiles import get_profile

    inj, _, emu = _injector(FaultSpec("floor", start=30.0, duration=10.0, factor=2.0))
    plant = RealPlant((30.0, 1.05, 1.5), 0.08, 0.22, 0.15, PlantRealism(**get_profile("geared").plant))
    emu.plant = plant  # type: ignore[assignment]
    built = plant.realism
    before = {v: _drag_torque(plant, v) for v in (0.2, 0.6)}
    assert before[0.2] > 0.1  # the profile has friction to double (about 0.7 N m per wheel at 0.2 m/s)
    inj.advance_to(29.999)
    assert plant.friction_factor == 1.0
    assert _drag_torque(plant, 0.2) == pytest.approx(before[0.2], rel=1e-12)
    inj.advance_to(30.0)
    assert plant.friction_factor == 2.0
    for v, tau in before.items():
        assert _drag_torque(plant, v) == pytest.approx(2.0 * tau, rel=2e-3)
    assert plant.realism.coulomb_torque == 2.0 * built.coulomb_torque
    assert plant.realism.scrub_torque == 2.0 * built.scrub_torque
    assert plant.realism.mu == built.mu and plant.theta == (30.0, 1.05, 1.5)  # traction and the body unchanged
    assert [what for _, what in inj.events] == ["injected: floor(start=30, duration=10, factor=2)"]
    inj.advance_to(40.0)
    assert plant.realism == built
    assert _drag_torque(plant, 0.6) == pytest.approx(before[0.6], rel=1e-12)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("floor:factor=20", r"factor: must be in \[0\.1, 10\] \(times the plant's friction\), got 20\.0"),
        ("floor:factor=0", r"factor: must be > 0"),
        ("floor:limit=1", r"limit: not a parameter of 'floor' \(its keys: start, duration, seed, factor\)"),
    ],
)
def test_bad_floor_change_names_the_key(text: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        parse_fault(text)


def test_floor_change_in_a_scenario_file_names_the_file_and_key() -> None:
    data = scenario_dict("paper-multi")
    data["faults"] = [{"kind": "floor", "start": 30.0, "factor": 2.0}]
    assert scenario_from_dict(data, "floor.toml").faults == (FaultSpec("floor", start=30.0, factor=2.0),)
    data["faults"] = [{"kind": "floor", "factor": 11.0}]
    with pytest.raises(ConfigError, match=r"floor\.toml: \[faults\[0\]\] factor: must be in \[0\.1, 10\]"):
        scenario_from_dict(data, "floor.toml")


def test_plant_friction_factor_is_validated() -> None:
    from hil.plant_real import PlantRealism, RealPlant

    plant = RealPlant((30.0, 1.05, 1.5), 0.08, 0.22, 0.15, PlantRealism(coulomb_torque=0.5))
    for bad in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="friction factor must be finite and > 0"):
            plant.set_friction_factor(bad)
    assert plant.realism.coulomb_torque == 0.5


def test_emulator_death_ends_all_traffic_and_the_torque_record() -> None:
    inj, sent, emu = _injector(FaultSpec("emulator_death", start=0.003))
    _periods(inj, 6)
    assert len(sent) == 3 and inj.dead
    inj.on_frame(arbitration_id(0, Cmd.SET_INPUT_TORQUE), bytes(4))
    assert emu.received == []
    assert math.isnan(inj.zero_torque_time(0.0))  # nobody to apply anything


def test_zero_torque_time_is_from_when_the_drives_stay_at_zero() -> None:
    inj, _, emu = _injector(FaultSpec("node_error", start=0.004, node=0))
    for k in range(10):
        if k == 7:
            emu.axes[1].torque = 0.0
        inj.advance_to(k * 0.001)
    assert emu.axes[0].errors == int(ODriveError06.MOTOR_OVER_TEMP)
    # The torque set before the advance to 0.007 counts from 0.007 (conservative: the plant applies it from 0.006).
    assert inj.zero_torque_time(0.0) == pytest.approx(0.007)
    assert inj.zero_torque_time(0.008) == pytest.approx(0.008)


def test_faulty_bus_fails_sends_with_the_kernels_text_and_receives_nothing() -> None:
    import can

    a = can.Bus(interface="virtual", channel="faulty-bus-test")
    b = can.Bus(interface="virtual", channel="faulty-bus-test")
    bus = FaultyBus(a)
    try:
        b.send(can.Message(arbitration_id=1, data=b"x", is_extended_id=False))
        bus.down = True
        assert bus.recv(0.01) is None
        with pytest.raises(can.CanOperationError, match="Network is down"):
            bus.send(can.Message(arbitration_id=2, data=b"y", is_extended_id=False))
        bus.down = False
        assert bus.recv(0.5) is not None  # the frame queued while down was not lost by the wrapper
    finally:
        a.shutdown()
        b.shutdown()


# --- the controller's reactions ---------------------------------------------------------------------------


def test_implausible_encoder_estimates_are_counted_and_ignored() -> None:
    right = WheelConfig(node_id=0, direction=1, torque_limit=10.0, speed_limit=50.0)
    drive = DriveIO(LoopbackIO(), right, WheelConfig(node_id=1, direction=-1, torque_limit=10.0))
    good = bytearray(ENCODER_ESTIMATES.pack(2.0, 49.0))
    drive.age_tick()  # a tick, as the loop does before it reads the frames
    assert drive.on_frame(0, Cmd.GET_ENCODER_ESTIMATES, good, 8) == FRAME_USED
    for pos, vel in ((2.0, 51.0), (2.0, -1e9), (1e7, 0.0)):
        frame = bytearray(ENCODER_ESTIMATES.pack(pos, vel))
        assert drive.on_frame(0, Cmd.GET_ENCODER_ESTIMATES, frame, 8) == FRAME_OUT_OF_RANGE
    assert drive.out_of_range == 3
    assert drive.right.speed == pytest.approx(49.0 * 2 * math.pi)  # the last plausible value stays
    assert drive.on_frame(0, Cmd.GET_ENCODER_ESTIMATES, good, 8) == FRAME_USED
    assert drive.extra_feedback == 1  # a second estimate without a tick in between


def test_speed_limit_is_a_validated_config_key() -> None:
    data = scenario_dict("paper-multi")
    data["wheels"] = {"right": {"node_id": 0, "direction": 1, "torque_limit": 10.0, "speed_limit": -1.0}}
    with pytest.raises(ConfigError, match=r"\[wheels\.right\] speed_limit: must be in \(0, 500\] motor turns/s"):
        scenario_from_dict(data, "bad-wheels.toml")


def test_the_first_cause_of_a_stop_is_latched() -> None:
    res = run_lockstep(load_scenario("paper-single"), duration=2.0, faults=[parse_fault("silent:node=0,start=1")])
    assert res.result == "safe stop: stale_feedback"
    sim = res.sim
    assert int(sim.col("status")[-1]) == Status.STALE_FEEDBACK
    # Zero torque from the stopping tick on, in the record of that tick.
    assert (float(sim.col("tau_right")[-1]), float(sim.col("tau_left")[-1])) == (0.0, 0.0)
    assert res.counters["missed_feedback"] == 5  # periods 1 to 5 without node 0's estimate, then stale
    assert np.all(sim.col("status")[:-1] == Status.OK)


def test_a_later_stop_keeps_the_first_cause() -> None:
    from wmr_rt.config.trajectory import make_trajectory
    from wmr_rt.law.controller import Controller
    from wmr_rt.loop.control_loop import ControlLoop

    sc = load_scenario("paper-single")
    drive = DriveIO(LoopbackIO(), sc.wheels.right, sc.wheels.left)
    ctrl = Controller(sc.robot, sc.controller, make_trajectory(sc.trajectory))
    loop = ControlLoop(ctrl, drive, stale_ticks=5)
    loop.activate(sc.initial.x, sc.initial.y, sc.initial.heading)
    for k in range(7):  # no feedback at all: stale after 5 periods
        code = loop.tick(k * 0.001)
    assert code == Status.STALE_FEEDBACK and loop.status == Status.STALE_FEEDBACK
    first = (loop.stop_time, loop.describe_stop())
    assert loop.stop(Status.SAFE_STOP) == Status.SAFE_STOP  # e.g. SIGTERM, or the overrun limit, afterwards
    loop._t = 1.0
    loop.stop(Status.OVERRUN_LIMIT)
    assert loop.status == ctrl.status == Status.STALE_FEEDBACK
    assert (loop.stop_time, loop.describe_stop()) == first
    assert loop.tick(0.01) == Status.STALE_FEEDBACK  # and it does not restart by itself


# --- the reduced campaign (CI) ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def campaign(tmp_path_factory: pytest.TempPathFactory) -> list[Any]:
    out = Path(tmp_path_factory.mktemp("faults"))
    return run_campaign(("lockstep",), quick=True, out_dir=out)


def test_no_detector_fires_in_the_lockstep_baseline(campaign: list[Any]) -> None:
    """The detectors cannot fire without a fault: in the fault-free run, after every injection time used."""
    from hil.campaign.faults import DETECTORS

    baseline = next(r for c, r in campaign if c.fault is None)
    assert baseline.monitor is not None and set(baseline.monitor.detectors) == set(DETECTORS)
    starts = {c.fault.start for c in cases(quick=True) if c.fault is not None}
    for detect in DETECTORS:
        for start in starts:
            assert math.isnan(baseline.monitor.first_fired(detect, start)), (detect, start)
    assert not any(r.false_alarm for _, r in campaign)


def test_campaign_covers_every_fault_kind() -> None:
    from hil.faults import KINDS

    kinds = {c.fault.kind for c in cases(quick=True) if c.fault is not None}
    # "floor" scales the realistic plant's friction: the fault campaign's ideal plant has none (a no-op there); the
    # hardware profiles' comparison campaigns run it (hil/campaigns/*-comparison.toml, scenario floor-change).
    assert kinds == set(KINDS) - {"floor"}
    assert any(c.process_kill for c in cases(quick=True))


def test_reduced_campaign_in_lockstep_meets_every_goal(campaign: list[Any]) -> None:
    table = format_table(campaign)
    failed = [f"{c.name}: {r}" for c, r in campaign if not r.goals_met(c)]
    assert not failed, table
    said = legend(campaign, True, 25.0, Path("out/faults")).splitlines()  # the command line's text after the table
    assert said[0].endswith("baseline too): none") and said[-1] == "goals met in every run"
    assert said[2].startswith(f"{len(campaign)} runs in 25 s; logs in out/faults/; stale after 5 periods")
    for case, row in campaign:
        assert not row.crashed and row.log_ok, (case.name, row.log_note)
        if case.detect:
            assert row.detected, case.name
        if "stale" in row.stop_reason and row.zero_note != "sent":  # "sent": the drives died with the emulator
            assert row.zero_periods <= PERIODS_GOAL, (case.name, row.zero_periods)


def test_campaign_stops_and_counters_are_the_expected_ones(campaign: list[Any]) -> None:
    rows = {c.name: r for c, r in campaign}
    assert rows["baseline"].final.startswith("completed")
    assert rows["node 1 silent"].stop_reason.startswith("stale_feedback: node 1 (left wheel)")
    assert rows["node 0 error"].stop_reason.startswith("node_error: node 0 (right wheel): error reported")
    assert "Network is down" in rows["bus-off"].stop_reason
    assert rows["bus-off"].zero_note == "drive watchdog"  # nothing can be sent: the drives' watchdog stops them
    assert rows["emulator dies"].zero_note == "sent"
    assert rows["wrong DLC 5 %"].counters["bad_dlc"] > 0
    assert rows["NaN 5 %"].counters["nonfinite"] > 0
    assert rows["out of range 5 %"].counters["out_of_range"] > 0
    assert rows["drive clamps 0.05 N m"].counters["drive_clamped"] > 0
    # Detection within a handful of periods where the controller sees it directly.
    for name in ("loss burst 500 ms", "node 1 silent", "NaN every frame"):
        assert rows[name].t_detect == pytest.approx(0.005, abs=1e-6)  # stale after 5 periods


REALTIME_SUBSET = ("node 1 silent", "node 0 error", "bus-off", "emulator dies", "emulator killed")


def test_reduced_campaign_in_real_time(tmp_path: Path) -> None:
    """Five faults in real time, with limits from this machine's stalls (tests/rt_limits.py). Functions only:
    detection, its reason, the log, a controlled end. How many periods the zero torque took is a timing figure in
    real time (two threads' clocks, the machine's stalls): the campaign prints it. A run that a stall stopped before
    its injection detected nothing; it passes only if a stall the run measured explains that stop."""
    from hil.campaign.faults import RealtimeLimits, run_case
    from tests.rt_limits import judge, limits

    lim = limits("tracking")
    h = 0.001
    rt = RealtimeLimits(
        stale_periods=lim.periods(h), watchdog=lim.watchdog, overruns=lim.periods(h), waits=lim.heartbeat
    )
    sc = load_scenario("paper-multi")
    chosen = [c for c in cases(quick=True) if c.name in REALTIME_SUBSET]
    rows = [(c, run_case(c, "realtime", tmp_path, sc, start_default=2.0, rt=rt)) for c in chosen]
    table = format_table(rows) + "\n" + lim.describe()
    assert len(rows) == len(REALTIME_SUBSET)
    for _case, row in rows:
        assert not row.crashed and row.log_ok, table
        assert row.stop_reason, table
        assert row.zero_note != "never", table
        if not row.detected and row.final.startswith("stopped before the injection"):
            judge(
                lim,
                code=row.status,
                reason=row.stop_reason,
                period=h,
                loop_gap=row.loop_gap,
                peer_gap=row.emulator_gap,
                step_median=row.step_median,
            )
            continue
        assert row.detected, table
