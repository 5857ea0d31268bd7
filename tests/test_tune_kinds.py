"""tools.tune_baseline for issue 27's kinds: the hybrid's velocity PI and Gamma, the friction kinds' K_v, lambda and
Gamma_f, the second grid (Gamma, Gamma_f or law (17)'s k), the pick's tie rule (lower torque energy within 1 %),
and a small grid of real lockstep runs on ``geared`` whose pick and table are checked against the runs."""

from __future__ import annotations

import contextlib
import io
import math

import pytest

from tools import tune_baseline as tb


def _score(label: str, rms: float, energy: float, result: str = "completed") -> tb.Score:
    return tb.Score("adaptive", 1.0, 1.0, label, 0.1, rms, result, energy)


def test_the_pick_breaks_a_tie_by_the_lower_energy() -> None:
    a = _score("a", 2.000e-3, 300.0)
    b = _score("b", 2.019e-3, 100.0)  # within 1 % of a: less energy wins
    c = _score("c", 2.021e-3, 10.0)  # beyond 1 %: never, however little energy
    assert tb.pick([a, b, c]) is b
    assert tb.pick([a, c]) is a
    assert tb.pick([a, b, c], tie=0.0) is a
    # a failed run is out however little energy; energies all NaN (the ideal profile): the lowest RMS alone
    assert tb.pick([a, _score("x", 1e-3, 1.0, "stopped")]) is a
    assert tb.pick([_score("n", 3e-3, math.nan), _score("m", 2.99e-3, math.nan)]).label == "m"
    with pytest.raises(ValueError, match="no grid point"):
        tb.pick([_score("x", 1e-3, 1.0, "stopped")])


def test_the_second_gain_of_each_kind() -> None:
    assert {k: tb.second_gain(k) for k in tb.ALL_KINDS} == {
        "velocity": "kinematic",
        "fixed": "kinematic",
        "adaptive": "gamma",
        "multi": "gamma",
        "hybrid": "gamma",
        "adaptive-friction": "gamma_f",
        "multi-friction": "gamma_f",
        "hybrid-friction": "gamma_f",
    }
    fric = tb.load("geared-adaptive-friction")
    g = fric.controller.dynamic.Gamma
    assert tb.with_second("adaptive-friction", fric, 4.0).controller.dynamic.Gamma == pytest.approx(
        (*g[:3], *(4.0 * x for x in g[3:]))
    )
    hyb = tb.load("geared-hybrid")
    assert tb.with_second("hybrid", hyb, 0.25).controller.dynamic.Gamma == pytest.approx(
        tuple(0.25 * x for x in hyb.controller.dynamic.Gamma)
    )
    vel = tb.load("geared-velocity")
    kin = tb.with_second("velocity", vel, 2.0).controller.kinematic
    assert (kin.k_x, kin.k_y, kin.l_x) == (2.0 * vel.controller.kinematic.k_x, 2.0 * vel.controller.kinematic.k_y, 1.0)
    assert tb.with_second("velocity", vel, 1.0) is vel
    with pytest.raises(ValueError, match="no friction entries"):
        tb.with_second("adaptive-friction", hyb, 2.0)
    # the hybrids' (P, I) are the drives' velocity PI: the velocity kind's start, the vendor's saved gains
    assert tb.default_gains("hybrid", hyb) == tb.default_gains("velocity", vel) == (0.16, 0.32)
    assert tb.with_gains("hybrid", hyb, 0.5, 7.0).controller.velocity.vel_gain == 0.5


def test_a_kind_without_a_scenario_needs_a_profile() -> None:
    err = io.StringIO()
    with (
        contextlib.redirect_stderr(err),
        contextlib.redirect_stdout(io.StringIO()),
        pytest.raises(SystemExit) as exc,
    ):
        tb.main(["--kinds", "hybrid-friction"])
    assert exc.value.code == 2
    (line,) = err.getvalue().strip().splitlines()
    assert "'hybrid-friction'" in line and "--profile" in line
    assert tb.scenario_for("hybrid-friction", "geared") == "geared-hybrid-friction"


def test_tune_the_hybrid_and_the_friction_law_on_geared(monkeypatch: pytest.MonkeyPatch) -> None:
    """Real lockstep runs (22 s, the score's window from 20 s): a one-point (P, I) grid with the default point, then a
    two-point second grid; the pick is the recorded runs' by the rule, and the printed table has every run."""
    monkeypatch.setattr(tb, "P_GRID", (1.0,))
    monkeypatch.setattr(tb, "I_GRID", (1.0,))
    monkeypatch.setattr(tb, "SECOND_GRIDS", {"gamma": (1.0, 16.0), "kinematic": (1.0, 2.0)})
    lines: list[str] = []
    record: dict[str, list[tb.Score]] = {}
    picks = tb.tune(
        ["hybrid", "adaptive-friction"], 22.0, 1, lines.append, profile="geared", second=True, record=record
    )
    assert list(picks) == ["hybrid", "adaptive-friction"]
    for kind, what in (("hybrid", "gamma"), ("adaptive-friction", "gamma_f")):
        first, default, x1, x16 = record[kind]
        assert (first.label, default.label, x1.label, x16.label) == (
            "P x1, I x1",
            "default",
            f"{what} x1",
            f"{what} x16",
        )
        assert all(s.result == "completed" and s.energy > 0.0 for s in record[kind])
        # the first grid's pick is the second grid's x1 point, not run again; x16 is another run
        assert x1.rms_20_end == tb.pick([first, default]).rms_20_end
        assert (x16.p, x16.i, x16.second) == (x1.p, x1.i, 16.0)
        assert x16.rms_20_end != x1.rms_20_end or x16.energy != x1.energy
        assert picks[kind] == tb.pick([x1, x16])
        for s in record[kind]:
            assert any(f"{s.rms_20_end:17.4e}" in line and s.label in line for line in lines)
    # the hybrid's P is the drives' vel_gain (the velocity step test), the friction law's K_v (the dynamic one)
    assert picks["hybrid"].p < 5.0 < picks["adaptive-friction"].p
    gamma_f = tb.load("geared-adaptive-friction").controller.dynamic.Gamma[3:]
    expected = f"second grid: gamma_f around Gamma_f = [{', '.join(f'{g:g}' for g in gamma_f)}]"
    assert any(line.startswith(expected) for line in lines), expected
