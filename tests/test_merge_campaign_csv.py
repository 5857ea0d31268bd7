"""tools.merge_campaign_csv: a campaign's cells taken from several CSVs, the later file winning, in the plan's order."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

from hil.campaign.runner import COLUMNS
from hil.campaign.spec import load_spec, plan
from tools.merge_campaign_csv import main

SPEC = """
name = "m"
seed = 3
controllers = ["paper-single", "paper-multi"]
[[scenarios]]
name = "plain"
[[scenarios]]
name = "drawn"
seeds = 2
[scenarios.random]
payload = [0.0, 0.5]
"""


def _write(path: Path, rows: list[dict[str, str]]) -> None:
    with path.open("w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=list(COLUMNS), restval="nan")
        w.writeheader()
        w.writerows(rows)


def test_cells_come_from_the_last_file_that_has_them_in_the_plan_s_order(tmp_path: Path) -> None:
    spec = tmp_path / "m.toml"
    spec.write_text(SPEC)
    runs = plan(load_spec(spec))
    rows = [
        {
            "index": "9",
            "scenario": r.scenario,
            "controller": r.controller,
            "seed_index": str(r.seed_index),
            "seed": str(r.seed),
            "rms_h_late": "1.0",
            "result": "completed",
        }
        for r in runs
    ]
    rows[0]["seed"] = "12345"  # "plain" has no fault and no draw: a former name's seed is the same run
    _write(tmp_path / "old.csv", rows[::-1])
    _write(tmp_path / "new.csv", [dict(rows[3], rms_h_late="2.0")])
    out, txt = tmp_path / "out.csv", tmp_path / "out.txt"
    assert main([str(spec), str(out), str(txt), str(tmp_path / "old.csv"), str(tmp_path / "new.csv")]) == 0
    got = list(csv.DictReader(out.open()))
    assert [(g["index"], g["scenario"], g["controller"], g["seed_index"]) for g in got] == [
        (str(i), r.scenario, r.controller, str(r.seed_index)) for i, r in enumerate(runs)
    ]
    assert [g["rms_h_late"] for g in got] == ["1.0", "1.0", "1.0", "2.0", "1.0", "1.0"]
    assert got[0]["seed"] == str(runs[0].seed) and "former name" in txt.read_text()
    drawn = dict(rows[2], seed="1")  # a drawn run with another seed is another run: refused
    _write(tmp_path / "bad.csv", [drawn])
    with pytest.raises(SystemExit, match="drawn x paper-single: seed 1"):
        main([str(spec), str(out), str(txt), str(tmp_path / "old.csv"), str(tmp_path / "bad.csv")])
    _write(tmp_path / "part.csv", rows[:2])
    with pytest.raises(
        SystemExit,
        match="no input has drawn x paper-single seed 0, drawn x paper-single seed 1, drawn x paper-multi seed 0",
    ):
        main([str(spec), str(out), str(txt), str(tmp_path / "part.csv")])
