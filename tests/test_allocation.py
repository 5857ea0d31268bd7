"""The control step allocates nothing: counted at the allocator (LD_PRELOAD counter, PYTHONMALLOC=malloc).

Allocation counts are deterministic, so this is not a timing test. The counter is built from
tools/alloc_counter/alloc_counter.c with the machine's C compiler.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from tools.alloc_probe import build_counter, run_probe

STEPS = 2000


@pytest.fixture(scope="module")
def probe(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    lib = build_counter(Path(tmp_path_factory.mktemp("alloc")))
    return run_probe(STEPS, lib=lib)


def test_the_counter_sees_allocations(probe: dict[str, Any]) -> None:
    # A loop that builds one list per step must show at least one allocation per step.
    assert probe["control_list_per_step"] >= STEPS


@pytest.mark.parametrize("models", [1, 10])
def test_controller_step_allocates_nothing(probe: dict[str, Any], models: int) -> None:
    assert probe[f"step_N{models}"] == 0


@pytest.mark.parametrize("models", [1, 10])
def test_tick_over_frames_allocates_nothing(probe: dict[str, Any], models: int) -> None:
    # Feedback decode, odometry, kinematic law, bank update and switching, torque map, command encode.
    assert probe[f"tick_N{models}"] == 0


@pytest.mark.parametrize("models", [1, 10])
def test_tick_with_flight_recorder_rings_allocates_nothing(probe: dict[str, Any], models: int) -> None:
    # Every step's telemetry row and the frames copied into the recorder's preallocated rings.
    assert probe[f"tick_telemetry_N{models}"] == 0


@pytest.mark.parametrize("models", [1, 10])
def test_scheduler_loop_allocates_nothing(probe: dict[str, Any], models: int) -> None:
    # The fixed-rate loop with its per-tick accounting, running the tick in simulated time.
    assert probe[f"scheduler_N{models}"] == 0


@pytest.mark.parametrize("models", [1, 10])
@pytest.mark.parametrize("what", ["step", "tick", "tick_telemetry"])
def test_friction_law_allocates_nothing(probe: dict[str, Any], what: str, models: int) -> None:
    # [controller.dynamic] friction = true (D83): theta of 7, the friction basis's tanh at the reference and measured
    # speeds, its filter, the 7-entry update and (the step, on geared-adaptive / geared-multi) the projection box.
    assert probe[f"{what}_friction_N{models}"] == 0


@pytest.mark.parametrize("models", [1, 10])
def test_friction_step_without_a_box_allocates_nothing(probe: dict[str, Any], models: int) -> None:
    # The paper's scenarios with the friction terms (no projection box): FrictionModelBank.step's one pass over the
    # models without the clip, its switching choice at the instants of the sequence included.
    assert probe[f"step_friction_nobox_N{models}"] == 0


@pytest.mark.parametrize("key", ["tick_aligned_N10", "scheduler_aligned_tick_N10"])
def test_aligned_odometry_tick_allocates_nothing(probe: dict[str, Any], key: str) -> None:
    # [controller.odometry] align = true (D91): each wheel's angle extrapolated by its speed times its age to the
    # later receive time (the rig's poll stamps) or, under the scheduler, to the tick's start, bounded.
    assert probe[key] == 0


def test_tick_with_faulty_input_allocates_nothing(probe: dict[str, Any]) -> None:
    # Missed, doubled, NaN, out-of-range and wrong-DLC estimates and a clamping drive's Get_Torques: the fault
    # paths count and ignore without allocating (the probe checks each path's counter moved).
    assert probe["tick_faulty_input_N10"] == 0


@pytest.mark.parametrize("key", ["tick_velocity", "tick_velocity_telemetry"])
def test_velocity_mode_tick_allocates_nothing(probe: dict[str, Any], key: str) -> None:
    # [controller] kind = "velocity" (paper-velocity): the wheel speed setpoints encoded as Set_Input_Vel, the drives'
    # Get_Torques decoded into the step's torques, and (telemetry) every step's row with the setpoints.
    assert probe[key] == 0


@pytest.mark.parametrize("key", ["tick_hybrid", "tick_hybrid_telemetry", "tick_hybrid_no_reports"])
def test_hybrid_tick_allocates_nothing(probe: dict[str, Any], key: str) -> None:
    # [controller] kind = "hybrid" (paper-hybrid, ten models): the setpoints with the bank's feed-forward encoded as
    # Set_Input_Vel, the drives' Get_Torques into the identification filter, or without reports (0.5) the drive
    # I/O's estimate of their torques (its clamp included); (telemetry) every step's row.
    assert probe[key] == 0


def test_ascii_family_tick_allocates_nothing(probe: dict[str, Any]) -> None:
    # The ODrive ASCII family over a pty (hil.ascii_rig): the replies read and parsed digit by digit, the 10-model
    # step, the fixed-width command lines formatted with their checksums and written (the board's own work between
    # ticks is outside the counted span).
    assert probe["tick_ascii_N10"] == 0


def test_ascii_family_hybrid_tick_allocates_nothing(probe: dict[str, Any]) -> None:
    # kind = "hybrid" on the ASCII family (paper-hybrid): both numbers of each v line (speed and the bank's
    # feed-forward) formatted with the checksum of both, and the drives' torques estimated from their PI (the board
    # reports none); the probe checks the feed-forward and the estimate were non-zero.
    assert probe["tick_ascii_hybrid"] == 0


def test_ascii_family_tick_with_the_flight_log_allocates_nothing(probe: dict[str, Any]) -> None:
    # The ASCII tick with the flight log on: the step's telemetry row and every serial line, the writes of commands
    # and requests and each reply line, copied by the link's tap into the serial ring (one pack_into a record; the
    # probe checks the ring took them).
    assert probe["tick_ascii_N10_telemetry"] == 0


def test_raw_socket_path_allocates_nothing(probe: dict[str, Any]) -> None:
    # RawCanIO send of a preallocated can_frame and recv_into preallocated slots (a datagram socket pair here).
    assert probe["raw_socket_per_frame"] == 0


@pytest.mark.parametrize("models", [1, 10])
def test_feedback_started_ticks_allocate_nothing(probe: dict[str, Any], models: int) -> None:
    # [loop] tick_on = "feedback" (D85): the scheduler's wait for both wheels' estimates, its grid following them.
    assert probe[f"scheduler_feedback_N{models}"] == 0


def test_raw_socket_feedback_wait_allocates_nothing(probe: dict[str, Any]) -> None:
    # RawCanIO.wait: a timed-out acquire of the receiver's lock, and one released by the receiver's publish.
    assert probe["raw_socket_wait_per_frame"] == 0


def test_python_can_virtual_bus_cost_is_reported(probe: dict[str, Any]) -> None:
    # python-can allocates per frame (deep copy on the virtual bus, a new Message per recv): reported, not hidden.
    pc = probe["python_can_virtual_per_frame"]
    assert pc["send"] > 0 and pc["recv"] > 0


@pytest.mark.parametrize("key", ["step_file_trajectory", "tick_file_trajectory", "eval_file_trajectory"])
def test_waypoint_file_trajectory_allocates_nothing(probe: dict[str, Any], key: str) -> None:
    # [trajectory] kind = "file" (the rounded-rectangle scenario): the segment cursor crosses knots, past segment 256,
    # with preallocated successors; Horner on the coefficients' Python floats.
    assert probe[key] == 0


@pytest.mark.parametrize("key", ["eval_live_reference_velocity", "eval_live_reference_pose"])
def test_the_live_reference_allocates_nothing_in_the_step(probe: dict[str, Any], key: str) -> None:
    # [trajectory] kind = "live": packets taken from the seqlock, followed, gone stale, the controlled stop, resumed.
    assert probe[key] == 0


@pytest.mark.parametrize("key", ["tick_cia402_N10", "tick_cia402_single_N10", "tick_cia402_hybrid"])
def test_cia402_family_tick_allocates_nothing(probe: dict[str, Any], key: str) -> None:
    # The CiA 402 family over the in-process pair (hil.cia402_rig): the TPDOs decoded byte by byte with float
    # arithmetic, the 10-model step, the RPDOs packed the same way, the SYNC and the master's heartbeat sent; one
    # dual-axis node, two single-axis nodes, and CSV with the torque offset (paper-hybrid; the probe checks the
    # feed-forward and the torque actual were non-zero). The emulated nodes run between ticks, outside the span.
    assert probe[key] == 0
