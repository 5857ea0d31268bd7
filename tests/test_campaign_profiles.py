"""The comparisons on the hardware profiles (issue 24 item 6, decision D79): ``--profile`` and the ``profile`` keys
of ``wmr-rt campaign``, ``--profile`` of ``tools.tune_baseline``, the controller variants of each profile's scenario
(``hil/scenarios/<profile>-<kind>.toml``) and their merge into the profile's robot config."""

from __future__ import annotations

import contextlib
import csv
import io
import math
from pathlib import Path
from typing import Any

import pytest

from hil.campaign.spec import load_spec, plan, spec_from_dict
from hil.cli.campaign import main
from hil.scenario import load_scenario, load_scenario_data, scenario_from_dict
from tools import tune_baseline
from wmr_rt.config.loader import ConfigError, read_toml
from wmr_rt.config.robot import load_robot_config

ROOT = Path(__file__).resolve().parent.parent
REAL = ("hoverboard", "geared")
VARIANTS = {"velocity": "velocity", "fixed": "fixed", "adaptive": "adaptive", "multi": "adaptive"}


@pytest.mark.parametrize("profile", REAL)
@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_the_variants_load_and_reference_their_profile(profile: str, variant: str) -> None:
    """Each variant is the profile's robot (its config's geometry, wheels, path and start, its scenario's truth)
    with only its own [controller] keys changed."""
    sc = load_scenario(f"{profile}-{variant}")
    base = load_scenario(profile)
    cfg = load_robot_config(ROOT / "configs" / f"{profile}.toml")
    assert sc.profile == profile
    assert read_toml(ROOT / "hil" / "scenarios" / f"{profile}-{variant}.toml")["robot_config"].endswith(
        f"configs/{profile}.toml"
    )
    assert (sc.robot, sc.wheels, sc.trajectory, sc.initial) == (cfg.robot, cfg.wheels, cfg.trajectory, cfg.initial)
    assert sc.plant == base.plant and sc.sim == base.sim
    c = sc.controller
    assert c.kind == VARIANTS[variant]
    assert c.period == cfg.controller.period and c.kinematic == cfg.controller.kinematic
    assert c.switching == cfg.controller.switching and c.projection == cfg.controller.projection
    if variant == "velocity":
        assert c.velocity.vel_gain > 0.0 and c.velocity.vel_limit > 0.0
    else:
        assert c.dynamic.alpha == cfg.controller.dynamic.alpha  # kept from the config: not in the variant
        single = variant in ("fixed", "adaptive")
        assert len(c.bank.models) == (1 if single else len(cfg.controller.bank.models))
        # One model: the ten-model bank's initial one, the estimate the multi-model law starts from.
        assert c.bank.models[0] == cfg.controller.bank.models[cfg.controller.bank.initial_active - 1]
        if variant == "fixed":
            assert c.dynamic.Gamma == (0.0, 0.0, 0.0)
        else:  # Gamma is the kind's pick of tools.tune_baseline --second (issue 27): the config's, scaled
            (scale,) = {g / g0 for g, g0 in zip(c.dynamic.Gamma, cfg.controller.dynamic.Gamma, strict=True)}
            assert scale in (1.0 / 16.0, 0.25, 1.0, 4.0, 16.0)
    # The multi-model law's K_v and lambda: the adaptive kind's pick (D79; issue 27's retuning came out the same on
    # geared and was not applied on hoverboard).
    if variant == "multi":
        dyn, one = c.dynamic, load_scenario(f"{profile}-adaptive").controller.dynamic
        assert (dyn.K_v, dyn.lam) == (one.K_v, one.lam)


def test_a_scenarios_controller_merges_into_its_robot_configs_by_sub_table(tmp_path: Path) -> None:
    cfg = ROOT / "configs" / "hoverboard.toml"
    (tmp_path / "v.toml").write_text(
        f'robot_config = "{cfg}"\nprofile = "hoverboard"\n'
        "[plant]\nm_c = 21.0\nm_w = 3.5\nI_c = 0.7\nI_w = 0.012\nI_m = 0.006\nd = 0.06\n"
        "[sim]\nduration = 5.0\n"
        '[controller]\nkind = "fixed"\n[controller.dynamic]\nK_v = [3.0, 4.0]\nGamma = [0.0, 0.0, 0.0]\n'
        "[controller.bank]\nmodels = [[30.0, 1.0, 1.0]]\n"
    )
    data = load_scenario_data(str(tmp_path / "v.toml"))
    own = read_toml(cfg)["controller"]
    dyn = data["controller"]["dynamic"]
    assert dyn["K_v"] == [3.0, 4.0] and dyn["lam"] == own["dynamic"]["lam"] and dyn["alpha"] == own["dynamic"]["alpha"]
    assert data["controller"]["bank"] == {"models": [[30.0, 1.0, 1.0]], "initial_active": own["bank"]["initial_active"]}
    assert data["controller"]["kinematic"] == own["kinematic"] and data["controller"]["period"] == own["period"]
    sc = scenario_from_dict(data, "v.toml")
    assert sc.controller.kind == "fixed" and sc.controller.dynamic.K_v == (3.0, 4.0)
    # Without a robot_config the scenario's [controller] is all there is (unchanged behaviour).
    assert (
        load_scenario_data("paper-fixed")["controller"]
        == read_toml(ROOT / "hil/scenarios/paper-fixed.toml")["controller"]
    )


def _one_line_exit_2(argv: list[str], fn: Any = main) -> str:
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            code = fn(argv)
        except SystemExit as exc:
            code = exc.code
    assert code == 2
    lines = err.getvalue().strip().splitlines()
    assert len(lines) == 1, lines
    return lines[0]


def test_a_bad_profile_is_one_line_exit_2(tmp_path: Path) -> None:
    line = _one_line_exit_2([str(ROOT / "hil/campaigns/hoverboard-comparison.toml"), "--profile", "moon"])
    assert "--profile" in line and "'moon'" in line
    line = _one_line_exit_2(["--profile", "moon"], tune_baseline.main)
    assert "--profile" in line and "'moon'" in line
    spec = tmp_path / "s.toml"
    spec.write_text('profile = "moon"\ncontrollers = ["paper-multi"]\n[[scenarios]]\nname = "x"\n')
    line = _one_line_exit_2([str(spec)])
    assert "profile" in line and "'moon'" in line and "s.toml" in line
    spec.write_text(
        'controllers = [{ name = "c", scenario = "paper-multi", profile = "mars" }]\n[[scenarios]]\nname = "x"\n'
    )
    line = _one_line_exit_2([str(spec)])
    assert "controllers.c" in line and "'mars'" in line
    # A profile with a scenario whose [emulator] has its own encoder: refused before any run, in one line.
    line = _one_line_exit_2([str(ROOT / "hil/campaigns/comparison.toml"), "--profile", "hoverboard", "--dry-run"])
    assert "own [emulator] encoder model" in line


def test_the_profile_of_a_run_the_command_line_wins(tmp_path: Path) -> None:
    data: dict[str, Any] = {
        "profile": "geared",
        "duration": 2.0,
        "controllers": [{"name": "a", "scenario": "paper-multi", "profile": "hoverboard"}, "paper-single"],
        "scenarios": [{"name": "x"}],
    }
    spec = spec_from_dict(data, str(tmp_path / "s.toml"))
    assert [r.data["profile"] for r in plan(spec)] == ["hoverboard", "geared"]
    assert [r.data["profile"] for r in plan(spec, profile="ideal")] == ["ideal", "ideal"]
    assert [r.scenario_object().profile for r in plan(spec, profile="hoverboard")] == ["hoverboard", "hoverboard"]
    assert {r.data["profile"] for r in plan(load_spec(ROOT / "hil/campaigns/hoverboard-comparison.toml"))} == {
        "hoverboard"
    }
    with pytest.raises(ConfigError, match="--profile: no such hardware profile 'moon'"):
        plan(spec, profile="moon")


def _campaign(tmp_path: Path, text: str, *argv: str) -> list[dict[str, str]]:
    spec = tmp_path / "spec.toml"
    spec.write_text(text)
    out = tmp_path / "runs.csv"
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        code = main([str(spec), "--workers", "1", "--no-progress", "--csv", str(out), *argv])
    assert code == 0
    with out.open() as f:
        return list(csv.DictReader(f))


def test_profile_reaches_the_runs(tmp_path: Path) -> None:
    """``--profile hoverboard`` puts the paper's robot on the hub motors: its initial transient asks far more than
    their 5 N m (saturated), which the ideal drives give it (no saturation); the drives' own figures are measured."""
    text = 'duration = 1.0\ncontrollers = ["paper-multi"]\n[[scenarios]]\nname = "nominal"\n'
    (ideal,) = _campaign(tmp_path, text)
    (hover,) = _campaign(tmp_path, text, "--profile", "hoverboard")
    assert ideal["profile"] == "ideal" and hover["profile"] == "hoverboard"
    assert float(ideal["saturated_ticks"]) == 0.0 and math.isnan(float(ideal["energy_drive"]))
    assert float(hover["saturated_ticks"]) > 200  # of 1001 ticks (412 measured)
    assert float(hover["energy_drive"]) > 0.0 and float(hover["drive_limit_time"]) > 0.2


def test_a_short_campaign_on_a_profile_runs_end_to_end(tmp_path: Path) -> None:
    """The profile's variants through the engine: both complete; in velocity mode on firmware 0.5 the robot is told
    no torques (its record's energy is 0), the drives' motors' energy is measured all the same."""
    text = (
        'profile = "hoverboard"\nduration = 2.0\ncontrollers = ["hoverboard-velocity", "hoverboard-fixed"]\n'
        '[[scenarios]]\nname = "nominal"\n'
    )
    rows = _campaign(tmp_path, text)
    assert [(r["controller"], r["result"], r["profile"]) for r in rows] == [
        ("hoverboard-velocity", "completed", "hoverboard"),
        ("hoverboard-fixed", "completed", "hoverboard"),
    ]
    vel, fixed = rows
    assert float(vel["energy"]) == 0.0 and float(vel["energy_drive"]) > 0.0
    assert float(fixed["energy"]) > 0.0 and float(fixed["energy_drive"]) > 0.0
    assert float(rows[0]["t_end"]) == pytest.approx(2.0)


@pytest.mark.parametrize("kind", tune_baseline.KINDS)
def test_tune_baseline_on_a_profile(kind: str) -> None:
    """The procedure runs on the profile's drives (the velocity loop's step at the profile's drive rate), from the
    vendor's saved gains for the velocity kind, and the friction's offset does not keep the P-only step from
    settling (decision D79)."""
    name = tune_baseline.scenario_for(kind, "hoverboard")
    assert name == f"hoverboard-{kind}" and tune_baseline.scenario_for(kind, None) == tune_baseline.SCENARIOS[kind]
    sc = tune_baseline.load(name)
    assert sc.profile == "hoverboard"
    if kind == "velocity":
        assert tune_baseline.default_gains(kind, sc) == pytest.approx((0.02 * 8.27 / 16.0 * 90, 0.1 * 8.27 / 16.0 * 90))
    steps = tune_baseline.Steps(0.3, 3.0, 1.0)
    proc = tune_baseline.procedure(kind, sc, steps)
    assert proc.p > tune_baseline.default_gains(kind, sc)[0]
    assert math.isfinite(proc.settling_time) and proc.i > 0.0
    # P-only on the hub motors settles with an offset (friction / P), not to zero.
    fwd, turn = tune_baseline.step_tests(kind, sc, proc.p, steps=steps)
    assert math.isinf(max(fwd.settling_time, turn.settling_time))
