"""One campaign's complete CSV from runs recorded in several (the same seed and scenario names: the same runs).

    python -m tools.merge_campaign_csv SPEC.toml OUT.csv OUT.txt IN.csv [IN.csv ...]

Each (scenario, controller, seed index) cell of SPEC's plan is taken from the last IN.csv that has it; the rows in
the plan's order, re-indexed; OUT.txt the campaign's summary (hil.campaign.report.summary) under a header naming
where the rows came from. A cell no input has is an error. A row whose seed is not the plan's is refused, unless
the run has no fault and no draw (nothing uses its seed: a run recorded under a scenario's former name); its
seed column is then set to the plan's and the header says so.
"""

from __future__ import annotations

import csv
import math
import sys
from collections.abc import Sequence
from pathlib import Path

from hil.campaign import report
from hil.campaign.spec import RunSpec, load_spec, plan


def merge(spec_path: str, inputs: Sequence[str]) -> tuple[list[dict[str, str]], list[str], dict[str, int], list[str]]:
    """(rows, header, rows per input, cells re-seeded)."""
    runs = plan(load_spec(spec_path))
    cells: dict[tuple[str, str, str], tuple[dict[str, str], str]] = {}
    header: list[str] = []
    for path in inputs:
        with open(path, newline="", encoding="utf-8") as f:
            reader = csv.DictReader(f)
            header = list(reader.fieldnames or [])
            for row in reader:
                cells[(row["scenario"], row["controller"], row["seed_index"])] = (row, path)
    rows: list[dict[str, str]] = []
    used: dict[str, int] = {}
    reseeded: list[str] = []
    missing = [f"{r.scenario} x {r.controller} seed {r.seed_index}" for r in runs if _key(r) not in cells]
    if missing:
        raise SystemExit(f"merge_campaign_csv: no input has {', '.join(missing)}")
    for run in runs:
        row, path = cells[_key(run)]
        if row["seed"] != str(run.seed):
            if run.faults or not all(math.isnan(v) for v in run.draws.values()):
                raise SystemExit(
                    f"merge_campaign_csv: {path}: {run.scenario} x {run.controller}: seed {row['seed']},"
                    f" the plan's {run.seed}"
                )
            reseeded.append(f"{run.scenario} x {run.controller}")
            row = dict(row, seed=str(run.seed))
        rows.append(dict(row, index=str(len(rows))))
        used[path] = used.get(path, 0) + 1
    return rows, header, used, reseeded


def _key(run: RunSpec) -> tuple[str, str, str]:
    return (run.scenario, run.controller, str(run.seed_index))


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if len(args) < 4:
        raise SystemExit("usage: python -m tools.merge_campaign_csv SPEC.toml OUT.csv OUT.txt IN.csv [IN.csv ...]")
    spec_path, out_csv, out_txt, *inputs = args
    rows, header, used, reseeded = merge(spec_path, inputs)
    with open(out_csv, "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=header, lineterminator="\n")
        w.writeheader()
        w.writerows(rows)
    spec = load_spec(spec_path)
    head = [
        f"# {spec_path}, complete: {len(rows)} runs; rows from " + ", ".join(f"{p} ({n})" for p, n in used.items()),
        f"# python -m tools.merge_campaign_csv {' '.join(args)}",
    ]
    if reseeded:
        head.append(
            "# recorded under the scenario's former name (no fault or draw uses its seed: the same run),"
            " the seed column set to this name's: " + ", ".join(reseeded)
        )
    Path(out_txt).write_text(
        "\n".join(head) + "\n\n" + report.summary(rows, spec.windows.early, spec.windows.late) + "\n", encoding="utf-8"
    )
    print(f"{len(rows)} runs: " + ", ".join(f"{p} ({n})" for p, n in used.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
