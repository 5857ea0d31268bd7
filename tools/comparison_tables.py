"""The comparison tables of docs/comparisons.md (issue 27) from the campaigns' CSVs, as Markdown.

    python -m tools.comparison_tables --profile geared --full docs/results/geared-comparison-camp27.csv \\
        --aligned docs/results/geared-comparison-aligned.csv

``--full``: the complete comparison (hil/campaigns/PROFILE-comparison.toml), one column per controller, the
median (and p90 over the random seeds). ``--aligned``: the aligned comparison (hil/campaigns/PROFILE-comparison-
aligned.toml: every controller with ``[controller.odometry] align = true``, and ``PROFILE-velocity-unaligned``).
With ``--aligned`` also the goal table: the baseline's RMS ||h~|| over the best project controller's (every kind
but velocity mode, aligned), nominal 20 s to the end, after the payload step and after the floor change, each with
its torque energy at the motors relative to the baseline's ("met": some project controller is 2x lower at no more
energy in all three); one row against velocity mode as users run it today
(unaligned), one against velocity mode aligned too. In every table the lowest value of a row is in bold.
"""

from __future__ import annotations

import argparse
import csv
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

#: A controller's column label by its name's suffix after the profile (``""``: the profile's shipped config).
LABELS = {
    "velocity": "velocity mode (17 + drive PI)",
    "fixed": "paper's law, Γ = 0",
    "adaptive": "adaptive, 1 model",
    "multi": "adaptive, 10 models",
    "hybrid": "hybrid (D84)",
    "adaptive-friction": "1 model + friction",
    "multi-friction": "10 models + friction",
    "hybrid-friction": "hybrid + friction",
    "velocity-unaligned": "velocity mode, unaligned (as run today)",
}

#: (scenario, metric column, row label, with p90): the rows of the full table.
FULL_ROWS = (
    ("nominal", "rms_h_late", "figure-eight, RMS ‖h̃‖ 20 s–end [m]"),
    ("nominal", "iae2", "figure-eight, ∫(e_v²+e_ω²)dt"),
    ("nominal", "energy_drive", "figure-eight, energy ∫τ²dt at the motors [N²m²s]"),
    ("nominal", "drive_limit_time", "figure-eight, time at the drives' limit [s of 60]"),
    ("payload-step", "rms_h_step", "+50 % payload at 30 s, RMS ‖h̃‖ after [m]"),
    ("payload-step", "peak_h_step", "+50 % payload at 30 s, peak ‖h̃‖ after [m]"),
    ("payload-step", "energy_drive", "+50 % payload at 30 s, energy at the motors [N²m²s]"),
    ("floor-change", "rms_h_step", "friction x2 at 30 s, RMS ‖h̃‖ after [m]"),
    ("floor-change", "peak_h_step", "friction x2 at 30 s, peak ‖h̃‖ after [m]"),
    ("floor-change", "energy_drive", "friction x2 at 30 s, energy at the motors [N²m²s]"),
    ("torque-limit", "rms_h_late", "torque limit, RMS ‖h̃‖ 20 s–end [m]"),
    ("torque-limit", "drive_limit_time", "torque limit, time at the drives' limit [s of 60]"),
    ("torque-starved", "rms_h_late", "torque starved, RMS ‖h̃‖ 20 s–end [m]"),
    ("torque-starved", "drive_limit_time", "torque starved, time at the drives' limit [s of 60]"),
    ("random-payloads", "rms_h_late", "random payload 0–50 % and start, RMS ‖h̃‖ 20 s–end [m]"),
    ("random-payloads", "iae2", "random payload, ∫(e_v²+e_ω²)dt"),
    ("random-payloads", "energy_drive", "random payload, energy at the motors [N²m²s]"),
    ("random-payloads", "drive_limit_time", "random payload, time at the drives' limit [s]"),
)
ALIGNED_SCENARIOS = ("nominal", "payload-step", "floor-change")
#: The goal's windows: (scenario, metric, column label).
GOAL = (
    ("nominal", "rms_h_late", "steady state"),
    ("payload-step", "rms_h_step", "after the payload step"),
    ("floor-change", "rms_h_step", "after the floor change"),
)

Rows = list[dict[str, str]]


def read(path: Path) -> Rows:
    with path.open(newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def _order(rows: Rows, key: str) -> list[str]:
    seen: list[str] = []
    for r in rows:
        if r[key] not in seen:
            seen.append(r[key])
    return seen


def label(profile: str, controller: str) -> str:
    if controller == profile:
        return f"configs/{profile}.toml as shipped"
    suffix = controller.removeprefix(f"{profile}-")
    return LABELS.get(suffix, controller)


def values(rows: Rows, scenario: str, controller: str, key: str) -> np.ndarray:
    """A metric over a cell's runs (a run that did not complete has its metrics as measured; NaN left out)."""
    v = np.asarray(
        [float(r.get(key, "nan")) for r in rows if r["scenario"] == scenario and r["controller"] == controller]
    )
    out: np.ndarray = v[np.isfinite(v)]
    return out


def median(rows: Rows, scenario: str, controller: str, key: str) -> float:
    v = values(rows, scenario, controller, key)
    return float(np.median(v)) if v.size else math.nan


def _g(x: float, key: str = "") -> str:
    if math.isnan(x):
        return "–"
    return f"{x:.1f}" if key.endswith("_time") else f"{x:.3g}"


def table(rows: Rows, profile: str, spec: Sequence[tuple[str, str, str]]) -> str:
    """One row per (scenario, metric), one column per controller: the median (p90 in brackets when a cell has
    more than one run); the lowest median of a row in bold."""
    controllers = _order(rows, "controller")
    lines = [
        "| | " + " | ".join(label(profile, c) for c in controllers) + " |",
        "|---|" + "---|" * len(controllers),
    ]
    scenarios = set(_order(rows, "scenario"))
    for scenario, key, name in spec:
        if scenario not in scenarios:
            continue
        cells = [values(rows, scenario, c, key) for c in controllers]
        meds = [float(np.median(v)) if v.size else math.nan for v in cells]
        best = min((m for m in meds if not math.isnan(m)), default=math.nan)
        out = []
        for v, m in zip(cells, meds, strict=True):
            text = f"**{_g(m, key)}**" if m == best else _g(m, key)
            if v.size > 1:
                text += f" ({_g(float(np.percentile(v, 90)), key)})"
            out.append(text)
        lines.append(f"| {name} | " + " | ".join(out) + " |")
    return "\n".join(lines)


def aligned_rows() -> tuple[tuple[str, str, str], ...]:
    return tuple(r for r in FULL_ROWS if r[0] in ALIGNED_SCENARIOS)


def _or_inf(x: float) -> float:
    return math.inf if math.isnan(x) else x


def goal_cells(rows: Rows, profile: str, baseline: str) -> list[tuple[float, float, str]]:
    """Per goal window: (the baseline's RMS over the best project controller's, that controller's energy over the
    baseline's, its label). The project's controllers: every one but the velocity-mode kind (aligned or not)."""
    project = [c for c in _order(rows, "controller") if not c.startswith(f"{profile}-velocity")]
    out = []
    for scenario, key, _ in GOAL:
        base = median(rows, scenario, baseline, key)
        base_e = median(rows, scenario, baseline, "energy_drive")
        best = min(project, key=lambda c: _or_inf(median(rows, scenario, c, key)))
        ratio = base / median(rows, scenario, best, key)
        out.append((ratio, median(rows, scenario, best, "energy_drive") / base_e, label(profile, best)))
    return out


def goal_met(rows: Rows, profile: str, baseline: str, scenario: str, key: str) -> bool:
    """Whether a project controller is at least 2x lower in RMS than the baseline at no more torque energy."""
    base = median(rows, scenario, baseline, key)
    base_e = median(rows, scenario, baseline, "energy_drive")
    project = [c for c in _order(rows, "controller") if not c.startswith(f"{profile}-velocity")]
    return any(
        base >= 2.0 * median(rows, scenario, c, key) and median(rows, scenario, c, "energy_drive") <= base_e
        for c in project
    )


def goal_table(rows: Rows, profile: str, aligned: bool = True) -> str:
    """The goal's rows: with ``aligned`` (the aligned campaign's rows) against velocity mode unaligned and aligned;
    else (the complete campaign's) one row, every controller unaligned."""
    who = "best project controller (aligned)" if aligned else "best project controller (all unaligned)"
    head = f"| profile: baseline / {who} | " + " | ".join(g[2] for g in GOAL) + " | met? |"
    lines = [head, "|---|" + "---|" * (len(GOAL) + 1)]
    rows_of = (
        (
            (f"{profile}-velocity-unaligned", "velocity mode as run today (unaligned)"),
            (f"{profile}-velocity", "velocity mode aligned too"),
        )
        if aligned
        else ((f"{profile}-velocity", "velocity mode, every controller unaligned"),)
    )
    for baseline, what in rows_of:
        cells = goal_cells(rows, profile, baseline)
        met = all(goal_met(rows, profile, baseline, scenario, key) for scenario, key, _ in GOAL)
        text = " | ".join(f"{r:.2f}x ({name}, {e:.2f}x the energy)" for r, e, name in cells)
        lines.append(f"| `{profile}`, {what} | {text} | {'yes' if met else 'no'} |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.comparison_tables", description=__doc__.split("\n\n")[0])
    p.add_argument("--profile", required=True, help="the profile of the campaigns (the controllers' name prefix)")
    p.add_argument("--full", type=Path, help="the complete comparison's CSV")
    p.add_argument("--aligned", type=Path, help="the aligned comparison's CSV")
    args = p.parse_args(argv)
    if args.full is not None:
        print(f"**`{args.profile}`** ({args.full.name}):\n")
        rows = read(args.full)
        print(table(rows, args.profile, FULL_ROWS) + "\n")
        print(goal_table(rows, args.profile, aligned=False) + "\n")
    if args.aligned is not None:
        rows = read(args.aligned)
        print(f"**`{args.profile}`, every controller aligned** ({args.aligned.name}):\n")
        print(table(rows, args.profile, aligned_rows()) + "\n")
        print(goal_table(rows, args.profile) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
