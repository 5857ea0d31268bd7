"""tools.comparison_tables: the goal table's ratios from a campaign's rows (docs/comparisons.md, issue 27)."""

from __future__ import annotations

import math

from tools.comparison_tables import FULL_ROWS, goal_cells, goal_table, table


def _row(scenario: str, controller: str, rms: float, energy: float) -> dict[str, str]:
    key = "rms_h_late" if scenario == "nominal" else "rms_h_step"
    other = "rms_h_step" if key == "rms_h_late" else "rms_h_late"
    return {"scenario": scenario, "controller": controller, key: str(rms), other: "nan", "energy_drive": str(energy)}


def _rows() -> list[dict[str, str]]:
    rows = []
    for scenario in ("nominal", "payload-step", "floor-change"):
        rows += [
            _row(scenario, "g-velocity", 2.0, 100.0),
            _row(scenario, "g-fixed", 1.0, 50.0),
            _row(scenario, "g-hybrid", 0.8 if scenario == "nominal" else 1.5, 120.0),
            _row(scenario, "g", 3.0, 10.0),
            _row(scenario, "g-velocity-unaligned", 4.0, 80.0),
        ]
    return rows


def test_the_goal_is_the_baseline_over_the_best_project_controller_with_its_energy_ratio() -> None:
    today = goal_cells(_rows(), "g", "g-velocity-unaligned")
    assert today[0] == (5.0, 1.5, "hybrid (D84)")  # 4 / 0.8, 120 / 80: the velocity kinds are not the project's
    assert today[1] == (4.0, 50.0 / 80.0, "paper's law, Γ = 0")
    aligned = goal_cells(_rows(), "g", "g-velocity")
    assert aligned[2] == (2.0, 0.5, "paper's law, Γ = 0")
    text = goal_table(_rows(), "g")
    assert "| `g`, velocity mode as run today (unaligned) | 5.00x (hybrid (D84), 1.50x the energy)" in text
    assert text.splitlines()[-1].endswith("| yes |")  # the best ratio costs more energy, Γ = 0's 2x does not
    no_fixed = [r for r in _rows() if r["controller"] != "g-fixed"]
    assert goal_table(no_fixed, "g").splitlines()[-1].endswith("| no |")  # the hybrid's 2.5x costs 1.2x the energy
    assert goal_table(no_fixed, "g").splitlines()[-2].endswith("| no |")  # 4 / 1.5 after the steps, 1.5x the energy
    unaligned = goal_table(_rows(), "g", aligned=False).splitlines()
    assert len(unaligned) == 3 and unaligned[2].startswith("| `g`, velocity mode, every controller unaligned | 2.50x")


def test_a_cell_without_runs_is_a_dash_and_the_row_s_lowest_is_bold() -> None:
    text = table(_rows(), "g", FULL_ROWS)
    nominal = next(line for line in text.splitlines() if line.startswith("| figure-eight, RMS"))
    assert nominal.split(" | ")[1:] == ["2", "1", "**0.8**", "3", "4 |"]
    assert not any(line.startswith("| torque limit") for line in text.splitlines())  # no such scenario: no row
    unrun = [*_rows(), _row("nominal", "g-multi", math.nan, 1.0)]  # a cell without a figure is never the best
    assert goal_cells(unrun, "g", "g-velocity")[0] == (2.5, 1.2, "hybrid (D84)")
