"""``wmr-rt identify`` on the HIL's flight logs, and ``wmr-rt bank check`` (issue 28)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from hil.hil_run import run_lockstep
from hil.scenario import load_scenario
from tools.identify_profiles import true_theta
from wmr_rt.cli.main import main
from wmr_rt.config.controller import WheelConfig, WheelsConfig
from wmr_rt.flightlog.reader.reader import Frames
from wmr_rt.flightlog.recorder import TOPIC_TELEMETRY
from wmr_rt.ident.identify import Identification, _TorqueReports, identify_log


@pytest.fixture(scope="module")
def ideal_log(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, tuple[float, float, float]]:
    sc = load_scenario("paper-multi")
    path = tmp_path_factory.mktemp("identify") / "ideal.mcap"
    run_lockstep(sc, duration=20.0, log_path=path)
    return path, true_theta(sc)


def test_ideal_recovers_the_true_parameters(ideal_log: tuple[Path, tuple[float, float, float]]) -> None:
    path, truth = ideal_log
    r = identify_log(path)
    assert r.log_finished and not r.damaged_chunks
    # Out: the start, where Pa begins off the path and the wheels are far from the kinematic law's setpoints (a
    # tracking transient the slip flags cannot tell from slip, D87), and the steps before the drives' first
    # Get_Torques report (0.6, every 10 ms).
    assert r.excluded["slip"] + r.excluded["stale_torque"] <= 400
    assert r.usable == r.steps - r.excluded["stale_torque"] - r.excluded["slip"] > 19_000
    t, flags = _slip_flags_of(path)
    assert flags.sum() == r.excluded["slip"] and t[flags].max() < 0.5
    assert not r.poor and not r.unphysical
    err = np.array(r.theta) - np.array(truth)
    rel = np.abs(err) / np.array(truth)
    assert rel[0] < 0.05 and rel[1] < 0.05 and rel[2] < 0.10
    # The standard errors bound the actual error (the ideal plant's only error is the discretisation's: a few
    # standard errors at most, and tiny).
    assert np.all(np.abs(err) <= 6.0 * np.array(r.stderr) + 1e-4 * np.abs(np.array(truth)))
    assert 1.0 <= r.condition < 10.0
    # The drives report (Torque_Target) exactly what was commanded, every report matched to its step's command.
    assert r.settings["torque"] == "target"
    assert "Torque_Target: 2000 right, 2000 left; 0 off the command" in r.torque_source, r.torque_source
    assert r.excluded["drive_clamp"] == 0
    plain = identify_log(path, torque="commanded")
    assert plain.usable == plain.steps - plain.excluded["slip"] and plain.settings["torque"] == "commanded"
    assert plain.torque_source.startswith("the torques commanded, as sent") and "no Get_Torques" in plain.torque_source


def _slip_flags_of(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Each step's loop time and slip flag (:func:`wmr_rt.ident.identify.slip_flags`) in the log at ``path``."""
    from wmr_rt.flightlog.reader.reader import LogFile
    from wmr_rt.ident.identify import law_settings, slip_flags

    cols = ("t", "v", "omega", "w_right_d", "w_left_d")
    with LogFile(path) as log:
        s = law_settings(log.metadata, None, None)
        tel = np.vstack(
            [np.column_stack([b.telemetry.col(c) for c in cols]) for b in log.batches([TOPIC_TELEMETRY]) if b.telemetry]
        )
    assert s.r is not None and s.b is not None
    return tel[:, 0], slip_flags(tel[:, 1], tel[:, 2], tel[:, 3], tel[:, 4], s.r, s.b)


def test_truncated_log_identifies_from_what_is_intact(
    ideal_log: tuple[Path, tuple[float, float, float]], tmp_path: Path
) -> None:
    path, truth = ideal_log
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    r = identify_log(cut)
    assert not r.log_finished and r.log_problem
    assert 0 < r.steps < 20_001
    assert np.allclose(r.theta, truth, rtol=1e-3)
    from wmr_rt.cli.identify import render

    assert any("identified from what is intact" in line for line in render(r))


def test_a_damaged_chunk_is_skipped_and_said(
    ideal_log: tuple[Path, tuple[float, float, float]], tmp_path: Path
) -> None:
    # Several telemetry chunks, located by the mcap package's summary (a telemetry chunk is what identify reads):
    # where a chunk is lost decides how much of a filter transient a fit that ran on across the gap would take in
    # (CI once hit a place where it was 0.1 % on m); the filter restarts after the gap, so none does.
    from mcap.reader import make_reader

    path, truth = ideal_log
    original = path.read_bytes()
    with path.open("rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None
    tel_id = next(c.id for c in summary.channels.values() if c.topic == TOPIC_TELEMETRY)
    chunks = [ci for ci in summary.chunk_indexes if tel_id in ci.message_index_offsets]
    assert len(chunks) > 10
    for i, frac in enumerate((0.2, 0.33, 0.5, 0.71)):
        ci = chunks[int(len(chunks) * frac)]
        data = bytearray(original)
        at = ci.chunk_start_offset + ci.chunk_length // 2  # inside its compressed records
        data[at : at + 64] = bytes(64)
        bad = tmp_path / f"damaged{i}.mcap"
        bad.write_bytes(bytes(data))
        r = identify_log(bad)
        assert r.damaged_chunks, frac
        assert r.steps < 20_001, frac
        assert np.allclose(r.theta, truth, rtol=1e-3), (frac, r.theta)


def test_cli_json_and_excluded_window(
    ideal_log: tuple[Path, tuple[float, float, float]], capsys: pytest.CaptureFixture[str]
) -> None:
    path, truth = ideal_log
    assert main(["identify", str(path), "--json", "--from-t", "5", "--to-t", "15"]) == 0
    d = json.loads(capsys.readouterr().out)
    # Outside the window: 10 s of steps, less those already out (the start: slip flags, no torque report yet).
    out = d["excluded"]["outside_window"] + d["excluded"]["stale_torque"] + d["excluded"]["slip"]
    assert out == pytest.approx(10_000, abs=2)
    assert np.allclose(d["theta"], truth, rtol=1e-3)
    assert d["settings"]["torque"] == "target" and "Torque_Target" in d["torque_source"]


def test_poor_excitation_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # A straight line at constant speed once the robot is on it (from 8 s): nothing is excited.
    path = tmp_path / "line.mcap"
    run_lockstep(load_scenario("line"), duration=12.0, log_path=path)
    assert main(["identify", str(path), "--from-t", "8"]) == 1
    out = capsys.readouterr().out
    assert "the run does not excite I: turn more" in out
    assert "the run does not excite m_c d" in out
    assert "+-" not in out  # no numbers for theta


BANK = "configs/hoverboard.toml"
SPEC = "configs/bank-hoverboard.toml"


def test_bank_check_inside(capsys: pytest.CaptureFixture[str]) -> None:
    # The hoverboard scenario's own robot (21 kg chassis, 3 kg payload): inside the set, within the radius.
    assert main(["bank", "check", BANK, "--theta", "31.5,1.21,1.26", "--robot", SPEC, "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["covered"] and all(d["projection"]["inside"]) and d["distance"] <= d["radius"]


def test_bank_check_outside(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    # A 60 kg robot: inside the projection box but far from every model of the hoverboard's bank.
    spec_out = tmp_path / "spec.toml"
    args = ["bank", "check", BANK, "--theta", "60,4,6", "--robot", SPEC, "--write-spec", str(spec_out), "--json"]
    assert main(args) == 1
    d = json.loads(capsys.readouterr().out)
    assert not d["covered"] and all(d["projection"]["inside"]) and d["distance"] > d["radius"]
    # Outside the projection box.
    assert main(["bank", "check", BANK, "--theta", "200,4,6"]) == 1
    assert "OUTSIDE" in capsys.readouterr().out
    # The bank generated around it covers it.
    bank_out = tmp_path / "bank.toml"
    assert main(["bank", "--robot", str(spec_out), "--base", BANK, "-o", str(bank_out)]) == 0
    capsys.readouterr()
    assert main(["bank", "check", str(bank_out), "--theta", "60,4,6", "--robot", str(spec_out)]) == 0
    assert "verdict: covered" in capsys.readouterr().out


def test_bank_check_from_identify(
    ideal_log: tuple[Path, tuple[float, float, float]], capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    path, _ = ideal_log
    assert main(["identify", str(path), "--json"]) == 0
    out = tmp_path / "id.json"
    out.write_text(capsys.readouterr().out)
    # The paper's robot against the paper's bank (projection box of paper-multi).
    code = main(["bank", "check", "paper-multi", "--from", str(out), "--json"])
    d = json.loads(capsys.readouterr().out)
    assert code == (0 if d["covered"] else 1)
    assert d["stderr"] is not None


def test_excite_kind_condition_and_limits() -> None:
    from tools.excite_condition import figure
    from wmr_rt.config.controller import ExciteConfig
    from wmr_rt.config.loader import ConfigError
    from wmr_rt.path.trajectory import Excite

    (eq, weighted), what = figure("excite", 60.0)
    assert eq < 2.0 and weighted < 3.0  # the stated bounds (docs: README, identification)
    assert "area 6 m x 4 m" in what
    cfg = load_scenario("excite").trajectory
    assert isinstance(cfg, ExciteConfig)
    v, a = cfg.peaks()
    assert v <= cfg.max_speed and a <= cfg.max_accel
    # The closed-form derivatives against finite differences.
    traj = Excite(cfg)
    out0, out1, out2 = [0.0] * 6, [0.0] * 6, [0.0] * 6
    h = 1e-5
    for t in (0.0, 3.3, 17.9):
        traj.eval_into(t - h, out0)
        traj.eval_into(t, out1)
        traj.eval_into(t + h, out2)
        for i in range(4):
            assert (out2[i] - out0[i]) / (2 * h) == pytest.approx(out1[i + 2], abs=1e-5)
        assert abs(out1[0] - cfg.x_c) <= cfg.half_width and abs(out1[1] - cfg.y_c) <= cfg.half_height
    fast = dict(kind="excite", x_c=0.0, y_c=0.0, half_width=3.0, half_height=2.0, omega=1.0)
    with pytest.raises(ConfigError, match="max_speed"):
        from wmr_rt.config.controller import trajectory_from_table

        trajectory_from_table(fast, "t.toml")


def test_excite_run_identifies_the_paper_robot(tmp_path: Path) -> None:
    sc = load_scenario("excite")
    path = tmp_path / "excite.mcap"
    run_lockstep(sc, duration=20.0, log_path=path)
    r = identify_log(path)
    assert not r.poor and np.allclose(r.theta, sc.theta_true, rtol=1e-3)


def test_a_payload_step_gives_the_two_parameter_sets_when_asked_for_the_two_stretches(tmp_path: Path) -> None:
    """+50 % payload (the plant's m, I, m_c d times 1.5) at t = 20 s of the excitation run: the stretch before gives
    theta, the stretch after (from 22 s: the filter's transient over) 1.5 theta; the whole run gives neither, and its
    standard errors say so (they are far larger than either stretch's)."""
    from hil.faults import FaultSpec

    sc = load_scenario("excite")
    truth = np.array(true_theta(sc))
    path = tmp_path / "payload.mcap"
    run_lockstep(sc, duration=40.0, log_path=path, faults=[FaultSpec(kind="payload", start=20.0, factor=1.5)])
    before = identify_log(path, t_end=20.0)
    after = identify_log(path, t_start=22.0)
    whole = identify_log(path)
    for r, k in ((before, 1.0), (after, 1.5)):
        rel = np.abs(np.array(r.theta) / (k * truth) - 1.0)
        assert rel[0] < 0.05 and rel[1] < 0.05 and rel[2] < 0.10, (k, r.theta)
        assert not r.poor and not r.unphysical
    assert np.abs(np.array(whole.theta) / truth - 1.0).max() > 0.05
    assert min(whole.stderr) > 100.0 * max(before.stderr + after.stderr)


def test_friction_terms_on_a_frictionless_robot_fit_zero_and_leave_theta(
    ideal_log: tuple[Path, tuple[float, float, float]], capsys: pytest.CaptureFixture[str]
) -> None:
    """``--friction`` on the ideal plant (no friction): the four coefficients fit zero within a few standard errors
    (and tiny), m, I, m_c d as without them; the report names seven parameters with their units."""
    path, truth = ideal_log
    r = identify_log(path, friction=True)
    assert r.params == ["m", "I", "m_c d", "f_v,R", "f_v,L", "f_c,R", "f_c,L"]
    assert len(r.theta) == len(r.stderr) == 7 and r.settings["friction"]
    assert np.allclose(r.theta[:3], truth, rtol=1e-3)
    fr = np.array(r.theta[3:])
    assert np.all(np.abs(fr) < 1e-3) and np.all(np.abs(fr) <= 6.0 * np.array(r.stderr[3:]) + 1e-6)
    assert not r.poor and not r.unphysical
    assert main(["identify", str(path), "--friction"]) == 0
    out = capsys.readouterr().out
    assert "f_c,L" in out and "N m s/rad" in out
    assert main(["identify", str(path), "--friction", "--coulomb-width", "0"]) == 2
    assert "coulomb_width" in capsys.readouterr().err


# --- the hardware profiles (issue 28): an identification run's log on each ------------------------------------


def test_variant_registers_a_changed_profile_for_a_run() -> None:
    from hil.profiles import HOVERBOARD, get_profile, variant
    from wmr_rt.config.loader import ConfigError

    v = variant("hoverboard", "hoverboard~test", plant={"scrub_torque": None}, motor={"cogging_torque": 0.0})
    assert get_profile("hoverboard~test") is v
    assert "scrub_torque" not in v.plant and v.plant["mu"] == HOVERBOARD.plant["mu"]
    assert v.motor is not None and v.motor.cogging_torque == 0.0
    assert HOVERBOARD.plant["scrub_torque"] == 0.8  # the built-in profile is untouched
    with pytest.raises(ConfigError, match="built-in"):
        variant("geared", "hoverboard")
    with pytest.raises(ConfigError, match="no such hardware profile"):
        get_profile("hoverboard~nothing")


def test_torque_scale_and_controller_theta() -> None:
    from hil.profiles import get_profile
    from tools.identify_profiles import controller_theta, plant_friction, torque_scale

    assert torque_scale(get_profile("ideal")) == 1.0
    assert torque_scale(get_profile("hoverboard")) == pytest.approx(1.10)  # Kt_true / Kt_cfg
    assert torque_scale(get_profile("geared")) == pytest.approx(1.05 * 0.9)  # and the gearbox's efficiency
    sc = load_scenario("geared-excite")
    assert np.allclose(np.array(controller_theta(sc)) * 1.05 * 0.9, true_theta(sc))
    fr = plant_friction(sc)
    assert fr["f_v"] == pytest.approx(0.02 / 0.945) and fr["scrub"] == pytest.approx(1.0 / 0.945)


def _profile_fit(name: str, tmp: pytest.TempPathFactory) -> tuple[object, np.ndarray, np.ndarray]:
    """A 40 s identification run (``NAME-excite``) on the profile, fitted with the profile's options."""
    from hil.profiles import get_profile
    from tools.identify_profiles import identify_options, truth_vector

    sc = load_scenario(f"{name}-excite")
    path = tmp.mktemp(f"identify-{name}") / f"{name}.mcap"
    run_lockstep(sc, duration=40.0, log_path=path)
    r = identify_log(path, t_start=2.0, **identify_options(get_profile(name)))
    return r, np.array(r.theta), np.array(truth_vector(sc, r.params))


@pytest.fixture(scope="module")
def geared_fit(tmp_path_factory: pytest.TempPathFactory) -> tuple[object, np.ndarray, np.ndarray]:
    return _profile_fit("geared", tmp_path_factory)


@pytest.fixture(scope="module")
def hoverboard_fit(tmp_path_factory: pytest.TempPathFactory) -> tuple[object, np.ndarray, np.ndarray]:
    return _profile_fit("hoverboard", tmp_path_factory)


def test_geared_identification_run_recovers_theta_and_friction(
    geared_fit: tuple[object, np.ndarray, np.ndarray],
) -> None:
    """The geared profile (optical encoders): theta in the controller's torque units (Kt_true/Kt_cfg and the
    gearbox's efficiency, tools.identify_profiles.torque_scale) within 5 % (m, I) and 10 % (m_c d); the friction
    terms within the stated bounds of the plant's equivalents; the standard errors consistent with the errors."""
    r, th, tr = geared_fit
    assert isinstance(r, Identification)
    assert r.params == ["m", "I", "m_c d", "f_v,R", "f_v,L", "f_c,R", "f_c,L", "T_s"]
    assert r.usable_fraction > 0.9 and not r.poor and not r.unphysical
    rel = th / tr - 1.0
    assert abs(rel[0]) < 0.05 and abs(rel[1]) < 0.05 and abs(rel[2]) < 0.10, rel[:3]
    # |error| <= 3 standard errors for theta (k = 3).
    assert np.all(np.abs(th[:3] - tr[:3]) <= 3.0 * np.array(r.stderr[:3])), (th[:3] - tr[:3]) / r.stderr[:3]
    # Friction: Coulomb (axle + tyre rolling resistance + half the caster's drag) within 15 %, viscous within 30 %
    # (a small term: 0.02 N m s/rad, 0.2 N m at the fastest wheel speed, beside 0.5 N m of Coulomb).
    assert np.all(np.abs(rel[5:7]) < 0.15), rel[5:7]
    assert np.all(np.abs(rel[3:5]) < 0.30), rel[3:5]
    # Scrub: T_s alone at the least; the caster's lateral drag (F_c x_c, Coulomb-like where x_c omega >> v) adds
    # up to F_c x_c on top, which the column also takes: T_s <= T_s_hat <= T_s + F_c x_c (controller units).
    fr = plant_friction_of("geared-excite")
    assert fr["scrub"] <= th[7] <= fr["scrub"] + fr["caster_drag"] * fr["caster_x"], (th[7], fr)


def test_hoverboard_identification_run_recovers_theta_through_its_halls(
    hoverboard_fit: tuple[object, np.ndarray, np.ndarray],
) -> None:
    """The hoverboard profile: its hall sensors (90 counts a turn through a 100 rad/s PLL) make v and omega noisy
    (0.09 rad/s, 0.016 m/s) and late. Least squares with noisy regressors is biased towards zero, and the friction
    and scrub columns' tanh terms are not linear in the noise (the plain fit: m -6 %, I -6 %, m_c d +63 %). With
    instrumental variables (the kinematic law's v_d, omega_d) and the friction columns from +-50 ms centred
    averages (decision D87), m and I come within 5 % and m_c d within 10 %, each within 3 standard errors."""
    r, th, tr = hoverboard_fit
    assert isinstance(r, Identification)
    assert r.settings["iv"] and r.settings["smooth"] == pytest.approx(0.05)
    assert r.usable_fraction > 0.9 and not r.poor and not r.unphysical
    rel = th / tr - 1.0
    assert abs(rel[0]) < 0.05 and abs(rel[1]) < 0.05 and abs(rel[2]) < 0.10, rel[:3]
    assert np.all(np.abs(th[:3] - tr[:3]) <= 3.0 * np.array(r.stderr[:3])), (th[:3] - tr[:3]) / r.stderr[:3]
    # Coulomb within 15 % of the plant's equivalent; scrub within [T_s, T_s + F_c x_c] as on the geared robot.
    assert np.all(np.abs(rel[5:7]) < 0.15), rel[5:7]
    fr = plant_friction_of("hoverboard-excite")
    assert fr["scrub"] <= th[7] <= fr["scrub"] + fr["caster_drag"] * fr["caster_x"], (th[7], fr)


def plant_friction_of(scenario: str) -> dict[str, float]:
    from tools.identify_profiles import plant_friction

    return plant_friction(load_scenario(scenario))


def test_scrub_and_lowpass_keep_the_ideal_fit_exact(
    ideal_log: tuple[Path, tuple[float, float, float]], capsys: pytest.CaptureFixture[str]
) -> None:
    """On the ideal plant (no scrub, exact velocities) the scrub term fits zero and the low-pass, a linear filter of
    both sides, leaves theta exact; a delay the log does not have is a model error the fit shows (m moves)."""
    path, truth = ideal_log
    r = identify_log(path, friction=True, scrub=True, lowpass=2.0)
    assert r.params[-1] == "T_s" and r.units[-1] == "N m" and r.settings["scrub"]
    assert np.allclose(r.theta[:3], truth, rtol=2e-3), r.theta
    assert abs(r.theta[7]) < 1e-3 and not r.poor and not r.unphysical
    late = identify_log(path, delay=0.05)
    assert abs(late.theta[0] / truth[0] - 1.0) > 0.01
    assert main(["identify", str(path), "--scrub", "--lowpass", "-1"]) == 2
    assert "lowpass" in capsys.readouterr().err
    assert main(["identify", str(path), "--delay", "nan"]) == 2
    assert "delay" in capsys.readouterr().err


def _report_frames(t: np.ndarray, node: int, motor_torque: np.ndarray) -> Frames:
    """Received Get_Torques frames (0x1C) of ``node`` at log times ``t``: Torque_Target = Torque_Estimate."""
    k = t.size
    data = np.zeros((k, 8), np.uint8)
    data[:] = np.column_stack([motor_torque, motor_torque]).astype("<f4").view(np.uint8).reshape(k, 8)
    return Frames(
        t=t,
        tx=np.zeros(k, bool),
        can_id=np.full(k, (node << 5) | 0x1C, np.uint32),
        dlc=np.full(k, 8, np.uint8),
        data=data,
        rtr=np.zeros(k, bool),
        channel=np.full(k, "can", object),
    )


def test_torque_reports_match_their_commands_across_chunks_and_flag_a_clamp() -> None:
    """The drives' reports (every 10 ms, two steps behind the commands, a chunk's frames running 0.1 s ahead of or
    behind its telemetry) are matched to the commands they report; where the right drive clamps (reports 0.2 N m at the
    motor while 0.3 was sent, 1.0-1.1 s) the steps around are flagged, and nowhere else."""
    h = 1e-3
    t = 100.0 + np.arange(3000) * h  # log times of the steps
    cmd = np.column_stack([3.0 + np.sin(t), -2.0 + np.cos(3 * t)])  # wheel N m
    wheels = WheelsConfig(
        right=WheelConfig(node_id=3, direction=1, torque_limit=1.0, gear_ratio=10.0),
        left=WheelConfig(node_id=4, direction=-1, torque_limit=1.0, gear_ratio=10.0),
    )
    rep_t = t[5::10] + 1e-4  # reports, each of the command two steps before it
    j = np.arange(5, 3000, 10) - 2
    motor_r = cmd[j, 0] / 10.0
    clamp = (rep_t > 101.0) & (rep_t < 101.1)
    motor_r[clamp] = np.minimum(motor_r[clamp], 0.2)  # 0.3 sent there: the drive applies 0.2
    motor_l = -cmd[j, 1] / 10.0
    rep = _TorqueReports(wheels, 0)
    chunks = [(0, 1000), (1000, 2000), (2000, 3000)]
    out_r, off_all = [], []
    held: tuple[int, int] | None = None
    # The chunks' frames: the first's run 0.1 s ahead of its telemetry, the second's end 0.1 s behind its own (the
    # recorder writes frames and telemetry in separate blocks).
    cuts = [-np.inf, t[999] + 0.1, t[1999] - 0.1, np.inf]
    for c, (a, b) in enumerate(chunks):
        sel = (rep_t >= cuts[c]) & (rep_t < cuts[c + 1])
        fr = Frames.concat([_report_frames(rep_t[sel], 3, motor_r[sel]), _report_frames(rep_t[sel], 4, motor_l[sel])])
        rep.add(fr, t[a:b], cmd[a:b])
        if held is not None:  # one chunk late, as identify_log walks them
            r, _l, stale, off = rep.at(t[held[0] : held[1]], cmd[held[0] : held[1]])
            out_r.append(r)
            off_all.append(off)
            assert not stale[20:].any()
        held = (a, b)
    assert held is not None
    r, _l, _stale, off = rep.at(t[held[0] : held[1]], cmd[held[0] : held[1]])
    out_r.append(r)
    off_all.append(off)
    flagged = np.concatenate(off_all)
    tt = t[: flagged.size] - 100.0
    assert rep.lag == [2, 2]  # each report is of the command two steps before the last step before it
    assert flagged[(tt > 1.01) & (tt < 1.09)].all()
    assert not flagged[(tt < 0.98) | (tt > 1.12)].any()
    assert rep.departed == [int(clamp.sum()), 0] and rep.count == [300, 300]
    # Torque_Target: the command plus the reports' difference, exact away from the clamp.
    applied = np.concatenate(out_r)
    assert np.allclose(applied[~flagged][20:], cmd[: flagged.size, 0][~flagged][20:], atol=1e-6)


def test_slip_is_flagged_where_the_plant_slips_and_left_out(tmp_path: Path) -> None:
    """The geared robot on a slippery floor (mu = 0.3: the plant's wheels slip in 5 % of the steps after the start):
    the slip flags (wheel speeds off the kinematic law's setpoints by more than 0.2 m/s at the tyres) catch 95 % of
    the steps the plant slips in, and what they flag lies within 0.3 s of a slip (the wheel spinning back); identify
    leaves them out and counts them. The healthy geared run flags none (test above: its fixture)."""
    from dataclasses import replace

    from hil.profiles import get_profile, variant
    from tools.identify_profiles import identify_options, truth_vector

    variant("geared", "geared~mu0.3", plant={"mu": 0.3})
    sc = replace(load_scenario("geared-excite"), profile="geared~mu0.3")
    path = tmp_path / "slip.mcap"
    truth: list[bool] = []
    run_lockstep(
        sc,
        duration=30.0,
        log_path=path,
        on_tick=lambda t, emu, loop: truth.append(bool(emu.plant.slipping_right or emu.plant.slipping_left)),
    )
    t_all, flags_all = _slip_flags_of(path)
    n = min(len(truth), t_all.size)
    slipping = np.array(truth[:n])
    t, flags = t_all[:n], flags_all[:n]
    after = t >= 2.0
    assert (slipping & after).sum() > 500  # the floor does make it slip
    assert (flags & slipping & after).sum() >= 0.95 * (slipping & after).sum()
    near = np.convolve(slipping, np.ones(601), mode="same") > 0  # within 0.3 s of a slipping step
    assert (flags & near & after).sum() >= 0.98 * (flags & after).sum()
    r = identify_log(path, t_start=2.0, **identify_options(get_profile("geared")))
    assert r.excluded["slip"] >= (flags & after).sum() - r.excluded["status"]
    fit = np.array(r.theta[:3]) / np.array(truth_vector(sc, r.params)[:3]) - 1.0
    assert np.all(np.abs(fit) < [0.05, 0.05, 0.15]), fit


def test_a_hybrid_log_identifies_from_the_drives_torques(tmp_path: Path) -> None:
    # kind = "hybrid" (D84) records the torques its drives report, as kind "velocity" does: the line says so (it
    # called them "the torques commanded" before identify knew the kind), none of the steps is taken for a
    # saturated command, and theta comes out of the drives' torques.
    sc = load_scenario("paper-hybrid")
    path = tmp_path / "hybrid.mcap"
    run_lockstep(sc, duration=4.0, log_path=path)
    res = identify_log(path)
    assert res.excluded["saturation"] == 0
    assert res.usable > 0.8 * res.steps
    assert res.torque_source.startswith("the drives' torques as the loop recorded them")
    theta = np.array(res.theta[:3])
    truth = np.array(true_theta(sc))
    assert np.all(np.abs(theta / truth - 1.0) < 0.1), (theta, truth)
