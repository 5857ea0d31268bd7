"""Config validation: every error names the file, the table and the key."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import pytest

from hil.scenario import list_scenarios, load_scenario, scenario_from_dict
from tests.conftest import scenario_dict
from wmr_rt.config.controller import load_controller_config
from wmr_rt.config.loader import ConfigError, read_toml


def _error(edit: Any) -> str:
    data = scenario_dict("paper-multi")
    edit(data)
    with pytest.raises(ConfigError) as info:
        scenario_from_dict(data, "bad.toml")
    return str(info.value)


def _set(path: str, value: Any) -> Any:
    def edit(d: dict[str, Any]) -> None:
        *tables, key = path.split(".")
        for t in tables:
            d = d[t]
        d[key] = value

    return edit


def _del(path: str) -> Any:
    def edit(d: dict[str, Any]) -> None:
        *tables, key = path.split(".")
        for t in tables:
            d = d[t]
        del d[key]

    return edit


@pytest.mark.parametrize(
    ("edit", "expected"),
    [
        (_set("controller.dynamic.Kv", [1.0, 1.0]), "bad.toml: [controller.dynamic] unknown key 'Kv'"),
        (
            _set("controller.dynamic.K_v", [10.0, -1.0]),
            "bad.toml: [controller.dynamic] K_v: must be in (0, 10000], got -1.0",
        ),
        (_set("controller.dynamic.K_v", [10.0]), "bad.toml: [controller.dynamic] K_v: expected 2 entries, got 1"),
        (_set("controller.dynamic.alpha", "fast"), "bad.toml: [controller.dynamic] alpha: expected a number"),
        (_set("controller.dynamic.alpha", True), "bad.toml: [controller.dynamic] alpha: expected a number"),
        (
            _set("controller.kinematic.k_x", 0.0),
            "bad.toml: [controller.kinematic] k_x: must be in (0, 1000] 1/s, got 0.0",
        ),
        (
            _set("controller.period", -0.001),
            "bad.toml: [controller] period: must be in [0.0001, 0.1] s (10 kHz to 10 Hz), got -0.001",
        ),
        (_set("controller.period", 0.003), "bad.toml: [controller] switching.T_min: must be a whole multiple"),
        (_set("robot.r", 0.0), "bad.toml: [robot] r: must be in [0.01, 2] m, got 0.0"),
        (_set("robot.b", -0.75), "bad.toml: [robot] b: must be in [0.01, 5] m"),
        (_set("plant.m_c", -36.0), "bad.toml: [plant] m_c: must be in [0.01, 10000] kg, got -36.0"),
        (_set("plant.I_c", 0), "bad.toml: [plant] I_c: must be in [0.0001, 10000] kg m^2, got 0.0"),
        (
            _set("controller.switching.forgetting", -1.0),
            "bad.toml: [controller.switching] forgetting: must be in [0, 1000] 1/s",
        ),
        (_set("controller.switching.G1", [[1.0, 2.0], [2.0, 1.0]]), "G1: must be positive semi-definite"),
        (_set("controller.switching.G2", [[1.0, 0.5], [0.0, 1.0]]), "G2: must be symmetric"),
        (_set("controller.bank.models", [[1.0, 2.0]]), "bad.toml: [controller.bank] models[0]: expected 3 entries"),
        (_set("controller.bank.models", []), "bad.toml: [controller.bank] models: needs at least one model"),
        (_set("controller.bank.initial_active", 11), "initial_active: must be between 1 and 10, got 11"),
        (_set("controller.bank.initial_active", 1.5), "initial_active: expected an integer"),
        (_set("controller.projection.enabled", True), "theta_min: projection is enabled"),
        (_del("controller.period"), "bad.toml: [controller] missing key 'period'"),
        (_del("controller.kinematic"), "bad.toml: [controller] missing key 'kinematic'"),
        (_del("plant"), "bad.toml: missing table [plant]"),
        (_set("extra", 1), "bad.toml: unknown key 'extra'"),
        (_set("trajectory.kind", "spiral"), "bad.toml: [trajectory] kind: expected one of figure_eight"),
        (_set("trajectory.R", -7.5), "bad.toml: [trajectory] R: must be in (0, 10000] m"),
        (_set("initial.phi", 0.1), "bad.toml: [initial] give exactly one of 'phi'"),
        (_set("sim.duration", 0.0), "bad.toml: [sim] duration: must be in (0, 100000] s"),
        (_set("sim.plant_substeps", 0), "bad.toml: [sim] plant_substeps: must be in [1, 1000]"),
        (_set("controller.dynamic.Gamma", [2.0, float("nan"), 2.0]), "Gamma[1]: must be finite"),
        # Values that moved motors or switched off protections before the ranges (issue 13).
        (
            _set("controller.period", 10.0),
            "[controller] period: must be in [0.0001, 0.1] s (10 kHz to 10 Hz), got 10.0",
        ),
        (
            _set("controller.period", 1e-6),
            "[controller] period: must be in [0.0001, 0.1] s (10 kHz to 10 Hz), got 1e-06",
        ),
        (_set("controller.bank.models", [[-29.0, 11.0, 5.0]]), "models: model 1 entry 0 (m): must be in (0, 10000] kg"),
        (
            _set("controller.bank.models", [[29.0, -1.0, 5.0]]),
            "models: model 1 entry 1 (I): must be in (0, 10000] kg m^2",
        ),
        (_set("controller.kinematic.l_x", 1e30), "[controller.kinematic] l_x: must be in (0, 10] m/s, got 1e+30"),
        (_set("controller.dynamic.K_v", [10**400, 1.0]), "[controller.dynamic] K_v[0]: too large for a number"),
        (_set("trajectory.omega_r", 1.0), "[trajectory] R: the reference speed of Pa reaches 16.77 m/s, above 10 m/s"),
    ],
)
def test_config_errors_name_file_table_and_key(edit: Any, expected: str) -> None:
    assert expected in _error(edit)


def test_projection_box_must_hold_every_model() -> None:
    msg = _error(
        _set("controller.projection", {"enabled": True, "theta_min": [30.0, 1.0, 0.0], "theta_max": [60.0, 50.0, 30.0]})
    )
    assert "bank.models: model 1 (29.0, 11.0, 5.0) lies outside the projection box" in msg


def test_bad_files(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="no such file"):
        load_controller_config(tmp_path / "missing.toml")
    bad = tmp_path / "broken.toml"
    bad.write_text("[robot\nr = 1")
    with pytest.raises(ConfigError, match=r"broken.toml: invalid TOML"):
        load_controller_config(bad)
    with pytest.raises(ConfigError, match="no such scenario"):
        load_scenario("no-such-scenario")


def test_controller_config_file_alone(tmp_path: Path) -> None:
    # The robot's own config holds [robot] and [controller] only.
    src = scenario_dict("paper-multi")
    lines = ["[robot]", "r = 0.15", "b = 0.75", "a = 0.3", "[controller]", "period = 0.002"]
    lines += ["[controller.kinematic]", "k_x = 1.0", "k_y = 1.0", "l_x = 1.0", "l_y = 1.0"]
    lines += ["[controller.dynamic]", "K_v = [1.0, 1.0]", "lam = [1.0, 1.0]", "Gamma = [1.0, 1.0, 1.0]", "alpha = 1.0"]
    lines += [
        "[controller.switching]",
        "T_min = 0.01",
        "[controller.bank]",
        f"models = {src['controller']['bank']['models']}",
    ]
    p = tmp_path / "robot.toml"
    p.write_text("\n".join(lines))
    robot, cfg = load_controller_config(p)
    assert robot.r == 0.15 and cfg.period == 0.002 and cfg.switch_every == 5
    assert cfg.switching.G1 == ((1.0, 0.0), (0.0, 1.0)) and cfg.switching.forgetting == 1.0
    assert len(cfg.bank.models) == 10 and not cfg.projection.enabled


def test_every_shipped_scenario_loads() -> None:
    names = list_scenarios()
    assert {"paper-single", "paper-multi", "circle", "line"} <= set(names)
    for name in names:
        sc = load_scenario(name)
        assert sc.name == name


def test_paper_scenarios_are_section_4() -> None:
    single, multi = load_scenario("paper-single"), load_scenario("paper-multi")
    assert single.controller.bank.models == ((20.0, 7.0, 3.0),)
    assert len(multi.controller.bank.models) == 10
    assert multi.controller.bank.models[0] == (29.0, 11.0, 5.0)
    assert multi.controller.bank.models[9] == (56.0, 38.0, 23.0)
    for sc in (single, multi):
        assert sc.theta_true == pytest.approx((38.0, 19.995, 10.8))
        assert sc.controller.switching.T_min == 0.005
        assert sc.controller.dynamic.K_v == (10.0, 10.0) and sc.controller.dynamic.Gamma == (2.0, 2.0, 2.0)
        assert (sc.initial.x, sc.initial.y) == (2.0, 6.5)
        assert sc.initial.heading == pytest.approx(-3.141592653589793 / 6)


def test_shipped_robot_config_loads() -> None:
    from wmr_rt.config.robot import load_robot_config

    cfg = load_robot_config(Path(__file__).parent.parent / "configs" / "robot.toml")
    assert cfg.bus.interface == "socketcan" and cfg.bus.channel == "can0"
    assert (cfg.wheels.right.node_id, cfg.wheels.left.node_id) == (0, 1)
    assert cfg.wheels.left.direction == -1 and cfg.drive.protocol == "0.6"
    assert len(cfg.controller.bank.models) == 10


def test_drive_protocol_names_the_family_and_its_version(tmp_path: Path) -> None:
    """``[drive] protocol`` is the family (D88); a CAN Simple version there (the older files) is "cansimple" at that
    version; "cia402" needs its [drive.cia402] nodes (tests/test_cia402_drive.py: the rest); "ascii" needs a serial
    port, with axes 0 and 1."""
    from wmr_rt.config.robot import load_robot_config

    text = (Path(__file__).parent.parent / "configs" / "robot.toml").read_text()
    path = tmp_path / "r.toml"
    for written, family, version in (
        ('protocol = "0.6"', "cansimple", "0.6"),
        ('protocol = "0.5"', "cansimple", "0.5"),
        ('protocol = "cansimple"\nversion = "0.5"', "cansimple", "0.5"),
        ('protocol = "cansimple"', "cansimple", "0.6"),
    ):
        path.write_text(text.replace('protocol = "0.6"', written))
        d = load_robot_config(path).drive
        assert (d.family, d.can_version) == (family, version), written
    path.write_text(text.replace('protocol = "0.6"', 'protocol = "0.5"\nversion = "0.4"'))
    with pytest.raises(ConfigError, match=r'r.toml: \[drive\] version: must be "0.5" or "0.6", got \'0.4\''):
        load_robot_config(path)
    path.write_text(text.replace('protocol = "0.6"', 'protocol = "0.6"\nversion = "0.5"'))
    with pytest.raises(ConfigError, match=r"\[drive\] version: '0.5' contradicts protocol '0.6'"):
        load_robot_config(path)
    path.write_text(text.replace('protocol = "0.6"', 'protocol = "cia402"'))
    with pytest.raises(ConfigError, match=r'\[drive.cia402\] nodes: protocol "cia402" needs the drives. node ids'):
        load_robot_config(path)
    path.write_text(text.replace('protocol = "0.6"', 'protocol = "ascii"'))
    with pytest.raises(ConfigError, match=r"\[bus\] interface: 'socketcan' with \[drive\] protocol 'ascii': the"):
        load_robot_config(path)
    serial = text.replace('protocol = "0.6"', 'protocol = "ascii"').replace(
        'interface = "socketcan"', 'interface = "serial"'
    )
    serial = serial.replace('channel = "can0"', 'channel = "/dev/ttyACM0"\nbaud = 921600')
    path.write_text(serial)
    cfg = load_robot_config(path)
    assert (cfg.drive.family, cfg.bus.interface, cfg.bus.channel, cfg.bus.baud) == (
        "ascii",
        "serial",
        "/dev/ttyACM0",
        921_600,
    )
    path.write_text(serial.replace("baud = 921600", "baud = 921000"))
    with pytest.raises(ConfigError, match=r"\[bus\] baud: 921000 bit/s is not a standard serial rate; one of 9600,"):
        load_robot_config(path)
    path.write_text(serial.replace("node_id = 1", "node_id = 2"))
    with pytest.raises(ConfigError, match=r"\[wheels.left\] node_id: 2 is no axis of an ODrive board on the ASCII"):
        load_robot_config(path)
    path.write_text(text.replace('interface = "socketcan"', 'interface = "serial"').replace("can0", "/dev/ttyUSB0"))
    with pytest.raises(ConfigError, match=r"\[bus\] interface: 'serial' with \[drive\] protocol '0.6'"):
        load_robot_config(path)


def test_robot_config_errors(tmp_path: Path) -> None:
    from wmr_rt.config.robot import load_robot_config

    text = (Path(__file__).parent.parent / "configs" / "robot.toml").read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace('protocol = "0.6"', 'protocol = "0.7"'))
    with pytest.raises(
        ConfigError,
        match=r'bad.toml: \[drive\] protocol: must be "cansimple", "ascii" or "cia402" \(or a CAN Simple version'
        r' "0.5" or "0.6"\), got \'0.7\'',
    ):
        load_robot_config(bad)
    bad.write_text(text.replace('interface = "socketcan"', 'interface = "usb"'))
    with pytest.raises(ConfigError, match=r"bad.toml: \[bus\] interface: must be one of"):
        load_robot_config(bad)
    bad.write_text(text.replace("node_id = 1", "node_id = 0"))
    with pytest.raises(ConfigError, match=r"bad.toml: \[wheels\] left.node_id: both wheels use node id 0"):
        load_robot_config(bad)


def _robot_toml() -> str:
    return (Path(__file__).parent.parent / "configs" / "robot.toml").read_text()


def _robot_error(tmp_path: Path, text: str) -> str:
    from wmr_rt.config.robot import load_robot_config

    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    with pytest.raises(ConfigError) as err:
        load_robot_config(bad)
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith(f"{bad}: ")
    return msg[len(str(bad)) + 2 :]


def _replace_key(text: str, table: str, key: str, value: str | None) -> str:
    """``text`` with ``key`` of ``[table]`` set to ``value`` (None: the line removed); the key must be there."""
    lines = text.splitlines()
    start = (
        lines.index(f"[{table}]")
        if f"[{table}]" in lines
        else next(i for i, line in enumerate(lines) if line.startswith(f"[{table}]"))
    )
    for i in range(start + 1, len(lines)):
        if lines[i].startswith("["):
            break
        if lines[i].split("=")[0].strip() == key:
            if value is None:
                del lines[i]
            else:
                lines[i] = f"{key} = {value}"
            return "\n".join(lines) + "\n"
    raise AssertionError(f"no {key} in [{table}]")


@pytest.mark.parametrize(
    ("table", "key", "value", "expected"),
    [
        # The values issue 13 found accepted: each moved a motor or switched off a protection.
        ("controller", "period", "10.0", "[controller] period: must be in [0.0001, 0.1] s (10 kHz to 10 Hz), got 10.0"),
        (
            "controller",
            "period",
            "1e-6",
            "[controller] period: must be in [0.0001, 0.1] s (10 kHz to 10 Hz), got 1e-06",
        ),
        ("wheels.right", "torque_limit", "1e30", "[wheels.right] torque_limit: must be in (0, 100] N m at the motor"),
        ("wheels.left", "speed_limit", "1e30", "[wheels.left] speed_limit: must be in (0, 500] motor turns/s"),
        ("drive", "stale_periods", "1000000000", "[drive] stale_periods: must be in [1, 10000] control periods"),
        ("drive", "heartbeat_timeout", "1e9", "[drive] heartbeat_timeout: must be in (0, 60] s, got 1000000000.0"),
        ("drive", "closed_loop_timeout", "0", "[drive] closed_loop_timeout: must be in (0, 60] s, got 0.0"),
        ("loop", "max_consecutive_overruns", "1000000000", "[loop] max_consecutive_overruns: must be in [1, 100000]"),
        ("loop", "duration", "-1", "[loop] duration: must be in [0, 1e+07] s, got -1.0"),
        ("loop", "duration", "nan", "[loop] duration: must be finite, got nan"),
        ("loop", "command_gap", "0", "[loop] command_gap: must be in (0, 10] s, got 0.0"),
        ("loop", "priority", "100", "[loop] priority: must be in [1, 99] SCHED_FIFO priority, got 100"),
        ("bus", "bitrate", "5000000", "[bus] bitrate: must be in [10000, 1e+06] bit/s (classic CAN), got 5000000"),
        ("wheels.right", "node_id", "64", "[wheels.right] node_id: 64 is over 63, CAN Simple's largest node id"),
        ("wheels.right", "node_id", "128", "[wheels.right] node_id: must be in [0, 127], got 128"),
        ("wheels.right", "gear_ratio", "0", "[wheels.right] gear_ratio: must be in [0.01, 1000] motor turns per wheel"),
        # Nothing that moves a motor has a default.
        ("wheels.right", "torque_limit", None, "[wheels.right] missing key 'torque_limit'"),
        ("wheels.left", "direction", None, "[wheels.left] missing key 'direction'"),
        ("wheels.left", "node_id", None, "[wheels.left] missing key 'node_id'"),
        ("drive", "watchdog_timeout", None, "[drive] missing key 'watchdog_timeout'"),
        # Limits that must agree: the loop notices before the drives' watchdog does.
        (
            "drive",
            "stale_periods",
            "100",
            "[drive] stale_periods: 100 periods of 0.001 s = 0.1 s must be under the drives'",
        ),
        ("loop", "command_gap", "0.1", "[loop] command_gap: 0.1 s must be under [drive] watchdog_timeout 0.1 s"),
        (
            "loop",
            "command_gap",
            "0.0015",
            "[loop] command_gap: 0.0015 s must be at least two control periods (0.002 s)",
        ),
        ("loop", "spin", "0.002", "[loop] spin: must be shorter than the control period 0.001 s, got 0.002"),
    ],
)
def test_robot_config_ranges_and_required_keys(
    tmp_path: Path, table: str, key: str, value: str | None, expected: str
) -> None:
    assert expected in _robot_error(tmp_path, _replace_key(_robot_toml(), table, key, value))


@pytest.mark.parametrize("table", ["wheels", "drive"])
def test_a_robot_config_must_name_its_wheels_and_drives(tmp_path: Path, table: str) -> None:
    text = _robot_toml()
    lines = [line for line in text.splitlines()]
    kept: list[str] = []
    skipping = False
    for line in lines:
        if line.startswith("["):
            skipping = line.startswith(f"[{table}")
        if not skipping:
            kept.append(line)
    assert f"missing table [{table}]" in _robot_error(tmp_path, "\n".join(kept) + "\n")


def test_the_three_roots_refuse_a_key_of_another_kind_of_file_by_name(tmp_path: Path) -> None:
    """D86: a robot configuration, a scenario and a bank description are three roots; a file of one kind given
    where another is read fails on its first foreign key, named, with what each root takes."""
    from hil.bank import load_robot_spec
    from hil.scenario import load_scenario

    scenario = (Path(__file__).resolve().parents[1] / "hil" / "scenarios" / "paper-multi.toml").read_text()
    msg = _robot_error(tmp_path, scenario)  # a scenario run as a robot: its own [plant] is no robot's table
    assert msg.startswith("unknown key 'name' (expected one of: robot, controller, trajectory, initial, wheels, drive")
    msg = _robot_error(tmp_path, _robot_toml() + "\n[plant]\nm_c = 36.0\n")
    assert msg.startswith("unknown key 'plant' (a scenario's or a bank description's table, the harness's: not a")
    (tmp_path / "robot.toml").write_text(_robot_toml())
    with pytest.raises(ConfigError, match=r"robot\.toml: unknown key 'drive' \(expected one of: name, description, ro"):
        load_scenario(str(tmp_path / "robot.toml"))
    with pytest.raises(ConfigError, match=r"robot\.toml: unknown key 'controller' \(expected one of: name, descrip"):
        load_robot_spec(tmp_path / "robot.toml")


def test_an_override_in_code_is_checked_as_a_file_is() -> None:
    """``dataclasses.replace`` (a command line's --duration, a harness) bypasses the loader: the session checks the
    whole configuration again before it opens anything."""
    from dataclasses import replace

    from wmr_rt.config.robot import check_robot_config, load_robot_config

    cfg = load_robot_config(Path(__file__).parent.parent / "configs" / "robot.toml")
    check_robot_config(cfg)
    for bad, expected in [
        (replace(cfg, loop=replace(cfg.loop, duration=float("nan"))), "[loop] duration: must be finite, got nan"),
        (replace(cfg, loop=replace(cfg.loop, duration=-1.0)), "[loop] duration: must be in [0, 1e+07] s, got -1.0"),
        (
            replace(cfg, drive=replace(cfg.drive, heartbeat_timeout=1e9)),
            "[drive] heartbeat_timeout: must be in (0, 60] s",
        ),
        (
            replace(cfg, wheels=replace(cfg.wheels, right=replace(cfg.wheels.right, torque_limit=1e30))),
            "[wheels.right] torque_limit: must be in (0, 100] N m at the motor",
        ),
    ]:
        with pytest.raises(ConfigError, match=re.escape(expected)):
            check_robot_config(bad)


def test_numbers_at_the_extremes_are_one_line(tmp_path: Path) -> None:
    text = _robot_toml()
    assert "too large for a number" in _robot_error(tmp_path, _replace_key(text, "robot", "r", "1" + "0" * 400))
    assert "must be in [1, 99]" in _robot_error(tmp_path, _replace_key(text, "loop", "priority", str(10**30)))
    assert "nested too deeply" in _robot_error(tmp_path, "x = " + "[" * 100_000 + "]" * 100_000 + "\n")


def test_the_config_reference_is_generated_from_the_code() -> None:
    from wmr_rt.config.doc import render

    doc = (Path(__file__).parent.parent / "docs" / "config.md").read_text()
    assert doc == render(), "docs/config.md is stale: python -m wmr_rt.config.doc > docs/config.md"


@pytest.mark.parametrize("device", ["/dev/zero", "/dev/full"])
def test_a_device_is_never_read_as_a_config(device: str) -> None:
    """Reading /dev/zero as TOML would never end (and fill memory): a file that is not regular is refused."""
    with pytest.raises(ConfigError, match=f"^{device}: not a regular file$"):
        read_toml(device)


def test_a_huge_file_is_not_a_config(tmp_path: Path) -> None:
    big = tmp_path / "big.toml"
    big.write_bytes(b"# " + b"x" * (2 << 20) + b"\n")
    with pytest.raises(ConfigError, match="too large for a configuration"):
        read_toml(big)
