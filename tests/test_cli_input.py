"""Bad input on every command line: one line naming what is wrong and exit status 2, never a traceback.

The explicit cases are the ones found by hand (issue "No traceback for bad input, anywhere"); the hypothesis tests
build argument lists for ``wmr-rt sim``, ``demo``, ``log``, ``run`` and ``python -m hil.emulator_main`` from valid
and hostile tokens. Runs that would take long or open a bus are cut at the point where they would start (the
validation stage is the subject); ``sim`` runs for real, with its duration capped to a few periods.
"""

from __future__ import annotations

import contextlib
import io
import math
import os
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

import hil.cli.demo
import hil.cli.sim
import hil.hil_run
import hil.simulator
import wmr_rt.cli.run
from hil import emulator_main
from hil.scenario import load_scenario
from hil.simulator import SimulationError, simulate
from wmr_rt.cli.main import main

settings.register_profile("ci", max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("long", max_examples=10_000, deadline=None, suppress_health_check=list(HealthCheck))
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

ROOT = Path(__file__).resolve().parent.parent


def call(fn: Callable[[Sequence[str]], int], argv: Sequence[str]) -> tuple[int, str]:
    """``fn(argv)`` as a process would see it: its exit status and what it wrote to stderr."""
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            code: Any = fn(argv)
        except SystemExit as exc:
            code = exc.code
    return (0 if code is None else code), err.getvalue()


def assert_one_line_error(code: int, err: str, *needles: str) -> None:
    assert code == 2, err
    assert "Traceback" not in err
    last = err.strip().splitlines()[-1]
    assert "error: " in last, err
    for n in needles:
        assert n in last, last


@pytest.fixture
def afile(tmp_path: Path) -> Path:
    p = tmp_path / "afile"
    p.write_text("x")
    return p


# --- the emulator process ------------------------------------------------------------------------------------


def test_emulator_help_prints(capsys: pytest.CaptureFixture[str]) -> None:
    code, _ = call(emulator_main.main, ["--help"])  # a '%' in a help string crashed the formatter
    assert code == 0


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--slcan-pty", "--fault", "meteor"], "unknown fault 'meteor'"),
        (["--slcan-pty", "--scenario", "nosuch"], "nosuch: no such scenario"),
        (["--slcan-pty", "--fault", "node_error:error=0x1ffffffff"], "error: error bits"),
        (["--slcan-pty", "--fault", "node_error:error=-1"], "'node_error:error=-1'"),
        (["--slcan-pty", "--watchdog", "nan"], "--watchdog"),
        (["--slcan-pty", "--watchdog", "-1"], "--watchdog"),
        (["--slcan-pty", "--encoder-period", "0"], "--encoder-period"),
        (["--slcan-pty", "--encoder-period", "inf"], "--encoder-period"),
        (["--slcan-pty", "--truth", "t.npy"], "--truth needs --lockstep"),
        (["--socketcan", "no-such-can9"], "no-such-can9"),
    ],
)
def test_emulator_refuses_bad_input_in_one_line(argv: list[str], needle: str) -> None:
    assert_one_line_error(*call(emulator_main.main, argv), needle)


def test_emulator_refuses_an_unwritable_summary_before_it_starts(afile: Path) -> None:
    code, err = call(emulator_main.main, ["--slcan-pty", "--summary", str(afile / "s.json")])
    assert_one_line_error(code, err, "--summary file")


def test_emulator_check_validates_and_exits() -> None:
    assert call(emulator_main.main, ["--slcan-pty", "--fault", "loss:rate=0.1", "--check"])[0] == 0


# --- durations, output paths, the demo's log -------------------------------------------------------------------


@pytest.mark.parametrize("command", [["sim", "line"], ["demo"]])
@pytest.mark.parametrize("value", ["-1", "0", "nan", "inf", "1e400", "-0"])
def test_durations_are_refused_in_one_line(command: list[str], value: str) -> None:
    code, err = call(
        main,
        [*command, "--duration", value, "--no-progress"] if command[0] == "sim" else [*command, "--duration", value],
    )
    assert_one_line_error(code, err, "argument --duration")


@pytest.mark.parametrize("command", [["sim", "line", "--no-progress"], ["demo", "--log", "none"]])
def test_a_duration_whose_record_does_not_fit_is_refused(command: list[str]) -> None:
    assert_one_line_error(*call(main, [*command, "--duration", "1e12"]), "record of", "memory")


def _no_run(*args: Any, **kwargs: Any) -> Any:
    raise AssertionError("the run started before its outputs were checked")


@pytest.mark.parametrize(
    ("option", "target", "needle"),
    [
        ("--csv", "{dir}", "is a directory"),
        ("--csv", "{file}/x.csv", "is not a folder"),
        ("--log", "{dir}", "is a directory"),
        ("--log", "{file}/x.mcap", "is not a folder"),
        ("--plots", "{file}", "is a file, not a folder"),
    ],
)
def test_sim_outputs_are_checked_before_the_run(
    option: str, target: str, needle: str, tmp_path: Path, afile: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(hil.cli.sim, "simulate", _no_run)
    path = target.format(dir=tmp_path, file=afile)
    code, err = call(main, ["sim", "line", "--duration", "0.01", "--no-progress", option, path])
    assert_one_line_error(code, err, needle)


def test_sim_csv_on_a_full_disk_is_one_line() -> None:
    code, err = call(main, ["sim", "line", "--duration", "0.01", "--no-progress", "--csv", "/dev/full"])
    assert_one_line_error(code, err, "/dev/full", "No space left on device")


@pytest.mark.parametrize(("target", "needle"), [("{dir}", "is a directory"), ("{file}/x.mcap", "is not a folder")])
def test_demo_log_is_checked_before_the_run(
    target: str, needle: str, tmp_path: Path, afile: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(hil.cli.demo, "run_lockstep", _no_run)
    code, err = call(main, ["demo", "--duration", "0.01", "--log", target.format(dir=tmp_path, file=afile)])
    assert_one_line_error(code, err, needle)


@pytest.mark.parametrize("value", ["none", ""])
def test_demo_log_none_writes_no_file(value: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    seen: dict[str, Any] = {}
    real = hil.hil_run.run_lockstep

    def spy(*args: Any, **kwargs: Any) -> Any:
        seen.update(kwargs)
        return real(*args, **kwargs)

    monkeypatch.setattr(hil.cli.demo, "run_lockstep", spy)
    assert call(main, ["demo", "--duration", "0.05", "--log", value])[0] == 0
    assert seen["log_path"] is None
    assert list(tmp_path.iterdir()) == []


def test_demo_numerical_blow_up_is_one_line(monkeypatch: pytest.MonkeyPatch) -> None:
    def overflow(*args: Any, **kwargs: Any) -> Any:
        raise OverflowError(34, "Numerical result out of range")

    monkeypatch.setattr(hil.cli.demo, "run_lockstep", overflow)
    assert_one_line_error(*call(main, ["demo", "--duration", "0.05", "--log", "none"]), "paper-multi", "blew up")


def test_simulator_blow_up_names_the_scenario_and_the_time() -> None:
    sc = load_scenario("line")

    def kick(k: int, ctrl: Any, plant: Any) -> None:
        if k == 3:
            plant.phi = math.inf  # the plant's state leaves the domain of cos

    with pytest.raises(SimulationError, match=r"line\.toml: the simulation blew up numerically at t = 0\.003 s"):
        simulate(sc, duration=0.01, on_step=kick)


def test_sim_blow_up_is_one_line(monkeypatch: pytest.MonkeyPatch) -> None:
    real = hil.simulator.simulate

    def kicked(sc: Any, **kw: Any) -> Any:
        def kick(k: int, ctrl: Any, plant: Any) -> None:
            if k == 2:
                plant.phi = math.inf

        return real(sc, on_step=kick, **kw)

    monkeypatch.setattr(hil.cli.sim, "simulate", kicked)
    code, err = call(main, ["sim", "line", "--duration", "0.01", "--no-progress"])
    assert_one_line_error(code, err, "line.toml", "blew up numerically")


@pytest.mark.parametrize(
    ("option", "value"),
    [("--priority", "0"), ("--priority", "100"), ("--cpu", "-1"), ("--cpu", "4096"), ("--spin", "-1")],
)
def test_real_time_options_are_range_checked(option: str, value: str) -> None:
    code, err = call(main, ["sim", "line", "--realtime", "--rt", "--duration", "0.01", option, value])
    assert_one_line_error(code, err, f"argument {option}")


def test_fault_campaign_refuses_an_unwritable_out_folder(afile: Path) -> None:
    from tools import fault_campaign

    assert_one_line_error(*call(fault_campaign.main, ["--out", str(afile)]), "--out folder")


# --- fuzzing the command lines -----------------------------------------------------------------------------------

NUMBERS = ["nan", "inf", "-inf", "-1", "0", "-0", "1e400", "1e-400", "0x10", "1e9", "abc", "", "0.01", "0.002"]
FAULTS = [
    "meteor",
    "loss:rate=0.1",
    "loss:rate=2",
    "loss:rate=nan",
    "node_error:error=0x1ffffffff",
    "node_error:error=-1",
    "node_error:error=0",
    "silent:node=99",
    "silent:rate=0.5",
    "payload:factor=1e-300",
    "saturation:limit=1e400",
    "latency:delay=-1",
    "loss:seed=-1",
    "loss:rate=0.1,rate=0.2",
    "loss:kind=silent",
    "corrupt:mode=xyz",
    "loss:start=" + "9" * 400,
    "loss:",
    ":",
    "",
]


class RunStartedError(Exception):
    """The command passed its validation and would start its run (a bus, a long run) here."""


def _reached(*args: Any, **kwargs: Any) -> Any:
    event("validated: the run would start")
    raise RunStartedError


@contextlib.contextmanager
def _patched(*targets: tuple[Any, str, Any]) -> Iterator[None]:
    saved = [(obj, name, getattr(obj, name)) for obj, name, _ in targets]
    try:
        for obj, name, value in targets:
            setattr(obj, name, value)
        yield
    finally:
        for obj, name, value in saved:
            setattr(obj, name, value)


@pytest.fixture(scope="module")
def paths(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    d = tmp_path_factory.mktemp("fuzz")
    afile = d / "afile"
    afile.write_text("x")
    log = d / "tiny.mcap"
    assert main(["sim", "line", "--duration", "0.02", "--no-progress", "--log", str(log)]) == 0
    bad_toml = d / "bad.toml"
    bad_toml.write_text("[robot\n")
    return {
        "dir": str(d),
        "file": str(afile),
        "under_file": str(afile / "x.out"),
        "missing_folder": str(d / "no" / "such" / "folder" / "x.out"),
        "proc": "/proc/no-such-dir/x.out",
        "full": "/dev/full",
        "log": str(log),
        "bad_toml": str(bad_toml),
        "text": str(afile),
    }


def _path_token(paths: dict[str, str], exclude: Sequence[str] = ()) -> st.SearchStrategy[str]:
    return st.sampled_from([v for k, v in paths.items() if k not in exclude])


def _argv(
    draw: Any, head: list[str], options: dict[str, st.SearchStrategy[str] | None], positional: st.SearchStrategy[str]
) -> list[str]:
    """``head``, then a few positionals and options (a value strategy, or None for a flag), in random order."""
    argv = list(head)
    items: list[list[str]] = [[draw(positional)] for _ in range(draw(st.integers(0, 2)))]
    for _ in range(draw(st.integers(0, 5))):
        name = draw(st.sampled_from(sorted(options)))
        value = options[name]
        items.append([name] if value is None else [name, draw(value)])
    if draw(st.booleans()):
        items.append([draw(st.sampled_from(["--nosuch", "-x", "--", "--duration=1", "-h"]))])
    for part in draw(st.permutations(items)):
        argv.extend(part)
    return argv


def _check(code: int, err: str) -> None:
    event(f"exit {code}")
    assert code in (0, 2), (code, err)
    if code == 2:
        assert "Traceback" not in err, err
        assert err.strip(), "exit 2 without a word"


def _capped_simulate(sc: Any, duration: float | None = None, **kw: Any) -> Any:
    # A few periods: the subject is the command line around the run, not the run.
    return _REAL_SIMULATE(sc, duration=min(duration or 0.005, 0.005), **kw)


_REAL_SIMULATE = hil.simulator.simulate


@st.composite
def sim_argv(draw: Any, paths: dict[str, str]) -> list[str]:
    out = _path_token(paths, exclude=("log",))
    options: dict[str, st.SearchStrategy[str] | None] = {
        "--duration": st.sampled_from(NUMBERS),
        "--csv": out,
        "--log": st.sampled_from([paths["dir"], paths["under_file"], paths["proc"], paths["full"]]),
        "--plots": st.sampled_from([paths["file"], paths["under_file"], paths["proc"], paths["full"]]),
        "--no-progress": None,
        "--realtime": None,
        "--rt": None,
        "--priority": st.sampled_from([*NUMBERS, "80", "100"]),
        "--cpu": st.sampled_from([*NUMBERS, "999"]),
        "--spin": st.sampled_from(NUMBERS),
    }
    positional = st.sampled_from(["line", "circle", "nosuch", paths["dir"], paths["bad_toml"], paths["full"]])
    return _argv(draw, ["sim", "--no-progress"], options, positional)


@given(data=st.data())
def test_fuzz_sim(paths: dict[str, str], data: st.DataObject) -> None:
    argv = data.draw(sim_argv(paths), label="argv")
    with (
        _patched(
            (hil.cli.sim, "simulate", _capped_simulate),
            (hil.cli.sim, "_run_realtime", _reached),
        ),
        contextlib.suppress(RunStartedError),
    ):
        _check(*call(main, argv))


@st.composite
def demo_argv(draw: Any, paths: dict[str, str]) -> list[str]:
    options: dict[str, st.SearchStrategy[str] | None] = {
        "--duration": st.sampled_from(NUMBERS),
        "--protocol": st.sampled_from(["0.5", "0.6", "0.7", ""]),
        "--realtime": None,
        "--log": st.sampled_from(["none", "", *[v for k, v in paths.items() if k not in ("log", "text")]]),
        "--fault": st.sampled_from(FAULTS),
    }
    positional = st.sampled_from(["paper-multi", "line", "nosuch", paths["dir"], paths["bad_toml"]])
    return _argv(draw, ["demo"], options, positional)


@given(data=st.data())
def test_fuzz_demo(paths: dict[str, str], data: st.DataObject) -> None:
    argv = data.draw(demo_argv(paths), label="argv")
    stubs = ((hil.cli.demo, "run_lockstep", _reached), (hil.cli.demo, "run_realtime", _reached))
    with _patched(*stubs), contextlib.suppress(RunStartedError):
        _check(*call(main, argv))


@st.composite
def log_argv(draw: Any, paths: dict[str, str]) -> list[str]:
    files = _path_token(paths)  # /dev/full too: the reader refuses it by its magic, without reading on
    sub = draw(st.sampled_from(["info", "frames", "export", "nosuch"]))
    options: dict[str, st.SearchStrategy[str] | None] = {
        "--delta": None,
        "--filter": st.sampled_from(["0x1:0x1f", "zz", ":", "1:2:3", "-1:0", "0x" + "f" * 20 + ":1"]),
        "--protocol": st.sampled_from(["0.5", "0.6", "x"]),
        "--limit": st.sampled_from(NUMBERS),
        "--csv": _path_token(paths, exclude=("log",)),
    }
    return _argv(draw, ["log", sub], options, files)


@given(data=st.data())
def test_fuzz_log(paths: dict[str, str], data: st.DataObject) -> None:
    argv = data.draw(log_argv(paths), label="argv")
    _check(*call(main, argv))


@st.composite
def run_argv(draw: Any, paths: dict[str, str]) -> list[str]:
    configs = st.sampled_from(  # /dev/full too: the loader refuses a file that is not regular
        [str(ROOT / "configs/robot.toml"), "nosuch.toml", paths["dir"], paths["bad_toml"], paths["file"], paths["full"]]
    )
    options: dict[str, st.SearchStrategy[str] | None] = {
        "--config": configs,
        "--duration": st.sampled_from(NUMBERS),
        "--channel": st.sampled_from(["vcan0", "", "x" * 40]),
        "--rt": None,
        "--json": None,
        "--log": st.sampled_from(["none", *[v for k, v in paths.items() if k not in ("log", "text")]]),
    }
    return _argv(draw, ["run"], options, st.sampled_from(["extra"]))


@given(data=st.data())
def test_fuzz_run(paths: dict[str, str], data: st.DataObject) -> None:
    argv = data.draw(run_argv(paths), label="argv")
    with _patched((wmr_rt.cli.run, "run_robot", _reached)), contextlib.suppress(RunStartedError):
        _check(*call(main, argv))


@st.composite
def emulator_argv(draw: Any, paths: dict[str, str]) -> list[str]:
    options: dict[str, st.SearchStrategy[str] | None] = {
        "--scenario": st.sampled_from(["paper-multi", "line", "nosuch", paths["dir"], paths["bad_toml"]]),
        "--protocol": st.sampled_from(["0.5", "0.6", "1"]),
        "--slcan-pty": None,
        "--socketcan": st.sampled_from(["vcan0", ""]),
        "--lockstep": st.sampled_from(["vcan1", ""]),
        "--fault": st.sampled_from(FAULTS),
        "--truth": _path_token(paths),
        "--summary": _path_token(paths),
        "--watchdog": st.sampled_from(NUMBERS),
        "--encoder-period": st.sampled_from(NUMBERS),
    }
    # --check: validate and exit (a valid command line would otherwise serve until SIGTERM).
    return [*_argv(draw, [], options, st.sampled_from(["extra"])), "--check"]


@given(data=st.data())
def test_fuzz_emulator(paths: dict[str, str], data: st.DataObject) -> None:
    argv = data.draw(emulator_argv(paths), label="argv")
    _check(*call(emulator_main.main, argv))
