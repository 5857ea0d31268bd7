"""The ``wmr-rt sim`` command: table, CSV read back, figures, one-line errors."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hil.scenario import load_scenario
from hil.simulator import simulate
from wmr_rt.cli.main import main

REQUIRED = [
    "t",
    "x",
    "y",
    "phi",
    "x_d",
    "y_d",
    "v",
    "omega",
    "v_d",
    "omega_d",
    "e_v",
    "e_omega",
    "active_model",
    "theta_hat_1",
    "theta_hat_2",
    "theta_hat_3",
    "tau_v",
    "tau_omega",
    "tau_right",
    "tau_left",
]


def test_sim_prints_table_and_writes_csv(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run.csv"
    assert main(["sim", "paper-multi", "--duration", "0.5", "--csv", str(out), "--no-progress"]) == 0
    table = capsys.readouterr().out
    assert "paper-multi" in table and "switches" in table
    with out.open() as fh:
        rows = list(csv.reader(fh))
    header = rows[0]
    assert header[: len(REQUIRED)] == REQUIRED
    assert len(rows) == 1 + 501
    data = np.array(rows[1:], dtype=float)
    # The file holds the same numbers as the run itself.
    res = simulate(load_scenario("paper-multi"), duration=0.5)
    np.testing.assert_array_equal(data, res.data)
    assert data[0, header.index("active_model")] == 1.0
    assert rows[1][header.index("active_model")] == "1"


def test_sim_several_scenarios_one_csv_each(tmp_path: Path) -> None:
    out = tmp_path / "run.csv"
    assert main(["sim", "line", "circle", "--duration", "0.1", "--csv", str(out), "--no-progress"]) == 0
    assert (tmp_path / "run.line.csv").is_file() and (tmp_path / "run.circle.csv").is_file()


def test_sim_writes_the_paper_figures(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    assert (
        main(["sim", "paper-single", "paper-multi", "--duration", "1", "--plots", str(tmp_path), "--no-progress"]) == 0
    )
    pngs = sorted(p.name for p in tmp_path.glob("*.png"))
    assert len(pngs) == 12
    assert pngs[0].startswith("fig03") and pngs[-1].startswith("fig14")
    for p in tmp_path.glob("*.png"):
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_bad_scenario_is_one_line_error(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(
        (Path(__file__).parent.parent / "hil/scenarios/paper-multi.toml")
        .read_text()
        .replace("k_x = 10.0", "k_x = -1.0")
    )
    proc = subprocess.run(
        [sys.executable, "-m", "wmr_rt.cli", "sim", str(bad)], capture_output=True, text=True, check=False
    )
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        f"wmr-rt: error: {bad}: [controller.kinematic] k_x: must be in (0, 1000] 1/s, got -1.0"
    ]
    assert "Traceback" not in proc.stderr
    proc = subprocess.run(
        [sys.executable, "-m", "wmr_rt.cli", "sim", "nope"], capture_output=True, text=True, check=False
    )
    assert proc.returncode == 2 and "nope: no such scenario" in proc.stderr


@pytest.mark.parametrize("value", ["-1", "0", "nan", "inf", "-inf", "1e400", "soon"])
def test_bad_duration(value: str, capsys: pytest.CaptureFixture[str]) -> None:
    # argparse refuses it (usage + one error line, exit 2) before any scenario is loaded.
    with pytest.raises(SystemExit) as exc:
        main(["sim", "line", "--duration", value])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert err.strip().splitlines()[-1].startswith("wmr-rt sim: error: argument --duration: ")


def test_sim_realtime_prints_loop_summary(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sim", "paper-multi", "--realtime", "--duration", "1.0", "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "wake lateness [us]" in out and "step duration [us]" in out
    # The robot's session in real time (bring-up, loop, shutdown over the virtual bus): a stop only as a stall that
    # the run measured explains it (tests/rt_limits.py), with the demo's desktop profile (250 ms).
    from tests.rt_limits import COMPLETED, judge_printed, limits

    line = next(ln for ln in out.splitlines() if ln.startswith("paper-multi: real time, "))
    if judge_printed(limits("tracking"), out, line) == COMPLETED:
        assert "paper-multi: real time, completed" in line


def test_run_reports_an_unopenable_bus_in_one_line(tmp_path: Path) -> None:
    cfg = (Path(__file__).parent.parent / "configs" / "robot.toml").read_text()
    p = tmp_path / "robot.toml"
    p.write_text(cfg.replace('interface = "socketcan"', 'interface = "slcan"').replace('"can0"', '"/nonexistent/tty"'))
    proc = subprocess.run(
        [sys.executable, "-m", "wmr_rt.cli", "run", "--config", str(p)], capture_output=True, text=True, check=False
    )
    assert proc.returncode == 2
    assert proc.stderr.startswith("wmr-rt: cannot open the bus slcan:/nonexistent/tty:")
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert "Traceback" not in proc.stderr


def test_demo_runs_over_the_virtual_bus(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    log = tmp_path / "demo.mcap"
    assert main(["demo", "--duration", "2", "--log", str(log)]) == 0
    assert log.stat().st_size > 0
    out = capsys.readouterr().out
    assert "bring-up: node 0 (right wheel): CLOSED_LOOP_CONTROL, torque mode, no errors" in out
    assert "lockstep over the in-process bus: completed" in out
    assert "emulated axis node 0: IDLE, error 0x0" in out and "emulated axis node 1: IDLE, error 0x0" in out


def test_the_demo_shows_bring_up_as_it_happens_and_a_progress_line(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """Bring-up's lines come as they happen (before the loop: before the progress line's first draw), then the
    progress line on a terminal (a fake one here), ended before shutdown's lines."""
    import io

    import hil.cli.demo
    from hil.progress import ProgressBar

    term = io.StringIO()
    order: list[str] = []

    class Terminal(ProgressBar):
        def __init__(self, label: str) -> None:
            super().__init__(label, stream=term, delay=0.0)
            self.enabled = True

        def __call__(self, fraction: float) -> None:
            if not order or order[-1] != "progress":
                order.append("progress")
            super().__call__(fraction)

    def say(line: str) -> None:
        order.append(line.split(":", 1)[0])

    monkeypatch.setattr(hil.cli.demo, "ProgressBar", Terminal)
    real_say = hil.cli.demo._say

    def both(line: str) -> None:
        say(line)
        real_say(line)

    monkeypatch.setattr(hil.cli.demo, "_say", both)
    assert main(["demo", "--duration", "3", "--log", ""]) == 0
    assert "lockstep [" in term.getvalue() and "100%" in term.getvalue() and term.getvalue().endswith("\n")
    assert order[0] == "bring-up" and "progress" in order and order[-1] == "shutdown"
    assert order.index("progress") > max(i for i, w in enumerate(order) if w == "bring-up")
    assert "shutdown: node 0 (right wheel): IDLE" in capsys.readouterr().out
