"""``wmr-rt bank``: theta from the robot's physical parameters, the spreads, the file it writes, its check."""

from __future__ import annotations

import csv
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil import bank, metrics
from hil.cli.bank import dumps_toml
from hil.scenario import load_scenario, load_scenario_data
from hil.simulator import simulate
from wmr_rt.cli.main import main
from wmr_rt.config.controller import ModelBankConfig
from wmr_rt.config.loader import ConfigError, build, read_toml
from wmr_rt.config.robot import load_robot_config

ROOT = Path(__file__).parent.parent
PAPER = ROOT / "configs" / "bank-paper.toml"
HEAVY = ROOT / "configs" / "bank-heavy.toml"
SHORT = ["--points", "2", "--initial", "0.5", "--step-at", "0.5", "--window", "0.5", "--jobs", "1"]


def spec_with(path: Path, edit: Any) -> bank.RobotSpec:
    data = read_toml(path)
    edit(data)
    return bank.robot_spec_from_dict(data, path.name)


# --- theta from Table 1 -------------------------------------------------------------------------------------------


def test_theta_of_the_paper_robot_by_hand() -> None:
    spec = bank.load_robot_spec(PAPER)
    # m = m_c + 2 m_w = 36 + 2; I = I_c + 2 I_m + m_c d^2 + 2 m_w b^2 = 15.625 + 0.005 + 3.24 + 1.125; m_c d = 10.8
    np.testing.assert_allclose(spec.theta_nominal, (38.0, 19.995, 10.8), rtol=0, atol=1e-12)
    np.testing.assert_allclose(bank.theta_at(spec, {}), (38.0, 19.995, 10.8), rtol=0, atol=1e-12)
    # The paper's end models from the range of configs/bank-paper.toml: 27 kg, d = 0.18519 m, I_c = 8.94407:
    # I = 8.94407 + 0.005 + 27 * 0.18519^2 + 1.125 = 11.0000440747, m_c d = 27 * 0.18519 = 5.00013.
    lo = bank.theta_at(spec, {"m_c": 27.0, "d": 0.18519, "I_c": 8.94407})
    np.testing.assert_allclose(lo, (29.0, 11.0000440747, 5.00013), rtol=0, atol=1e-9)


def test_a_payload_adds_by_the_parallel_axis_theorem() -> None:
    spec = bank.load_robot_spec(PAPER)
    # 10 kg, 0.5 m ahead of P0, 0.2 kg m^2 about itself: m = 48, m_c d = 10.8 + 10 * 0.5 = 15.8,
    # I = 19.995 + 0.2 + 10 * 0.5^2 = 22.695 (about P0, as I of (9) is).
    vals = {"mass": 10.0, "offset": 0.5, "inertia": 0.2}
    np.testing.assert_allclose(bank.theta_at(spec, vals), (48.0, 22.695, 15.8), rtol=0, atol=1e-12)
    p = bank.loaded_platform(spec, vals)
    assert p.m_c == 46.0 and p.d == pytest.approx(15.8 / 46.0)
    # The loaded platform's own inertia about its new centre of mass: both bodies' own plus m times distance^2.
    d_new = 15.8 / 46.0
    assert p.I_c == pytest.approx(15.625 + 36.0 * (0.3 - d_new) ** 2 + 0.2 + 10.0 * (0.5 - d_new) ** 2)
    assert (p.m_w, p.I_m, p.I_w) == (1.0, 0.0025, 0.005)


def test_heavy_robot_by_hand() -> None:
    spec = bank.load_robot_spec(HEAVY)
    # 120 + 8 = 128 kg; I = 60 + 0.08 + 120 * 0.04 + 8 * 1 = 72.88; m_c d = 24
    np.testing.assert_allclose(spec.theta_nominal, (128.0, 72.88, 24.0), rtol=0, atol=1e-12)
    # 80 kg, 0.4 m behind, 5 kg m^2: m = 208, m_c d = 24 - 32 = -8, I = 72.88 + 5 + 80 * 0.16 = 90.68
    heavy_rear = bank.theta_at(spec, {"mass": 80.0, "offset": -0.4, "inertia": 5.0})
    np.testing.assert_allclose(heavy_rear, (208.0, 90.68, -8.0), rtol=0, atol=1e-12)
    assert spec.single == spec.theta_nominal  # no [bank] single: the robot as built


# --- the spreads --------------------------------------------------------------------------------------------------


def test_line_spread_is_the_papers_bank() -> None:
    spec = bank.load_robot_spec(PAPER)
    models = bank.make_bank(spec, "line")
    assert models == [tuple(th) for th in load_scenario("paper-multi").controller.bank.models]
    # Unrounded, within the rounding of the paper's integers.
    raw = bank.make_bank(spec, "line", digits=9)
    np.testing.assert_allclose(raw, models, rtol=0, atol=5e-4)
    assert spec.single == tuple(load_scenario("paper-single").controller.bank.models[0])


@pytest.mark.parametrize("path", [PAPER, HEAVY])
def test_grid_covers_the_set_within_half_a_cell(path: Path) -> None:
    spec = bank.load_robot_spec(path)
    n = spec.bank.models
    counts = bank.grid_counts(spec, n)
    assert 1 <= np.prod(counts) <= n
    models = bank.make_bank(spec, "grid", digits=12)
    assert len(models) == int(np.prod(counts))
    # Every robot of the box is within half a cell (per quantity) of a node: the centre of its cell is a model.
    unc = bank.uncertain_axes(spec)
    rng = np.random.default_rng(7)
    nodes = np.array(models)
    for _ in range(200):
        u = rng.random(len(unc))
        centre = {}
        for a, x, c in zip(unc, u, counts, strict=True):
            j = min(int(x * c), c - 1)
            assert abs(x - (j + 0.5) / c) <= 0.5 / c + 1e-12
            centre[a.key] = a.lo + (j + 0.5) / c * (a.hi - a.lo)
        th = np.array(bank.theta_at(spec, centre))
        assert np.abs(nodes - th).max(axis=1).min() < 1e-9
    # And in theta: the grid covers the set more closely than the line, and cover more closely than both.
    line = bank.coverage(spec, bank.make_bank(spec, "line"))
    grid = bank.coverage(spec, models)
    cover = bank.coverage(spec, bank.make_bank(spec, "cover"))
    assert grid < line
    assert cover <= grid


def test_covering_radius_is_the_farthest_robot() -> None:
    spec = bank.load_robot_spec(HEAVY)
    empty = spec.theta_nominal
    # One model at the empty robot: the farthest robot is a whole span away in m (and in m_c d).
    assert bank.coverage(spec, [empty]) == pytest.approx(1.0)
    # The dense set itself covers itself.
    assert bank.coverage(spec, [tuple(th) for th in bank._dense(spec)]) == 0.0


def test_cover_starts_at_the_all_low_corner_and_more_models_cover_closer() -> None:
    spec = bank.load_robot_spec(HEAVY)
    radii = []
    for n in (3, 10):
        models = bank.make_bank(spec, "cover", n)
        assert len(models) == n and len(set(models)) == n
        assert models[0] == bank.round_models([spec.theta_nominal], 3)[0]
        radii.append(bank.coverage(spec, models))
    assert radii == sorted(radii, reverse=True) and radii[-1] < radii[0]


def test_banks_are_deterministic_and_rounded() -> None:
    spec = bank.load_robot_spec(HEAVY)
    for spread in bank.SPREADS:
        a = bank.make_bank(spec, spread, digits=2)
        assert a == bank.make_bank(spec, spread, digits=2)
        assert all(round(x, 2) == x for th in a for x in th)
        ModelBankConfig(models=tuple(a)).validate("test")


def test_check_points_dedupe_and_seed() -> None:
    spec = bank.load_robot_spec(HEAVY)
    pts = bank.check_points(spec, 5, random=3, seed=4)
    labels = [p[0] for p in pts]
    # The empty robot is nominal, diag 0.00 and cross 0.00 (no payload: its offset does not matter): listed once.
    assert labels[0] == "nominal" and "diag 0.00" not in labels and "cross 0.00" not in labels
    assert "diag 1.00" in labels and "cross 1.00" in labels and labels[-3:] == ["rand 01", "rand 02", "rand 03"]
    cross = dict(pts)["cross 1.00"]
    assert cross == {"mass": 80.0, "offset": -0.4, "inertia": 0.0}
    assert pts == bank.check_points(spec, 5, random=3, seed=4)
    assert pts != bank.check_points(spec, 5, random=3, seed=5)


# --- the command --------------------------------------------------------------------------------------------------


def test_bank_writes_a_scenario_that_wmr_rt_sim_runs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "heavy.toml"
    assert main(["bank", "--robot", str(HEAVY), "--spread", "grid", "-o", str(out)]) == 0
    sc = load_scenario(str(out))
    assert sc.controller.bank.models == tuple(bank.make_bank(bank.load_robot_spec(HEAVY), "grid"))
    assert (sc.robot.r, sc.robot.b, sc.robot.a) == (0.2, 1.0, 0.4)
    assert sc.theta_true == pytest.approx((128.0, 72.88, 24.0))
    assert sc.trajectory == load_scenario("paper-multi").trajectory
    assert out.read_text().startswith("# Written by wmr-rt bank")
    capsys.readouterr()
    assert main(["sim", str(out), "--duration", "0.5", "--no-progress"]) == 0
    assert "heavy-grid" in capsys.readouterr().out


def test_bank_into_a_robot_configuration(tmp_path: Path) -> None:
    out = tmp_path / "robot.toml"
    base = ROOT / "configs" / "robot.toml"
    assert main(["bank", "--robot", str(PAPER), "--spread", "cover", "--base", str(base), "-o", str(out)]) == 0
    cfg = load_robot_config(out)
    assert cfg.controller.bank.models == tuple(bank.make_bank(bank.load_robot_spec(PAPER), "cover"))
    # Everything else is the base's.
    assert cfg.wheels == load_robot_config(base).wheels and cfg.bus == load_robot_config(base).bus
    assert "plant" not in tomllib.loads(out.read_text())


def test_fragment_is_the_bank_table(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bank", "--robot", str(PAPER), "--spread", "line", "--fragment"]) == 0
    text = capsys.readouterr().out
    table = tomllib.loads(text)["controller"]["bank"]
    cfg = build(ModelBankConfig, table, "fragment", "controller.bank")
    assert cfg.models == load_scenario("paper-multi").controller.bank.models and cfg.initial_active == 1
    assert "[controller.bank]" in text and "covering radius" in text


@pytest.mark.parametrize("name", ["paper-multi", "paper-single", "circle", "line"])
def test_toml_writer_round_trips(name: str) -> None:
    data = load_scenario_data(name)
    assert tomllib.loads(dumps_toml(data, ["a comment"])) == data
    cfg = read_toml(ROOT / "configs" / "robot.toml")
    assert tomllib.loads(dumps_toml(cfg)) == cfg
    odd = {
        "a b": 'x"\\\n\x7f',
        "t": {"u": [], "v": {}},
        "f": [{"kind": "drop", "m": [[1, 2], [3]], "x": {"m": [[1.5]]}}],
        "e": 1e-300,
    }
    assert tomllib.loads(dumps_toml(odd)) == odd


def test_paper_bank_reproduces_paper_multi(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "paper-line.toml"
    assert main(["bank", "--robot", str(PAPER), "--spread", "line", "-o", str(out)]) == 0
    capsys.readouterr()

    def figures(scenario: str) -> list[str]:
        assert main(["sim", scenario, "--duration", "5", "--no-progress"]) == 0
        rows = capsys.readouterr().out.splitlines()[2:]
        return [r for r in rows if not r.startswith("wall time")]

    assert figures(str(out)) == figures("paper-multi")


def test_check_table_matches_the_paper_runs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "check.csv"
    args = ["bank", "--robot", str(PAPER), "--spread", "line", "--check", "--csv", str(out)]
    assert main([*args, "--points", "1", "--initial", "5", "--step-at", "1", "--window", "1", "--jobs", "1"]) == 0
    table = capsys.readouterr().out
    assert "single" in table and "line" in table and "worst" in table and "mean" in table
    with out.open() as fh:
        rows = list(csv.DictReader(fh))
    nominal = rows[0]
    assert nominal["robot"] == "nominal"
    for name, col in (("paper-multi", "line"), ("paper-single", "single")):
        m = metrics.compute(simulate(load_scenario(name), duration=5.0))
        assert float(nominal[f"{col}_initial_rms_h"]) == m.rms_h_0_5
        assert f"{m.rms_h_0_5:.3e}" in table.splitlines()[5]


def test_check_in_parallel_equals_in_series(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    base = ["bank", "--robot", str(HEAVY), "--compare", "line,cover", *SHORT]
    assert main([*base, "--csv", str(a)]) == 0
    assert main([*base[:-2], "--jobs", "2", "--csv", str(b)]) == 0
    assert a.read_text() == b.read_text()
    header = a.read_text().splitlines()[0].split(",")
    assert header[:4] == ["robot", "mass", "offset", "inertia"]
    assert "cover_step_rms_h" in header and "single_initial_iae2" in header
    capsys.readouterr()


# --- bad input: one line, exit 2 ----------------------------------------------------------------------------------


def _write(tmp_path: Path, edit: Any, base: Path = PAPER) -> Path:
    data = read_toml(base)
    edit(data)
    p = tmp_path / "robot.toml"
    p.write_text(dumps_toml(data))
    return p


@pytest.mark.parametrize(
    ("edit", "needle"),
    [
        (lambda d: d["plant"].pop("m_c"), "[plant] missing key 'm_c'"),
        (lambda d: d["uncertainty"].update(d=[0.4, 0.2]), "[uncertainty] d: the range [lo, hi] needs lo <= hi"),
        (lambda d: d["uncertainty"].update(m_c=[40.0, 50.0]), "[uncertainty] m_c: the range [40.0, 50.0] must contain"),
        (lambda d: d["uncertainty"].update(I_c=[1.0, 2.0, 3.0]), "[uncertainty] I_c: expected 2 entries"),
        (lambda d: d["uncertainty"].update(mass=[1.0, 2.0]), "[uncertainty] unknown key 'mass'"),
        (lambda d: d.update(payload={"mass": [-1.0, 2.0]}), "[payload] mass: must be in [0, 10000] kg, got -1.0"),
        (lambda d: d.update(payload={"offset": 0.2}), "[payload] missing key 'mass'"),
        (lambda d: d.update(payload={"mass": 5.0, "offset": "front"}), "[payload] offset: expected an array"),
        (lambda d: d["bank"].update(single=[0.0, 1.0, 1.0]), "[bank] single: entry 0 (m): must be in (0, 10000]"),
        (lambda d: d["bank"].update(models=0), "[bank] models: must be in [1, 64]"),
        (lambda d: d.pop("uncertainty"), "no uncertain quantity"),
        (lambda d: d.update(extra=1), "unknown key 'extra'"),
        (lambda d: d.pop("robot"), "missing table [robot]"),
    ],
)
def test_bad_robot_file_is_one_line_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], edit: Any, needle: str
) -> None:
    p = _write(tmp_path, edit)
    assert main(["bank", "--robot", str(p)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("wmr-rt: error: ") and err.count("\n") == 1
    assert needle in err, err


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--robot", "nosuch.toml"], "nosuch.toml: no such file"),
        (["--robot", str(PAPER), "--spread", "random"], "argument --spread: invalid choice"),
        (["--robot", str(PAPER), "--models", "0"], "number of models must be in 1..64"),
        (["--robot", str(PAPER), "--compare", "line,zigzag"], "unknown spread 'zigzag'"),
        (["--robot", str(PAPER), "--base", "nosuch"], "nosuch: no such scenario"),
        (["--robot", str(PAPER), "--window", "-1"], "argument --window"),
        (["--robot", str(HEAVY), "--base", str(ROOT / "configs" / "robot.toml")], "outside the projection box"),
        (["--robot", str(PAPER), "-o", "/dev/full/x.toml"], "output file /dev/full/x.toml"),
    ],
)
def test_bad_arguments_are_one_line_exit_2(capsys: pytest.CaptureFixture[str], args: list[str], needle: str) -> None:
    try:
        code = main(["bank", *args])
    except SystemExit as exc:  # argparse's own errors
        code = int(exc.code or 0)
    assert code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "error: " in err
    assert needle in err, err


def test_spec_errors_name_the_file() -> None:
    with pytest.raises(ConfigError, match=r"^bank-paper\.toml: \[payload\] inertia"):
        spec_with(PAPER, lambda d: d.update(payload={"mass": 1.0, "inertia": -1.0}))
