"""pytest plug-in for the aarch64 run (``-p ci.arm64.selection``): which tests mean something under qemu-user.

Everything runs except the groups below; each group is a rule about what a test needs, not a list of failures,
and the summary names every deselected test's group and reason (``-v`` shows them all).

- **socketcan** (the ``socketcan`` marker): AF_CAN with vcan0/vcan1 is a kernel feature; qemu-user passes socket
  calls to the host kernel, which has no CAN (``make test-socketcan`` runs them in the CAN VM).
- **host tooling** (:data:`HOST_TOOL_FILES`): the tests of tools that act on the host itself: ci.canvm boots
  kernels of the host's architecture, and the install test builds wheels and venvs with pip and venv, which the
  aarch64 sysroot does not have (its Python is Debian's python3.11 without python3-pip/python3.11-venv).
- **slow** (the ``slow`` marker, the ``paper_runs`` fixture, :data:`HOST_SLOW_FIXTURES`, and the tests and module
  fixtures in :data:`HEAVY_FILE`): the two full 160 s paper simulations, the reduced fault campaign, and every test
  or module fixture that took the host :data:`HEAVY_SECONDS` or more in a measured run of this selection
  (``make arm64-heavy`` writes the file: the closed-loop tuning, identification, friction and hybrid runs, the
  flight-log memory checks): 10-20x that under emulation; measured at load 6-8 on 2 cores, 89 tests (6 %) with
  58 % of the selection's host time.
  The same controller, simulator, drive, identification and log code runs on aarch64 in the shorter tests that do
  run, and the 5 s lockstep demo's summary is compared with the host's line for line.
- **real time** (tests that take their limits from this machine, i.e. call ``tests.rt_limits.limits`` or
  ``measure``, or run the drives or the loop against the wall clock: ``RealtimeEmulator``, ``run_realtime``,
  ``simulate_realtime``; directly, through a helper or fixture of their module, or in a script they start; or use a
  fixture of :data:`WALL_CLOCK_FIXTURES`, a Dask cluster): the loop is paced by the wall clock and judged against
  stalls measured on the machine, or the test waits for a wall-clock event or timeout. Under qemu-user the
  emulated loop is ~10x slower than the host's and misses its periods, and its timing says nothing about an
  aarch64 machine's: qemu-user cannot show timing.

With ``WMR_RT_ARM64_SHARD=K/N`` (``python -m ci.arm64 --shards N`` sets it) a process runs only shard K: the
selected test files split over N by their recorded seconds (``WMR_RT_ARM64_DURATIONS``, written after each run),
longest first onto the least loaded shard; files not yet recorded count by their number of tests.

The fuzz tests run with the ``aarch64`` hypothesis profile (:data:`PROFILE_EXAMPLES` examples, no deadline)
unless ``HYPOTHESIS_PROFILE`` names another.
"""

from __future__ import annotations

import inspect
import json
import os
import platform
import re
import types
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

#: Test files of tools that act on the host itself (see the module docstring).
HOST_TOOL_FILES = ("test_canvm.py", "test_install.py")
#: Tests and module fixtures that take the host itself 10 s or more (an order of magnitude above every other test
#: that runs here: the next is ~4 s), with their host time; under emulation each costs 100-180 s of CI's budget.
HOST_SLOW_FIXTURES: dict[str, dict[str, str]] = {
    "test_faults.py": {"campaign": "~14 s on the host: the reduced fault campaign, 20 lockstep runs"},
}
#: The tests and module fixtures that took the host HEAVY_SECONDS or more in a measured run of this selection
#: (``{"tests": {nodeid: s}, "fixtures": {file: {fixture: s}}}``), written by ``make arm64-heavy``
#: (:data:`MEASURE_ENV`); a name no longer collected is harmless here and caught by tests/test_arm64.py.
HEAVY_FILE = Path(__file__).with_name("heavy.json")
HEAVY_SECONDS = 3.0
#: With this set to a JSON path, a host run of this selection (heavy tests included) records each test's seconds and
#: the module fixtures its set-up built, to that path, for :func:`heavy_from_measure`.
MEASURE_ENV = "WMR_RT_ARM64_MEASURE"
#: The module whose functions a real-time test uses to take its limits from this machine.
RT_MODULE = "tests.rt_limits"
RT_FUNCTIONS = ("limits", "measure")
#: What runs the drives' emulation or the loop against the wall clock (hil.emulator's thread, hil.hil_run's and
#: tests.paced_rig's real-time runs, and hil.emulator_main.spawned: the emulator as its own process, on the wall clock
#: unless told --lockstep, which only the socketcan tests do).
WALL_CLOCK_NAMES = ("RealtimeEmulator", "run_realtime", "simulate_realtime", "spawned")
_SCRIPT_CALL = re.compile(r"\b(?:" + "|".join(WALL_CLOCK_NAMES) + r")\(|\b" + RT_MODULE.replace(".", r"\.") + r"\b")
#: Fixtures whose services run on wall-clock timeouts, with the reason (the tests that use them are real time here).
WALL_CLOCK_FIXTURES: dict[str, str] = {
    "dask_client": (
        "a Dask LocalCluster: nanny-supervised worker processes whose heartbeats, restarts and task timeouts are"
        " wall-clock; under emulation a worker takes ~10 s to start and a killed one's restart raced its nanny's close"
    ),
}
#: How deep the scan follows helpers of the test's module (test -> helper -> helper ...).
DEPTH = 4
#: The hypothesis profile of the aarch64 run (the fuzz modules load ``$HYPOTHESIS_PROFILE``, default ``ci``).
PROFILE = "aarch64"
PROFILE_EXAMPLES = 30


@dataclass(frozen=True)
class Group:
    name: str
    reason: str
    applies: Callable[[Any], bool]


def _marked(name: str) -> Callable[[Any], bool]:
    return lambda item: item.get_closest_marker(name) is not None


def _in_files(names: Sequence[str]) -> Callable[[Any], bool]:
    return lambda item: item.path.name in names


@dataclass(frozen=True)
class Heavy:
    """The measured heavy tests (node ids) and module fixtures (per test file name) with their host seconds."""

    tests: Mapping[str, float]
    fixtures: Mapping[str, Mapping[str, float]]


def read_heavy(path: Path = HEAVY_FILE) -> Heavy:
    """:data:`HEAVY_FILE`'s lists; a missing file is none, a malformed one an error naming the file."""
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        return Heavy({}, {})
    except (OSError, ValueError) as exc:
        raise pytest.UsageError(f"{path}: not a heavy-test list ({exc})") from exc
    if (
        not isinstance(data, dict)
        or not isinstance(data.get("tests"), dict)
        or not isinstance(data.get("fixtures"), dict)
    ):
        raise pytest.UsageError(f'{path}: expected {{"tests": {{...}}, "fixtures": {{...}}}}')
    return Heavy(
        {str(k): float(v) for k, v in data["tests"].items()},
        {str(f): {str(k): float(v) for k, v in d.items()} for f, d in data["fixtures"].items()},
    )


_HEAVY: list[Heavy] = []


def heavy() -> Heavy:
    if not _HEAVY:
        _HEAVY.append(Heavy({}, {}) if os.environ.get(MEASURE_ENV) else read_heavy())
    return _HEAVY[0]


def _slow(item: Any) -> bool:
    names = getattr(item, "fixturenames", ())
    if item.get_closest_marker("slow") is not None or "paper_runs" in names:
        return True
    found = heavy()
    if item.nodeid in found.tests:
        return True
    fixtures = {**HOST_SLOW_FIXTURES.get(item.path.name, {}), **found.fixtures.get(item.path.name, {})}
    return any(name in fixtures for name in names)


def heavy_from_measure(measured: Mapping[str, Any], threshold: float = HEAVY_SECONDS) -> dict[str, Any]:
    """The heavy list from a measured run (``{"tests": {nodeid: {"setup": s, "call": s, "teardown": s, "built":
    [fixture, ...]}}}``): a test whose call and teardown took ``threshold`` or more, and the module fixtures built in
    a set-up that took ``threshold`` or more (a test whose set-up alone was heavy but built none is listed itself)."""
    tests: dict[str, float] = {}
    fixtures: dict[str, dict[str, float]] = {}
    for nodeid, m in measured["tests"].items():
        setup, rest = float(m.get("setup", 0.0)), float(m.get("call", 0.0)) + float(m.get("teardown", 0.0))
        built = list(m.get("built", ()))
        if setup >= threshold and built:
            for name in built:
                fixtures.setdefault(Path(file_of(nodeid)).name, {})[name] = round(setup, 1)
            setup = 0.0
        if setup + rest >= threshold:
            tests[nodeid] = round(setup + rest, 1)
    return {
        "threshold_s": threshold,
        "tests": dict(sorted(tests.items())),
        "fixtures": {f: dict(sorted(d.items())) for f, d in sorted(fixtures.items())},
    }


def paced_by_the_wall_clock(func: Any, depth: int = DEPTH, seen: set[int] | None = None) -> bool:
    """Whether ``func`` runs something in real time: calls ``tests.rt_limits.limits``/``measure`` (its limits taken
    from this machine's stalls), or one of :data:`WALL_CLOCK_NAMES`, or starts a script (a module-level string it
    names) that calls one; through a global, an import inside it, or a function of its module that does (followed
    ``depth`` calls deep; lambdas and nested functions included)."""
    seen = set() if seen is None else seen
    func = inspect.unwrap(func)
    code = getattr(func, "__code__", None)
    if code is None or id(code) in seen or depth < 0:
        return False
    seen.add(id(code))
    return _code_paced(code, getattr(func, "__module__", None), getattr(func, "__globals__", {}), depth, seen)


def _code_paced(
    code: types.CodeType, module: str | None, namespace: dict[str, Any], depth: int, seen: set[int]
) -> bool:
    names = code.co_names
    if RT_MODULE in names and any(fn in names for fn in RT_FUNCTIONS):
        return True  # from tests.rt_limits import limits (inside the function)
    if any(name in WALL_CLOCK_NAMES for name in names):
        return True
    for name in names:
        obj = namespace.get(name)
        if obj is None:
            continue
        if getattr(obj, "__module__", None) == RT_MODULE and getattr(obj, "__name__", None) in RT_FUNCTIONS:
            return True
        if isinstance(obj, types.ModuleType) and obj.__name__ == RT_MODULE and any(fn in names for fn in RT_FUNCTIONS):
            return True  # from tests import rt_limits; rt_limits.limits(...)
        if isinstance(obj, str) and _SCRIPT_CALL.search(obj):
            return True  # a script the test runs in a child process
        local = isinstance(obj, types.FunctionType) and obj.__module__ == module
        if local and paced_by_the_wall_clock(obj, depth - 1, seen):
            return True
    for const in code.co_consts:  # nested functions, lambdas, comprehensions
        if isinstance(const, types.CodeType) and id(const) not in seen:
            seen.add(id(const))
            if _code_paced(const, module, namespace, depth, seen):
                return True
    return False


def _real_time(item: Any) -> bool:
    if any(name in WALL_CLOCK_FIXTURES for name in getattr(item, "fixturenames", ())):
        return True
    funcs = [getattr(item, "function", None)]
    info = getattr(item, "_fixtureinfo", None)
    for defs in (getattr(info, "name2fixturedefs", None) or {}).values():
        funcs += [d.func for d in defs if getattr(d, "func", None) is not None]
    return any(f is not None and paced_by_the_wall_clock(f) for f in funcs)


GROUPS: tuple[Group, ...] = (
    Group(
        "socketcan",
        "needs AF_CAN (vcan0/vcan1): qemu-user uses the host kernel, which has no CAN",
        _marked("socketcan"),
    ),
    Group(
        "host tooling",
        "tests a tool that acts on the host (CAN VM kernels, pip/venv installs)",
        _in_files(HOST_TOOL_FILES),
    ),
    Group(
        "slow",
        f"the 160 s paper runs and the tests and fixtures that took the host >= {HEAVY_SECONDS:g} s"
        " (ci/arm64/heavy.json; 10-20x here)",
        _slow,
    ),
    Group(
        "real time",
        "paced by the wall clock (rt_limits, RealtimeEmulator, run_realtime, Dask): qemu-user cannot show timing",
        _real_time,
    ),
)


def split(items: Iterable[Any], groups: Sequence[Group] = GROUPS) -> tuple[list[Any], dict[str, list[Any]]]:
    """The items to run, and the deselected ones by group (an item goes to the first group that applies)."""
    keep: list[Any] = []
    dropped: dict[str, list[Any]] = {g.name: [] for g in groups}
    for item in items:
        group = next((g for g in groups if g.applies(item)), None)
        if group is None:
            keep.append(item)
        else:
            dropped[group.name].append(item)
    return keep, dropped


# --- shards: the selected tests split by file over concurrent pytest processes ---------------------------------

SHARD_ENV = "WMR_RT_ARM64_SHARD"  # "K/N": this process runs shard K (1-based) of N
DURATIONS_ENV = "WMR_RT_ARM64_DURATIONS"  # a JSON file {test file: seconds}, read to balance, updated after a run


def parse_shard(text: str) -> tuple[int, int]:
    """``"2/3"`` -> (2, 3)."""
    k, slash, n = text.partition("/")
    if not slash or not k.isdigit() or not n.isdigit() or not 1 <= int(k) <= int(n):
        raise ValueError(f"{SHARD_ENV} must be K/N with 1 <= K <= N, got {text!r}")
    return int(k), int(n)


def file_of(nodeid: str) -> str:
    return nodeid.split("::", 1)[0]


def weights(counts: Mapping[str, int], seconds: Mapping[str, float]) -> dict[str, float]:
    """Each file's expected cost: its recorded seconds, else its test count times the mean seconds per test of the
    recorded files (plain test counts when nothing is recorded)."""
    known = {f: seconds[f] for f in counts if f in seconds}
    per_test = sum(known.values()) / sum(counts[f] for f in known) if known else 1.0
    return {f: known.get(f, counts[f] * per_test) for f in counts}


def assign(costs: Mapping[str, float], n: int) -> list[list[str]]:
    """Files into ``n`` shards, longest first onto the least loaded (LPT); deterministic for the same costs."""
    shards: list[list[str]] = [[] for _ in range(n)]
    load = [0.0] * n
    for name in sorted(costs, key=lambda f: (-costs[f], f)):
        i = min(range(n), key=lambda j: (load[j], j))
        shards[i].append(name)
        load[i] += costs[name]
    return shards


def read_durations(path: Path) -> dict[str, float]:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return {str(k): float(v) for k, v in data.items()} if isinstance(data, dict) else {}


def merge_durations(path: Path, measured: Mapping[str, float]) -> None:
    """Record this run's seconds per file (under a lock: the shards finish at about the same time)."""
    import fcntl

    path.parent.mkdir(parents=True, exist_ok=True)
    with (path.parent / f".{path.name}.lock").open("a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        data = read_durations(path)
        data.update({f: round(s, 2) for f, s in measured.items()})
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(dict(sorted(data.items())), indent=0) + "\n")
        tmp.replace(path)


_DESELECTED: dict[str, list[str]] = {}
_SHARD_NOTE: list[str] = []
_MEASURED: dict[str, float] = {}


def _hypothesis_profile() -> None:
    """Register the ``aarch64`` profile and make it the default: the fuzz modules' ``ci`` profile (300 examples)
    costs minutes per test under emulation; the properties are checked on the host at full depth, here with
    PROFILE_EXAMPLES examples each and no deadline (hypothesis's deadline is a timing check)."""
    try:
        from hypothesis import HealthCheck, settings
    except ImportError:
        return
    settings.register_profile(
        PROFILE, max_examples=PROFILE_EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow]
    )
    os.environ.setdefault("HYPOTHESIS_PROFILE", PROFILE)


def pytest_configure(config: pytest.Config) -> None:
    _hypothesis_profile()


def pytest_report_header(config: pytest.Config) -> str:
    return f"aarch64 selection (ci.arm64.selection): platform.machine()={platform.machine()}"


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    keep, dropped = split(items)
    if len(keep) != len(items):
        config.hook.pytest_deselected(items=[i for group in dropped.values() for i in group])
        _DESELECTED.clear()
        _DESELECTED.update({name: [i.nodeid for i in group] for name, group in dropped.items()})
    shard = os.environ.get(SHARD_ENV)
    if shard:
        # The other shards' tests are theirs, not deselected: each shard's summary counts only its own.
        k, n = parse_shard(shard)
        counts: dict[str, int] = {}
        for item in keep:
            counts[file_of(item.nodeid)] = counts.get(file_of(item.nodeid), 0) + 1
        recorded = read_durations(Path(os.environ[DURATIONS_ENV])) if os.environ.get(DURATIONS_ENV) else {}
        costs = weights(counts, recorded)
        mine = set(assign(costs, n)[k - 1])
        keep = [i for i in keep if file_of(i.nodeid) in mine]
        estimate = sum(costs[f] for f in mine)
        basis = "recorded seconds" if any(f in recorded for f in mine) else "test counts"
        _SHARD_NOTE[:] = [f"shard {k}/{n}: {len(mine)} files, {len(keep)} tests (balanced by {basis}, ~{estimate:.0f})"]
    items[:] = keep


_PER_TEST: dict[str, dict[str, Any]] = {}


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_setup(item: pytest.Item) -> Any:
    if not os.environ.get(MEASURE_ENV):
        yield
        return
    info = getattr(item, "_fixtureinfo", None)
    defs = [d for ds in (getattr(info, "name2fixturedefs", None) or {}).values() for d in ds]
    # The tests' own module (or wider) fixtures not yet built: those this set-up builds, and so pays for (pytest's
    # own, such as tmp_path_factory, stay out: every test that takes a tmp_path would go with them).
    unbuilt = [
        d.argname
        for d in defs
        if d.scope != "function"
        and getattr(d, "cached_result", None) is None
        and str(getattr(getattr(d, "func", None), "__module__", "")).startswith("tests")
    ]
    yield
    built = [d.argname for d in defs if d.argname in unbuilt and getattr(d, "cached_result", None) is not None]
    _PER_TEST.setdefault(item.nodeid, {})["built"] = sorted(set(built))


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    name = file_of(report.nodeid)
    _MEASURED[name] = _MEASURED.get(name, 0.0) + report.duration
    if os.environ.get(MEASURE_ENV):
        _PER_TEST.setdefault(report.nodeid, {})[report.when] = round(report.duration, 3)


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    measure = os.environ.get(MEASURE_ENV)
    if measure and _PER_TEST:
        Path(measure).write_text(json.dumps({"tests": _PER_TEST}, indent=1, sort_keys=True) + "\n")
    target = os.environ.get(DURATIONS_ENV)
    if target and _MEASURED and exitstatus in (0, 1):  # a run that went to its end (1: some tests failed)
        merge_durations(Path(target), _MEASURED)


def pytest_terminal_summary(terminalreporter: Any, config: pytest.Config) -> None:
    for line in _SHARD_NOTE:
        terminalreporter.write_line(line)
    if not _DESELECTED:
        return
    reasons = {g.name: g.reason for g in GROUPS}
    terminalreporter.write_sep("-", "deselected on aarch64 (ci/arm64/selection.py)")
    verbose = config.getoption("verbose", 0) > 0
    for name, ids in _DESELECTED.items():
        terminalreporter.write_line(f"{name}: {len(ids)} ({reasons[name]})")
        if verbose:
            for nodeid in ids:
                terminalreporter.write_line(f"    {nodeid}")
