"""A campaign's outputs: the results table (CSV, one row per run), the summary (per scenario x controller: the
median and the 90th percentile of every metric) and the distributions per controller (PNG, matplotlib)."""

from __future__ import annotations

import csv
import io
import math
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from hil.campaign.metrics import METRICS
from hil.campaign.runner import COLUMNS

Row = Mapping[str, Any]

#: The summary's metrics: the record's (:data:`~hil.campaign.metrics.METRICS`), then on a hardware profile what the
#: drives' motors made (:class:`hil.campaign.runner._DriveTorques`; NaN, and so not shown, on the ideal one).
SUMMARY_METRICS: tuple[tuple[str, str, str], ...] = (
    *METRICS,
    ("energy_drive", "int (tau_R^2+tau_L^2) dt at the drives' motors", "N^2 m^2 s"),
    ("drive_limit_time", "time at the drives' torque/current limit", "s"),
)


def _cell(value: Any) -> str:
    if isinstance(value, float):
        return repr(value)  # the shortest text that reads back to the same bits
    return str(value)


def csv_text(rows: Sequence[Row]) -> str:
    """The results table as CSV text: a header, then one line per run in the campaign's order."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(COLUMNS)
    for row in rows:
        w.writerow([_cell(row[c]) for c in COLUMNS])
    return buf.getvalue()


def write_csv(rows: Sequence[Row], path: Path) -> None:
    """Write :func:`csv_text` to ``path`` (its folder made)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(csv_text(rows), encoding="utf-8")


def _order(rows: Sequence[Row], key: str) -> list[str]:
    seen: list[str] = []
    for r in rows:
        if r[key] not in seen:
            seen.append(r[key])
    return seen


def _fmt(x: float, unit: str) -> str:
    if math.isnan(x):
        return "-"
    if unit == "s":
        return f"{x:.3f}"
    return f"{x:.3e}"


def _values(rows: Sequence[Row], scenario: str, controller: str, key: str) -> np.ndarray:
    vals = [float(r[key]) for r in rows if r["scenario"] == scenario and r["controller"] == controller]
    arr = np.asarray(vals, dtype=float)
    out: np.ndarray = arr[np.isfinite(arr)]
    return out


def stats(rows: Sequence[Row], scenario: str, controller: str, key: str) -> tuple[float, float, int]:
    """Median and 90th percentile (linear) of a metric over a cell's runs, and how many runs have it."""
    v = _values(rows, scenario, controller, key)
    if v.size == 0:
        return (math.nan, math.nan, 0)
    return (float(np.median(v)), float(np.percentile(v, 90)), int(v.size))


def summary(rows: Sequence[Row], early: float = 5.0, late: float = 20.0) -> str:
    """Per scenario, a table: one line per metric, one column per controller, each cell ``median (p90)``."""
    blocks: list[str] = []
    controllers = _order(rows, "controller")
    for sc in _order(rows, "scenario"):
        mine = [r for r in rows if r["scenario"] == sc]
        n = {c: sum(1 for r in mine if r["controller"] == c) for c in controllers}
        ended = {c: sum(1 for r in mine if r["controller"] == c and r["result"] == "completed") for c in controllers}
        header = ["metric: median (p90)", *controllers]
        lines = [header, ["runs (completed)", *(f"{n[c]} ({ended[c]})" for c in controllers)]]
        for key, label, unit in SUMMARY_METRICS:
            cells = [stats(rows, sc, c, key) for c in controllers]
            if all(k == 0 for _, _, k in cells):
                continue  # no run of this scenario has it (no step)
            text = label.replace("early", f"{early:g} s").replace("late", f"{late:g} s")
            name = f"{text} [{unit}]" if unit else text
            lines.append([name, *(f"{_fmt(m, unit)} ({_fmt(p, unit)})" for m, p, _ in cells)])
        widths = [max(len(line[i]) for line in lines) for i in range(len(header))]
        out = [f"scenario {sc}"]
        for i, line in enumerate(lines):
            out.append("  ".join(c.ljust(widths[k]) if k == 0 else c.rjust(widths[k]) for k, c in enumerate(line)))
            if i == 0:
                out.append("  ".join("-" * w for w in widths))
        blocks.append("\n".join(out))
    return "\n\n".join(blocks)


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name)


def write_plots(rows: Sequence[Row], folder: Path, early: float = 5.0, late: float = 20.0) -> list[Path]:
    """One PNG per metric: a panel per scenario, the distribution of the metric per controller (a box of the
    quartiles and every run as a point). Needs matplotlib (the ``plot`` extra), imported here."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:  # pragma: no cover - depends on the installed extras
        raise RuntimeError("--plots needs matplotlib: install the 'plot' extra (pip install 'wmr-rt[plot]')") from exc
    folder.mkdir(parents=True, exist_ok=True)
    scenarios = _order(rows, "scenario")
    controllers = _order(rows, "controller")
    paths: list[Path] = []
    for key, label, unit in METRICS:
        panels = [
            (sc, [_values(rows, sc, c, key) for c in controllers])
            for sc in scenarios
            if any(_values(rows, sc, c, key).size for c in controllers)
        ]
        if not panels:
            continue
        fig, axes = plt.subplots(1, len(panels), figsize=(1.2 + 2.2 * len(panels) * max(1, len(controllers)) / 2, 3.6))
        axes = np.atleast_1d(axes)
        for ax, (sc, data) in zip(axes, panels, strict=True):
            pos = [i + 1 for i, d in enumerate(data) if d.size]
            ax.boxplot([d for d in data if d.size], positions=pos, widths=0.5, showfliers=False)
            for p, d in zip(pos, [d for d in data if d.size], strict=True):
                jitter = np.linspace(-0.12, 0.12, d.size) if d.size > 1 else np.zeros(1)
                ax.plot(p + jitter, d, ".", alpha=0.6)
            ax.set_xticks(range(1, len(controllers) + 1), controllers, rotation=20, fontsize=8)
            ax.set_title(sc, fontsize=9)
            ax.grid(True, axis="y", alpha=0.3)
        text = label.replace("early", f"{early:g} s").replace("late", f"{late:g} s")
        axes[0].set_ylabel(f"{text} [{unit}]" if unit else text, fontsize=8)
        fig.tight_layout()
        path = folder / f"{_safe(key)}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths
