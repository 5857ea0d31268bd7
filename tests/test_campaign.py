"""Comparison campaigns (hil.campaign): the spec, the seeding, the metrics, the engine's executors and what happens
when a worker dies.

The campaigns here are small (a few runs of 1-3 s of robot time): what is tested is that a run's results do not
depend on where it ran (the same CSV text, serially, on a process pool, on a Dask LocalCluster), and that a worker
killed mid-campaign loses no run. No timing is asserted.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import functools
import io
import math
import os
import signal
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from hil.campaign import report
from hil.campaign.engine import EngineError, PoolExecutor, SerialExecutor
from hil.campaign.runner import execute
from hil.campaign.spec import RunSpec, load_spec, plan, spec_from_dict
from hil.cli.campaign import main, register, run_campaign
from wmr_rt.config.loader import ConfigError

#: 6 runs: random payloads and start offsets with a random frame loss (2 seeds), and a payload step with a drive
#: derating; 2 s of robot time each.
SMALL: dict[str, Any] = {
    "name": "small",
    "seed": 7,
    "duration": 2.0,
    "controllers": ["paper-single", "paper-multi"],
    "scenarios": [
        {
            "name": "random",
            "seeds": 2,
            "random": {"payload": [0.0, 0.5], "start_x": [-0.2, 0.2], "start_heading_deg": [-10.0, 10.0]},
            "faults": [{"kind": "loss", "start": 0.5, "rate": 0.02}],
        },
        {
            "name": "step",
            "step_at": 1.0,
            "faults": [{"kind": "payload", "start": 1.0}, {"kind": "saturation", "start": 1.5, "limit": 0.15}],
        },
    ],
}


def _runs(data: dict[str, Any], tmp: Path, **kw: Any) -> list[RunSpec]:
    return plan(spec_from_dict(data, str(tmp / "spec.toml")), **kw)


@pytest.fixture(scope="module")
def small_runs(tmp_path_factory: pytest.TempPathFactory) -> list[RunSpec]:
    return _runs(SMALL, tmp_path_factory.mktemp("spec"))


@pytest.fixture(scope="module")
def serial_csv(small_runs: list[RunSpec]) -> str:
    rows = run_campaign(small_runs, SerialExecutor())
    assert all(r["result"] == "completed" for r in rows), [r["error"] for r in rows]
    return report.csv_text(rows)


# --- the spec ---------------------------------------------------------------------------------------------------


def _with(**changes: Any) -> dict[str, Any]:
    data = {**SMALL, "scenarios": [dict(s) for s in SMALL["scenarios"]]}
    for key, value in changes.items():
        if key.startswith("s0_"):
            data["scenarios"][0][key[3:]] = value
        else:
            data[key] = value
    return data


@pytest.mark.parametrize(
    ("changes", "needle"),
    [
        ({"seedz": 1}, "unknown key 'seedz'"),
        ({"seeds": 0}, "seeds: must be in [1, 100000]"),
        ({"runner": "fast"}, "runner: expected one of lockstep, offline"),
        ({"controllers": ["no-such-scenario"]}, "[controllers.no-such-scenario] scenario: no-such-scenario"),
        ({"controllers": []}, "controllers: expected a non-empty array"),
        ({"s0_random": {"payload": [0.5, 0.1]}}, "[scenarios.random.random] payload: expected [lo, hi]"),
        ({"s0_random": {"payload": [0.1, 99.0]}}, "[scenarios.random.random] payload: must be in [-0.9, 10]"),
        ({"s0_torque_limit": 500.0}, "[scenarios.random] torque_limit: must be in [0, 100]"),
        ({"s0_overrides": {"faults": {}}}, "overrides: unknown table 'faults'"),
        ({"s0_faults": [{"kind": "loss", "rat": 0.1}]}, "unknown key 'rat'"),
        (
            {"s0_faults": [{"kind": "payload", "start": 1.0}, {"kind": "payload", "start": 1.5}]},
            "faults[1]: overlaps faults[0] of the same kind (payload)",
        ),
        (
            {"s0_faults": [{"kind": "floor", "start": 1.0, "factor": 2.0}, {"kind": "floor", "start": 1.5}]},
            "faults[1]: overlaps faults[0] of the same kind (floor)",
        ),
        (
            {"s0_faults": [{"kind": "floor", "factor": 20.0}]},
            "factor: must be in [0.1, 10] (times the plant's friction)",
        ),
        (
            {
                "s0_overrides": {"controller": {"period": 0.002}},
                "controllers": [
                    {"name": "a", "scenario": "paper-single", "overrides": {"controller": {"period": 0.001}}}
                ],
            },
            "[scenarios.random] overrides.controller.period: also set by controllers.a",
        ),
        ({"s0_overrides": {"controller": {"period": -1.0}}}, "run random x paper-single (seed 0)"),
    ],
)
def test_bad_specs_are_one_line_errors_naming_the_key(changes: dict[str, Any], needle: str, tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as exc:
        _runs(_with(**changes), tmp_path)
    msg = str(exc.value)
    assert "\n" not in msg and needle in msg, msg


def test_the_offline_runner_refuses_bus_faults(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"faults\[0\] kind: 'loss' acts on the bus"):
        _runs(SMALL, tmp_path, runner="offline")


def test_a_floor_change_opens_the_step_window_and_needs_the_lockstep_runner(tmp_path: Path) -> None:
    data = _with(s0_faults=[{"kind": "floor", "start": 1.25, "factor": 2.0}])
    runs = _runs(data, tmp_path)
    assert {r.step_at for r in runs if r.scenario == "random"} == {1.25}  # "after the floor change"
    plant = r"kind: 'floor' changes the emulator's realistic plant"
    with pytest.raises(ConfigError, match=rf"faults\[0\] {plant}: the offline runner emulates only payload"):
        _runs(data, tmp_path, runner="offline")


def test_a_controller_is_a_scenario_file_or_overrides_of_the_base(tmp_path: Path) -> None:
    from hil.scenario import load_scenario_data, resolve

    (tmp_path / "mine.toml").write_text(resolve("paper-single").read_text())
    circle = {"kind": "circle", "x_c": 2.0, "y_c": 6.0, "radius": 0.5, "omega": 0.2}
    data: dict[str, Any] = {
        "base": "paper-multi",
        "controllers": [
            {"name": "file", "scenario": "mine.toml"},  # relative to the spec
            {"name": "slow-switch", "overrides": {"controller": {"switching": {"T_min": 0.01}}}},
        ],
        "scenarios": [{"name": "circle", "overrides": {"trajectory": circle}}],
    }
    runs = _runs(data, tmp_path)
    assert [r.controller for r in runs] == ["file", "slow-switch"]
    assert runs[0].source == str(tmp_path / "mine.toml")
    assert runs[0].data["controller"] == load_scenario_data("paper-single")["controller"]
    slow = runs[1].scenario_object()
    assert slow.controller.switching.T_min == 0.01 and len(slow.controller.bank.models) == 10
    assert runs[1].data["trajectory"] == circle  # another kind replaces the table whole


def test_the_spec_s_overrides_reach_every_run_under_its_controller_s_and_scenario_s(tmp_path: Path) -> None:
    """A top-level ``overrides`` is every run's (one line for "every controller with time-aligned odometry"); a
    controller's or a scenario's override of the same key wins (the unaligned baseline in the same spec)."""
    align = {"controller": {"odometry": {"align": True, "max_age": 3.0}}}
    unaligned = {"align": False}
    data: dict[str, Any] = {
        "overrides": align,
        "controllers": [
            "paper-single",
            {"name": "unaligned", "scenario": "paper-multi", "overrides": {"controller": {"odometry": unaligned}}},
        ],
        "scenarios": [{"name": "a"}, {"name": "b", "overrides": {"controller": {"odometry": {"max_age": 1.5}}}}],
    }
    got = {(r.scenario, r.controller): r.scenario_object().controller.odometry for r in _runs(data, tmp_path)}
    assert {k: (o.align, o.max_age) for k, o in got.items()} == {
        ("a", "paper-single"): (True, 3.0),
        ("a", "unaligned"): (False, 3.0),
        ("b", "paper-single"): (True, 1.5),
        ("b", "unaligned"): (False, 1.5),
    }
    assert not any(o.align for o in (r.scenario_object().controller.odometry for r in _runs(SMALL, tmp_path)))
    for bad, needle in (
        ({"faults": {}}, "spec.toml: overrides: unknown table 'faults'"),
        ({"controller": 1}, "spec.toml: overrides.controller: expected a table"),
        ({"controller": {"odometry": {"align": "yes"}}}, "align"),
    ):
        with pytest.raises(ConfigError) as exc:
            _runs({**data, "overrides": bad}, tmp_path)
        assert needle in str(exc.value) and "\n" not in str(exc.value), str(exc.value)


def test_the_offline_runner_refuses_velocity_mode(tmp_path: Path) -> None:
    from hil.scenario import list_scenarios

    if "paper-velocity" not in list_scenarios():
        pytest.skip("no velocity-mode scenario shipped")
    data = {"controllers": ["paper-velocity"], "scenarios": [{"name": "x"}]}
    with pytest.raises(ConfigError, match='kind = "velocity" commands the drives\' velocity loops'):
        _runs(data, tmp_path, runner="offline")
    assert _runs(data, tmp_path)  # lockstep has the drives


def test_a_bad_spec_file_exits_2_with_one_line(tmp_path: Path) -> None:
    spec = tmp_path / "bad.toml"
    spec.write_text('controllers = ["paper-single"]\n[[scenarios]]\nname = "x"\nduration = -1.0\n')
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = main([str(spec), "--workers", "1"])
    assert code == 2
    lines = err.getvalue().strip().splitlines()
    assert len(lines) == 1 and "[scenarios.x] duration: must be in [0, 100000]" in lines[0], lines


def test_the_shipped_example_specs_plan() -> None:
    folder = Path(__file__).resolve().parent.parent / "hil" / "campaigns"
    specs = sorted(folder.glob("*.toml"))
    assert {p.stem for p in specs} >= {"paper-comparison", "payload-step", "random-payloads", "torque-limits"}
    for path in specs:
        spec = load_spec(path)
        runs = plan(spec)
        controllers = {r.controller.removesuffix("-encoder") for r in runs}
        if spec.profile:  # a hardware profile's comparison: its own variants of the four controllers (D79)
            kinds = ("velocity", "fixed", "adaptive", "multi")
            assert runs and controllers >= {f"{spec.profile}-{k}" for k in kinds}, path
            assert {r.data["profile"] for r in runs} == {spec.profile}, path
            continue
        # Each compares the paper's law with one and with ten models (the comparison: on the encoder-model drives).
        assert runs and controllers >= {"paper-single", "paper-multi"}, path


# --- seeding ----------------------------------------------------------------------------------------------------


def test_every_controller_meets_the_same_draws_and_seeds_differ(small_runs: list[RunSpec], tmp_path: Path) -> None:
    random = [r for r in small_runs if r.scenario == "random"]
    assert len(random) == 4
    by_seed: dict[int, list[RunSpec]] = {}
    for r in random:
        by_seed.setdefault(r.seed_index, []).append(r)
    for same in by_seed.values():
        assert len({(r.seed, tuple(r.draws.items())) for r in same}) == 1  # paired across controllers
        assert all(f.seed == same[0].seed for r in same for f in r.faults)  # the fault takes the run's seed
    assert by_seed[0][0].draws != by_seed[1][0].draws and by_seed[0][0].seed != by_seed[1][0].seed
    assert math.isnan(next(r for r in small_runs if r.scenario == "step").draws["payload"])
    # The same spec plans the same runs, and a draw of one scenario does not depend on the others.
    again = _runs(_with(scenarios=[SMALL["scenarios"][0]]), tmp_path)
    assert [(r.seed, r.draws) for r in again] == [(r.seed, r.draws) for r in random]
    payload = random[0].draws["payload"]
    assert random[0].data["plant"]["m_c"] == pytest.approx(36.0 * (1.0 + payload))


# --- metrics ----------------------------------------------------------------------------------------------------


def test_time_in_saturation_is_the_loops_count_and_offline_agrees_with_lockstep(tmp_path: Path) -> None:
    data = {
        "duration": 2.0,
        "controllers": ["paper-multi"],
        "scenarios": [{"name": "limit", "torque_limit": 15.0}],
    }
    lock = execute(_runs(data, tmp_path)[0])
    off = execute(_runs(data, tmp_path, runner="offline")[0])
    assert lock["result"] == off["result"] == "completed"
    assert lock["sat_time"] > 0.1  # it binds in the initial transient
    assert lock["sat_time"] == lock["saturated_ticks"] * 0.001  # the record's clamps are the loop's
    assert off["sat_time"] == off["saturated_ticks"] * 0.001
    # The offline runner emulates the robot's clamp: the two agree up to the f32 frames.
    for key in ("rms_h_early", "peak_h_early", "iae2", "energy", "sat_time"):
        assert off[key] == pytest.approx(lock[key], rel=2e-3), key


def test_step_window_and_derating_are_measured(serial_csv: str) -> None:
    rows = list(csv.DictReader(io.StringIO(serial_csv)))
    step = [r for r in rows if r["scenario"] == "step"]
    assert len(step) == 2
    for r in step:
        assert float(r["rms_h_step"]) > 0.0 and float(r["iae2_step"]) > 0.0
        # From 1.5 s every command is beyond the derated drive's limit; the robot's own clamp sees only some.
        assert float(r["sat_time"]) >= 0.5 > float(r["saturated_ticks"]) * 0.001
    assert all(r["rms_h_step"] == "nan" for r in rows if r["scenario"] == "random")


# --- the engine: the same rows wherever they ran; a dead worker loses no run ------------------------------------


def test_the_pool_gives_the_serial_rows(small_runs: list[RunSpec], serial_csv: str) -> None:
    ex = PoolExecutor(2)
    assert report.csv_text(run_campaign(small_runs, ex)) == serial_csv
    assert ex.resubmitted == 0 and len(ex.worker_rss) >= 1


def _kill_once(marker: str, run: RunSpec) -> dict[str, Any]:
    """Run 1 kills its own worker process, once (the marker file says it did)."""
    if run.index == 1:
        try:
            os.close(os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
        except FileExistsError:
            pass
        else:
            os.kill(os.getpid(), signal.SIGKILL)
    return execute(run)


def _always_die(x: int) -> int:
    os.kill(os.getpid(), signal.SIGKILL)
    return x  # pragma: no cover


def test_a_broken_pool_is_replaced_and_the_unfinished_runs_resubmitted(
    small_runs: list[RunSpec], serial_csv: str, tmp_path: Path
) -> None:
    marker = tmp_path / "killed"
    ex = PoolExecutor(2)
    rows = ex.map(functools.partial(_kill_once, str(marker)), small_runs)
    assert marker.exists() and ex.restarts >= 1 and ex.resubmitted >= 1
    assert report.csv_text(rows) == serial_csv


def test_a_run_that_always_kills_its_worker_ends_the_campaign() -> None:
    with pytest.raises(EngineError, match="broke 2 times in a row"):
        PoolExecutor(1, max_restarts=1).map(_always_die, [1])


@pytest.fixture(scope="module")
def dask_client() -> Iterator[Any]:
    pytest.importorskip("distributed")
    import dask
    from distributed import Client, LocalCluster

    with dask.config.set({"distributed.scheduler.allowed-failures": 5}):
        cluster: Any = LocalCluster(  # type: ignore[no-untyped-call]
            n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None, silence_logs=40
        )
        client: Any = Client(cluster)  # type: ignore[no-untyped-call]
    try:
        yield client
    finally:
        client.close()
        cluster.close()


def test_a_dask_cluster_gives_the_serial_rows(dask_client: Any, small_runs: list[RunSpec], serial_csv: str) -> None:
    from hil.campaign.engine import DaskExecutor

    ex = DaskExecutor(client=dask_client, timeout=240.0)
    assert report.csv_text(run_campaign(small_runs, ex)) == serial_csv
    assert len(ex.worker_rss) >= 1


def test_a_dask_worker_killed_mid_campaign_loses_no_run(
    dask_client: Any, small_runs: list[RunSpec], serial_csv: str
) -> None:
    from hil.campaign.engine import DaskExecutor

    pids: dict[str, int] = dask_client.run(os.getpid)
    killed: list[int] = []

    def kill_one(i: int, row: Any) -> None:
        if killed:
            return
        busy = [w for w, keys in dask_client.processing().items() if keys and w in pids]
        assert busy, "no run in flight"  # 5 runs are left: at least one worker is at work
        os.kill(pids[busy[0]], signal.SIGKILL)
        killed.append(pids[busy[0]])

    rows = run_campaign(small_runs, DaskExecutor(client=dask_client, timeout=240.0), kill_one)
    assert killed
    assert report.csv_text(rows) == serial_csv
    dask_client.wait_for_workers(2, timeout=60)  # the nanny restarted it
    assert killed[0] not in dask_client.run(os.getpid).values()


def _slow(x: float) -> float:
    time.sleep(x)
    return x


def test_a_dask_map_past_its_timeout_is_an_engine_error(dask_client: Any) -> None:
    from hil.campaign.engine import DaskExecutor

    with pytest.raises(EngineError, match=r"1 runs not done after 0\.2 s"):
        DaskExecutor(client=dask_client, timeout=0.2).map(_slow, [2.0])


# --- the command ------------------------------------------------------------------------------------------------


def test_the_command_writes_the_table_the_summary_and_the_plots(tmp_path: Path) -> None:
    spec = tmp_path / "c.toml"
    spec.write_text(
        'seed = 3\nseeds = 2\ncontrollers = ["paper-single", "paper-multi"]\n'
        '[[scenarios]]\nname = "rp"\nrandom = { payload = [0.0, 0.3] }\n'
    )
    parser = argparse.ArgumentParser(prog="wmr-rt")
    register(parser.add_subparsers())
    csv_file = tmp_path / "out" / "c.csv"
    csv_file.parent.mkdir()  # a given path's folder must exist (issue 25, item 6)
    args = parser.parse_args(
        [
            *("campaign", str(spec), "--workers", "1", "--duration", "1", "--runner", "offline"),
            *("--csv", str(csv_file), "--plots", str(tmp_path / "figs"), "--no-progress"),
        ]
    )
    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(io.StringIO()):
        assert args.func(args) == 0
    text = out.getvalue()
    assert "scenario rp" in text and "paper-multi" in text and "RMS |h~| 0-5 s [m]" in text
    assert "4 runs (offline)" in text
    lines = csv_file.read_text().splitlines()
    assert len(lines) == 5 and lines[0].startswith("index,scenario,controller,seed_index,seed,runner")
    assert (tmp_path / "figs" / "rms_h_early.png").stat().st_size > 0


# --- the fault campaign on the engine ---------------------------------------------------------------------------


def test_fault_campaign_runs_go_through_the_engine(tmp_path: Path) -> None:
    from hil.campaign.faults import RealtimeLimits, _execute_item, cases, format_table, judge, run_case
    from hil.scenario import load_scenario

    sc = load_scenario("paper-multi")
    chosen = [c for c in cases(quick=True) if c.name in ("baseline", "duplicate 10 %")]
    items = [(c, "lockstep", tmp_path / "pool", sc, 2.0, RealtimeLimits()) for c in chosen]
    (tmp_path / "pool").mkdir()
    raw = PoolExecutor(2).map(_execute_item, items)
    base = raw[0].monitor
    pooled = [
        (c, judge(c, r, sc, 2.0, None if i == 0 else base)) for i, (c, r) in enumerate(zip(chosen, raw, strict=True))
    ]
    serial_base = run_case(chosen[0], "lockstep", tmp_path, sc, 2.0)
    serial = [(chosen[0], serial_base), (chosen[1], run_case(chosen[1], "lockstep", tmp_path, sc, 2.0, base))]
    assert format_table(pooled) == format_table(serial)
    assert pooled[1][1].detected and pooled[1][1].goals_met(chosen[1])
