"""``[trajectory] kind = "file"``: waypoint CSV files fitted by C2 rest-to-rest splines
(wmr_rt.path.trajectory_file)."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray

from hil import metrics
from hil.scenario import load_scenario, load_scenario_data, scenario_dir, scenario_from_dict
from hil.simulator import simulate
from wmr_rt.cli.main import main
from wmr_rt.config.controller import FileTrajectoryConfig, trajectory_from_table
from wmr_rt.config.loader import ConfigError
from wmr_rt.config.robot import check_robot_config, load_robot_config
from wmr_rt.config.trajectory import make_trajectory
from wmr_rt.path.trajectory import FileTrajectory
from wmr_rt.path.trajectory_file import MAX_CSV_BYTES, PathSpline, spline_of

ROOT = Path(__file__).parent.parent
EXAMPLE = scenario_dir() / "rounded-rectangle.csv"
TIMED = "t,x,y\n# a comment line, skipped\n0,0,0\n4,1.5,0.5\n\n7,3,2\n10,2,4\n14,0,3\n"


def _config(tmp_path: Path, text: str, max_speed: float = 1.0, max_accel: float = 0.5) -> FileTrajectoryConfig:
    (tmp_path / "path.csv").write_text(text)
    table = {"kind": "file", "path": "path.csv", "max_speed": max_speed, "max_accel": max_accel}
    cfg = trajectory_from_table(table, str(tmp_path / "cfg.toml"))
    assert isinstance(cfg, FileTrajectoryConfig)
    return cfg


def _sample(traj: FileTrajectory, t: NDArray[np.float64]) -> NDArray[np.float64]:
    out = [0.0] * 6
    rows = np.empty((t.size, 6))
    for k, tk in enumerate(t.tolist()):
        traj.eval_into(tk, out)
        rows[k] = out
    return rows


def _example(max_speed: float = 0.8, max_accel: float = 0.4) -> FileTrajectoryConfig:
    table = {"kind": "file", "path": str(EXAMPLE), "max_speed": max_speed, "max_accel": max_accel}
    cfg = trajectory_from_table(table, "example.toml")
    assert isinstance(cfg, FileTrajectoryConfig)
    return cfg


def _splines(tmp_path: Path) -> list[PathSpline]:
    """A timed file, the untimed example, a timed file of two rows (each fitted when loaded: the CSV is rewritten)."""
    timed = spline_of(_config(tmp_path, TIMED, max_speed=2.0, max_accel=2.0))
    two = spline_of(_config(tmp_path, "t,x,y\n1,0,0\n6,1,1\n", max_accel=2.0))
    return [timed, spline_of(_example()), two]


def _jerk_bound(sp: PathSpline) -> float:
    return float(np.max(np.abs(6.0 * np.concatenate([sp.coef_x[:, 3], sp.coef_y[:, 3]]))))


def test_derivatives_are_continuous_at_every_knot(tmp_path: Path) -> None:
    # C0, C1 and C2 at every knot (the free ones, the waypoints, and the ends where the holds start): left and right
    # of each knot, the values differ by no more than their derivative's bound times the gap.
    for sp in _splines(tmp_path):
        traj = FileTrajectory(sp)
        eps = 1e-7
        knots = sp.knots
        left = _sample(traj, knots - eps)
        right = _sample(traj, knots + eps)
        jerk = _jerk_bound(sp)
        gap = np.abs(right - left)
        scale = 1.0 + np.max(np.abs(sp.waypoints))
        assert np.all(gap[:, 0:2] <= 2 * eps * sp.peak_speed * 1.01 + 1e-12 * scale)
        assert np.all(gap[:, 2:4] <= 2 * eps * sp.peak_accel * 1.01 + 1e-12)
        assert np.all(gap[:, 4:6] <= 2 * eps * jerk * 1.01 + 1e-12)
        # A real discontinuity would show: the acceleration does change across the file's segments.
        assert sp.peak_accel > 1e3 * 2 * eps * jerk
        # The ends are at rest: zero velocity and acceleration, then the hold.
        for t in (knots[0], knots[-1]):
            out = [0.0] * 6
            traj.eval_into(float(t), out)
            assert max(abs(v) for v in out[2:]) < 1e-9


def test_curve_passes_through_every_waypoint(tmp_path: Path) -> None:
    for sp in _splines(tmp_path):
        pts = _sample(FileTrajectory(sp), sp.waypoint_times)
        np.testing.assert_allclose(pts[:, 0:2], sp.waypoints, atol=1e-9)
    # For a timed file, at its own times.
    sp = spline_of(_config(tmp_path, TIMED, max_speed=2.0, max_accel=2.0))
    np.testing.assert_array_equal(sp.waypoint_times, [0.0, 4.0, 7.0, 10.0, 14.0])


def test_velocity_and_acceleration_are_finite_differences(tmp_path: Path) -> None:
    rng = np.random.default_rng(7)
    for sp in _splines(tmp_path):
        traj = FileTrajectory(sp)
        t = rng.uniform(sp.knots[0] - 1.0, sp.duration + 1.0, 300)
        d = 1e-5
        mid, lo, hi = _sample(traj, t), _sample(traj, t - d), _sample(traj, t + d)
        fd1 = (hi[:, 0:2] - lo[:, 0:2]) / (2 * d)
        fd2 = (hi[:, 2:4] - lo[:, 2:4]) / (2 * d)
        np.testing.assert_allclose(mid[:, 2:4], fd1, atol=1e-6)
        np.testing.assert_allclose(mid[:, 4:6], fd2, atol=1e-5 * (1.0 + _jerk_bound(sp)))


def test_before_and_after_the_file_the_reference_holds_its_ends(tmp_path: Path) -> None:
    sp = spline_of(_config(tmp_path, "t,x,y\n2,1,1\n6,2,3\n", max_speed=5.0, max_accel=5.0))
    traj = FileTrajectory(sp)
    before = _sample(traj, np.array([-5.0, 0.0, 1.999]))
    after = _sample(traj, np.array([6.0, 7.0, 1e5]))
    np.testing.assert_array_equal(before, np.tile([1.0, 1.0, 0.0, 0.0, 0.0, 0.0], (3, 1)))
    np.testing.assert_allclose(after, np.tile([2.0, 3.0, 0.0, 0.0, 0.0, 0.0], (3, 1)), atol=1e-12)


def test_the_cursor_is_right_when_time_jumps(tmp_path: Path) -> None:
    sp = spline_of(_example())
    rng = np.random.default_rng(3)
    t = np.concatenate([np.arange(0.0, 5.0, 0.001), rng.uniform(-2.0, sp.duration + 2.0, 500), [30.0, 1.0, 45.9]])
    walked = _sample(FileTrajectory(sp), t)
    fresh = np.array([_sample(FileTrajectory(sp), np.array([tk]))[0] for tk in t.tolist()])
    np.testing.assert_array_equal(walked, fresh)


@pytest.mark.parametrize(("max_speed", "max_accel"), [(0.8, 0.4), (0.5, 0.2), (1.5, 1.0), (0.3, 2.0), (2.0, 0.05)])
def test_untimed_profile_respects_the_limits(max_speed: float, max_accel: float) -> None:
    traj = make_trajectory(_example(max_speed, max_accel))
    assert isinstance(traj, FileTrajectory)
    sp = traj.spline
    t = np.arange(-0.5, sp.duration + 0.5, 0.002)
    ref = _sample(traj, t)
    speed = np.hypot(ref[:, 2], ref[:, 3])
    accel = np.hypot(ref[:, 4], ref[:, 5])
    assert speed.max() <= max_speed * (1 + 1e-6)
    assert accel.max() <= max_accel * (1 + 1e-6)
    # The limits are used, not just respected: a profile that crawls would pass the two asserts above.
    assert speed.max() > 0.5 * max_speed or accel.max() > 0.5 * max_accel
    assert speed[0] == 0.0 and speed[-1] < 1e-12
    # The lap is followed: every reference point lies near the rounded rectangle 10 m x 6 m, corner radius 1.5 m.
    qx = np.clip(ref[:, 0], 1.5, 8.5)
    qy = np.clip(ref[:, 1], 1.5, 4.5)
    np.testing.assert_allclose(np.hypot(ref[:, 0] - qx, ref[:, 1] - qy), 1.5, atol=0.01)


def test_untimed_limits_on_a_path_with_sharp_turns(tmp_path: Path) -> None:
    # A zig-zag: the curvature of the fitted path, not the waypoints' spacing, sets the corner speed.
    text = "x,y\n" + "\n".join(f"{0.5 * k},{(k % 2) * 0.5}" for k in range(12)) + "\n"
    sp = spline_of(_config(tmp_path, text, max_speed=2.0, max_accel=0.3))
    ref = _sample(FileTrajectory(sp), np.arange(0.0, sp.duration, 0.002))
    assert np.hypot(ref[:, 2], ref[:, 3]).max() <= 2.0 * (1 + 1e-6)
    assert np.hypot(ref[:, 4], ref[:, 5]).max() <= 0.3 * (1 + 1e-6)


def _refusal(tmp_path: Path, text: str, **limits: float) -> str:
    with pytest.raises(ConfigError) as info:
        _config(tmp_path, text, **limits)
    msg = str(info.value)
    assert "\n" not in msg
    assert msg.startswith(f"{tmp_path / 'cfg.toml'}: [trajectory] path: {tmp_path / 'path.csv'}: ")
    return msg


@pytest.mark.parametrize(
    ("text", "row", "says"),
    [
        ("t,x,y\n0,0,0\n5,1,0\n5,2,1\n", 4, "time 5 s is not after 5 s (row 3)"),
        ("t,x,y\n0,0,0\n5,1,0\n4,2,1\n", 4, "time must strictly increase"),
        ("t,x,y\n0,0,0\n5,nan,0\n", 3, "column x: must be finite"),
        ("x,y\n0,0\n1,-inf\n", 3, "column y: must be finite"),
        ("t,x,y\n0,0,0\n5,abc,0\n", 3, "column x: not a number"),
        ("t,x,y\n0,0,0\n5,,0\n", 3, "column x: empty"),
        ("t,x,y\n0,0,0\n5,1\n", 3, "expected 3 columns (t, x, y), got 2"),
        ("x,y\n0,0\n1,1,1\n", 3, "expected 2 columns (x, y), got 3"),
        ("time,x,y\n0,0,0\n1,1,1\n", 1, "expected the header 't,x,y' (timed waypoints) or 'x,y'"),
        ("# no header\n0,0\n1,1\n", 2, "expected the header"),
        ("", 1, "the file has no rows"),
        ("t,x,y\n0,0,0\n", 2, "1 waypoint row up to the end of the file, at least 2 needed"),
        ("x,y\n", 1, "0 waypoint rows"),
        ("x,y\n0,0\n1,0\n1,0\n2,0\n", 4, "the same point as row 3"),
        ("t,x,y\n-1,0,0\n1,0,0\n", 2, "column t: must be in [0, 1e+06] s"),
        ("x,y\n0,0\n2e6,0\n", 3, "column x: must be in [-1e+06, 1e+06] m"),
        ("t,x,y\n0,0,0\n1,5,0\n2,10,0\n", 2, "reaches speed"),
        ("t,x,y\n0,0,0\n4,1,0\n5,1.5,0\n6,1,0\n10,2,0\n", 3, "reaches acceleration 1.909 m/s^2, above max_accel 0.5"),
    ],
)
def test_a_file_that_cannot_be_followed_is_refused_naming_the_row(
    tmp_path: Path, text: str, row: int, says: str
) -> None:
    msg = _refusal(tmp_path, text)
    assert f"path.csv: row {row}: " in msg, msg
    assert says in msg, msg


def test_speed_refusal_names_the_segment_and_the_limit(tmp_path: Path) -> None:
    # Row 3 starts the segment that jumps 4.8 m in 1 s (row 2's segment is slow).
    msg = _refusal(tmp_path, "t,x,y\n0,0,0\n1,0.2,0\n2,5,0\n3,5.2,0\n10,6,0\n", max_speed=3.0, max_accel=100.0)
    assert "row 3: the segment from this row to the next reaches speed" in msg
    assert "above max_speed 3 m/s" in msg
    # The same file within generous limits is accepted.
    _config(tmp_path, "t,x,y\n0,0,0\n1,0.2,0\n2,5,0\n3,5.2,0\n10,6,0\n", max_speed=10.0, max_accel=100.0)


def test_file_problems_are_refused_naming_the_file(tmp_path: Path) -> None:
    big = tmp_path / "path.csv"
    for text, says in [("x,y\n" + "0,0\n1,1\n" * (MAX_CSV_BYTES // 8 + 1), "too large for a trajectory file")]:
        with pytest.raises(ConfigError, match=says):
            _config(tmp_path, text)
    big.unlink()
    with pytest.raises(ConfigError, match=r"cfg\.toml: \[trajectory\] path: .*missing\.csv: no such file"):
        trajectory_from_table(
            {"kind": "file", "path": "missing.csv", "max_speed": 1.0, "max_accel": 1.0}, str(tmp_path / "cfg.toml")
        )
    (tmp_path / "path.csv").write_bytes(b"x,y\n\xff\xfe,0\n")
    with pytest.raises(ConfigError, match="not UTF-8"):
        trajectory_from_table(
            {"kind": "file", "path": "path.csv", "max_speed": 1.0, "max_accel": 1.0}, str(tmp_path / "cfg.toml")
        )
    for table, says in [
        ({"kind": "file", "path": "path.csv", "max_speed": 0.0, "max_accel": 1.0}, r"max_speed: must be in \(0, 10\]"),
        ({"kind": "file", "path": "path.csv", "max_speed": 1.0, "max_accel": 1e3}, r"max_accel: must be in \(0, 100\]"),
        ({"kind": "file", "path": "path.csv", "max_speed": 1.0}, "missing key 'max_accel'"),
        ({"kind": "file", "path": 3, "max_speed": 1.0, "max_accel": 1.0}, "path: expected a string"),
    ]:
        with pytest.raises(ConfigError, match=says):
            trajectory_from_table(table, str(tmp_path / "cfg.toml"))


def test_a_changed_configuration_is_fitted_again(tmp_path: Path) -> None:
    cfg = _config(tmp_path, TIMED, max_speed=2.0, max_accel=2.0)
    assert spline_of(cfg) is spline_of(cfg)  # fitted once, at load time
    slow = dataclasses.replace(cfg, max_speed=0.05)
    with pytest.raises(ConfigError, match=r"above max_speed 0\.05 m/s"):
        spline_of(slow)


def test_the_example_scenario_tracks_the_path() -> None:
    sc = load_scenario("rounded-rectangle")
    assert isinstance(sc.trajectory, FileTrajectoryConfig)
    res = simulate(sc)
    m = metrics.compute(res)
    assert m.final_status == 0
    # Measured: RMS 0.157 m over 0-5 s (from 0.71 m off), 6.7e-5 m after 20 s; the margins are wide.
    assert m.rms_h_0_5 < 0.3
    assert m.rms_h_20_end < 1e-3
    assert m.peak_h_20_end < 3e-3
    # While the robot is still driving the lap (20 s to its end), not only while the reference holds its end point.
    t = res.col("t")
    e = metrics.position_error(res)
    moving = (t >= 20.0) & (t <= spline_of(sc.trajectory).duration)
    assert np.count_nonzero(moving) > 20_000
    assert math.sqrt(float(np.mean(e[moving] ** 2))) < 1e-3


def test_wmr_rt_sim_runs_the_example() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "wmr_rt.cli", "sim", "rounded-rectangle", "--duration", "8", "--no-progress"],
        capture_output=True,
        text=True,
        check=False,
        cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stderr
    assert "rounded-rectangle" in proc.stdout and "RMS |h~| 0-5 s" in proc.stdout


def test_wmr_rt_sim_takes_a_scenario_file_with_a_relative_path(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    text = (scenario_dir() / "rounded-rectangle.toml").read_text()
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "lap.csv").write_text(EXAMPLE.read_text())
    (tmp_path / "lap.toml").write_text(text.replace('path = "rounded-rectangle.csv"', 'path = "sub/lap.csv"'))
    assert main(["sim", str(tmp_path / "lap.toml"), "--duration", "2", "--no-progress"]) == 0
    assert "rounded-rectangle" in capsys.readouterr().out
    # A file that cannot be followed: one line, exit 2.
    (tmp_path / "sub" / "lap.csv").write_text("x,y\n0,0\n0,0\n")
    assert main(["sim", str(tmp_path / "lap.toml"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("wmr-rt: error: ") and "\n" not in err
    assert "lap.csv: row 3: the same point as row 2" in err


def test_the_demo_drives_the_example_over_can() -> None:
    # What `wmr-rt demo rounded-rectangle` runs: bring-up, the loop over CAN Simple frames, shutdown, in lockstep.
    from hil.hil_run import run_lockstep

    res = run_lockstep(load_scenario("rounded-rectangle"), duration=3.0)
    assert res.result == "completed" and not res.stop_reason
    m = metrics.compute(res.sim)
    assert m.final_status == 0 and m.rms_h_0_5 < 0.3


def test_a_scenario_variant_keeps_its_waypoint_file() -> None:
    data = load_scenario_data("rounded-rectangle")
    assert Path(data["trajectory"]["path"]).is_absolute()
    data["trajectory"]["max_speed"] = 0.5
    sc = scenario_from_dict(data, "variant.toml")
    assert isinstance(sc.trajectory, FileTrajectoryConfig)
    assert spline_of(sc.trajectory).peak_speed <= 0.5


def test_robot_configuration_of_wmr_rt_run_takes_a_waypoint_file(tmp_path: Path) -> None:
    text = (ROOT / "configs" / "robot.toml").read_text()
    start = text.index("[trajectory]")
    end = text.index("[initial]")
    table = '[trajectory]\nkind = "file"\npath = "paths/lap.csv"\nmax_speed = 0.8\nmax_accel = 0.4\n\n'
    (tmp_path / "paths").mkdir()
    (tmp_path / "paths" / "lap.csv").write_text(EXAMPLE.read_text())
    (tmp_path / "robot.toml").write_text(text[:start] + table + text[end:])
    cfg = load_robot_config(tmp_path / "robot.toml")
    assert isinstance(cfg.trajectory, FileTrajectoryConfig)
    assert cfg.trajectory.path == str(tmp_path / "paths" / "lap.csv")
    check_robot_config(cfg)
    assert isinstance(make_trajectory(cfg.trajectory), FileTrajectory)
    (tmp_path / "paths" / "lap.csv").write_text("x,y\n0,0\n1,zz\n")
    with pytest.raises(ConfigError, match=r"robot\.toml: \[trajectory\] path: .*lap\.csv: row 3: column y"):
        load_robot_config(tmp_path / "robot.toml")


# --- hostile files: an error never quotes a file's content; rows are an editor's lines (issue 25, items 6, 8) ---

SECRET = "root:$6$S3CR3T-hash-do-not-show$xyz:19000:0:99999:7:::"
#: Files whose first row is a secret (as /etc/shadow's is): refused, none of it in the message.
SECRET_FILES = [
    f"{SECRET}\nx,y\n",
    f"t,x,y\n0,0,0\n1,{SECRET},0\n",
    f"t,x,y\n0,0,0\n{SECRET},1,0\n",
    f"x,y\n{SECRET}\n",
    f"t,x,y\n0,0,0\n1,1e999{SECRET[:8]},0\n",
    "t,x,y\n0,0,0\nS3CR3T,1,0\n",
    "t,x,y\n0,0,0\n1,S3CR3T,0\n",
    "S3CR3T\n",
]


@pytest.mark.parametrize("text", SECRET_FILES)
def test_an_error_never_quotes_the_file(tmp_path: Path, text: str) -> None:
    msg = _refusal(tmp_path, text).split("path.csv: ", 1)[1]  # the paths name the test's user
    for fragment in ("S3CR3T", "root", "hash", "19000"):
        assert fragment not in msg, msg


#: (file, the row an editor shows the bad waypoint on): characters str.splitlines breaks at, inside a row.
SHIFTED_ROWS = [
    ("t,x,y\n0,0,0\n1,1\x0c,0\n2,abc,0\n", 4),
    ("t,x,y\n0,0,0\n1,1,0\u2028\n2,abc,0\n", 4),
    ("t,x,y\n0,0,0\n1,1\x1e,0\n2,abc,0\n", 4),
    ("t,x,y\n0,0,0\n1,1\x85,0\n2,abc,0\n", 4),
    ("t,x,y\r\n0,0,0\r\n1,1,0\r\n2,abc,0\r\n", 4),
]


@pytest.mark.parametrize(("text", "row"), SHIFTED_ROWS)
def test_a_bad_waypoint_is_blamed_on_its_own_row(tmp_path: Path, text: str, row: int) -> None:
    msg = _refusal(tmp_path, text)
    assert f"path.csv: row {row}: column x: not a number" in msg, msg
