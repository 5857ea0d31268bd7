"""Hardware profiles (hil/profiles.py): every number sourced and documented, the scenarios and robot configs that
match them, ``ideal`` as before, and closed-loop runs on the hoverboard and geared drives."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path
from types import MappingProxyType

import numpy as np
import pytest

from hil import profiles
from hil.emulator import DriveEmulator
from hil.hil_run import run_lockstep
from hil.scenario import load_scenario, load_scenario_data, scenario_from_dict, with_profile
from wmr_rt.config.loader import ConfigError, read_toml
from wmr_rt.config.robot import load_robot_config
from wmr_rt.drive.odrive_can import Version

ROOT = Path(__file__).resolve().parent.parent
DOC = ROOT / "docs" / "hardware-profiles.md"
REAL = ("hoverboard", "geared")


def test_every_number_has_a_source_and_the_doc_lists_them() -> None:
    for prof in profiles.PROFILES.values():
        params = profiles.parameters(prof)
        missing = [k for k in params if not prof.sources.get(k)]
        assert not missing, (prof.name, missing)
        assert not set(prof.sources) - set(params), (prof.name, set(prof.sources) - set(params))
    assert profiles.markdown_table() in DOC.read_text(), "docs/hardware-profiles.md: run python -m hil.profiles"


def test_ideal_is_todays_emulator() -> None:
    sc = load_scenario("paper-multi")
    assert sc.profile == "ideal" and profiles.get_profile("ideal").ideal
    emu = DriveEmulator(sc, lambda i, d: None)
    assert not emu.realistic and emu.axes[0].motor is None and emu.cycles == 8


def test_profile_key_and_option_are_validated() -> None:
    data = load_scenario_data("paper-multi")
    with pytest.raises(ConfigError, match=r"no such hardware profile 'moon'.*ideal, hoverboard, geared"):
        scenario_from_dict({**data, "profile": "moon"}, "x.toml")
    with pytest.raises(ConfigError, match="profile: expected"):
        scenario_from_dict({**data, "profile": 3}, "x.toml")
    with pytest.raises(ConfigError, match=r"--profile: no such hardware profile"):
        with_profile(load_scenario("paper-multi"), "moon")
    with pytest.raises(ConfigError, match=r"own \[emulator\] encoder model"):
        with_profile(load_scenario("paper-multi-encoder"), "hoverboard")
    assert with_profile(load_scenario("paper-multi"), "geared").profile == "geared"


@pytest.mark.parametrize("name", REAL)
def test_profile_scenario_runs_its_robot_config(name: str) -> None:
    """The profile's scenario takes the controller, bank, wheels, path and start from the robot config the owner
    would run (one file for both), and only the truth ([plant]) and the profile from the scenario."""
    prof = profiles.get_profile(name)
    sc = load_scenario(prof.scenario)
    cfg = load_robot_config(ROOT / prof.robot_config)
    assert sc.profile == name
    assert (sc.robot, sc.controller, sc.wheels, sc.trajectory, sc.initial) == (
        cfg.robot,
        cfg.controller,
        cfg.wheels,
        cfg.trajectory,
        cfg.initial,
    )
    assert cfg.drive.protocol == prof.firmware.value
    # The bank is the owner's (nominal), not the truth: no model is the true theta.
    assert all(tuple(m) != sc.theta_true for m in cfg.controller.bank.models)
    # The wheels' torque limit is what the drive can make with its configured constant at its current limit.
    assert prof.motor is not None
    assert sc.wheels.right.torque_limit <= prof.motor.current_lim * prof.motor.torque_constant + 1e-9
    bank_input = read_toml(ROOT / "configs" / f"bank-{name}.toml")
    assert bank_input["robot"] == read_toml(ROOT / prof.robot_config)["robot"]


@pytest.mark.parametrize("name", REAL)
def test_lockstep_on_the_profile_tracks_within_what_the_motors_can(name: str) -> None:
    prof = profiles.get_profile(name)
    sc = load_scenario(prof.scenario)
    torques: list[float] = []

    def watch(t: float, emu: DriveEmulator, loop: object) -> None:
        torques.append(max(abs(a.rotor_torque) for a in emu.axes))

    res = run_lockstep(sc, duration=8.0, version=prof.firmware, on_tick=watch)
    assert res.result == "completed", (res.result, res.stop_reason)
    assert res.status == 0
    assert prof.motor is not None
    # The rotor never makes more than the current limit through the true constant, plus cogging.
    assert max(torques) <= prof.motor.current_lim * prof.motor.torque_constant_true + prof.motor.cogging_torque + 1e-9
    data = res.sim.data
    from hil.simulator import COL

    err = [math.hypot(r[COL["x"]] - r[COL["x_d"]], r[COL["y"]] - r[COL["y_d"]]) for r in data[-2000:]]
    # It tracks: from 0.56 m at the start to within 5 cm over the last 2 s (the figure-eight at 0.67 m/s).
    assert max(err) < 0.05, max(err)


def test_emulation_rate_against_the_firmwares_rate(monkeypatch: pytest.MonkeyPatch) -> None:
    """Decision D76: the hoverboard's drives emulated at 2 kHz track as at the firmware's own 8 kHz."""
    full = replace(profiles.HOVERBOARD, name="hoverboard-8k", emulation_rate=0.0)
    monkeypatch.setattr(profiles, "PROFILES", MappingProxyType({**profiles.PROFILES, full.name: full}))
    sc = load_scenario("hoverboard")
    fast = run_lockstep(sc, duration=6.0, version=Version.V0_5)
    exact = run_lockstep(replace(sc, profile="hoverboard-8k"), duration=6.0, version=Version.V0_5)
    from hil.simulator import COL

    def final_error(res: object) -> float:
        d = res.sim.data  # type: ignore[attr-defined]
        return float(math.hypot(d[-1, COL["x"]] - d[-1, COL["x_d"]], d[-1, COL["y"]] - d[-1, COL["y_d"]]))

    assert fast.result == exact.result == "completed"
    assert abs(final_error(fast) - final_error(exact)) < 0.01


def test_offline_sim_on_a_profile_runs_the_drives_physics() -> None:
    """``wmr-rt sim --profile``: the offline loop through the profile's motors and encoders (no bus). The paper's
    38 kg robot on the hub motors cannot follow its own initial transient: the motors' 5.7 N m bind, and it says so
    in its tracking; on the ideal drives it tracks."""
    from hil.simulator import COL, simulate

    sc = load_scenario("paper-multi")
    hub = simulate(with_profile(sc, "hoverboard"), duration=5.0)
    ideal = simulate(sc, duration=5.0)
    tau = hub.col("tau_right")
    assert abs(tau).max() > 20.0  # the law asks for the paper's tens of N m ...
    assert ideal.col("tau_right").max() > 20.0
    err = np.hypot(hub.col("x") - hub.col("x_d"), hub.col("y") - hub.col("y_d"))
    err_ideal = np.hypot(ideal.col("x") - ideal.col("x_d"), ideal.col("y") - ideal.col("y_d"))
    assert err[-1] > 5.0 * err_ideal[-1]  # ... which the hub motors cannot give
    own = simulate(load_scenario("hoverboard"), duration=8.0)  # its own robot tracks
    assert float(np.hypot(*(own.data[-1, [COL["x"], COL["y"]]] - own.data[-1, [COL["x_d"], COL["y_d"]]]))) < 0.05


@pytest.mark.parametrize("argv", [["--profile", "geared"], ["--scenario", "hoverboard"]])
def test_emulator_process_takes_a_profile(argv: list[str]) -> None:
    import subprocess
    import sys

    ok = subprocess.run(
        [sys.executable, "-m", "hil.emulator_main", "--slcan-pty", "--check", *argv],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert ok.returncode == 0, ok.stderr
    bad = subprocess.run(
        [sys.executable, "-m", "hil.emulator_main", "--slcan-pty", "--check", "--profile", "moon"],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert bad.returncode == 2 and "invalid choice: 'moon'" in bad.stderr
    from hil.emulator_main import prepare

    prep = prepare(["--slcan-pty", *argv])
    assert prep.scenario.profile in REAL
    assert prep.version is profiles.get_profile(prep.scenario.profile).firmware
