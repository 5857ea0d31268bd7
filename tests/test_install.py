"""The robot install (README "Installing on the robot"): the wheel of the root pyproject holds the controller alone,
installs into a fresh venv with its runtime dependencies only, and that installed ``wmr-rt run`` drives the
emulator process (from the checkout) over an slcan adapter on a pseudo-terminal.

The wheel is built from a copy of what the root pyproject packages (pyproject.toml, README.md, wmr_rt/), so the
checkout gets no build/ or egg-info from the test. The packages come from a wheelhouse, ``~/.cache/wmr-rt/wheelhouse``
(``WMR_RT_WHEELHOUSE``): builds and installs run with ``--no-index`` against it alone, so the test is hermetic (it
never downloads). ``make wheelhouse`` fills the wheelhouse (``pip download`` of the root pyproject's build
requirements and dependencies, the one step that needs an index; ``make test`` runs it when pyproject.toml changed).
"""

from __future__ import annotations

import configparser
import contextlib
import fcntl
import json
import os
import re
import shutil
import subprocess
import sys
import tomllib
import zipfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import pytest

from hil.emulator_main import spawned
from tests.rt_limits import limits

ROOT = Path(__file__).resolve().parents[1]
#: What a robot must not get with the controller: plotting, test, lint and type-check tools, the harness.
DEV_ONLY = ("matplotlib", "pytest", "hypothesis", "ruff", "mypy", "cantools", "wmr-rt-harness")
HARNESS_PACKAGES = ("hil", "tools", "ci", "firmware_model", "tests")


def wheelhouse() -> Path:
    """The cache of wheels the builds and installs of this test use (offline once filled)."""
    default = Path.home() / ".cache" / "wmr-rt" / "wheelhouse"
    return Path(os.environ.get("WMR_RT_WHEELHOUSE") or default)


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTHON")}
    env["PIP_DISABLE_PIP_VERSION_CHECK"] = "1"
    return env


def _run(cmd: Sequence[str], cwd: Path, timeout: float = 600.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(list(cmd), cwd=cwd, env=_env(), capture_output=True, text=True, timeout=timeout, check=False)


def _pip(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return _run([sys.executable, "-m", "pip", *args], cwd=cwd)


@contextlib.contextmanager
def _locked(folder: Path) -> Iterator[None]:
    folder.mkdir(parents=True, exist_ok=True)
    with (folder / ".lock").open("w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _offline(wh: Path, args: Sequence[str], needs: Sequence[str], cwd: Path) -> subprocess.CompletedProcess[str]:
    """``pip ARGS`` against the wheelhouse alone (``--no-index``), under its lock (``make wheelhouse`` takes it)."""
    with _locked(wh):
        done = _pip(*args, "--no-index", "--find-links", str(wh), cwd=cwd)
    assert done.returncode == 0, (
        f"pip {' '.join(args)} failed against the wheelhouse {wh} alone (it needs {', '.join(needs)}; "
        f"`make wheelhouse` fills it):\n{done.stdout[-2000:]}\n{done.stderr[-3000:]}"
    )
    return done


def _requires(wheel: Path) -> list[str]:
    """The wheel's Requires-Dist without extras: what a plain ``pip install`` of it installs."""
    with zipfile.ZipFile(wheel) as z:
        meta = z.read(next(n for n in z.namelist() if n.endswith(".dist-info/METADATA"))).decode()
    reqs = [line.split(":", 1)[1].strip() for line in meta.splitlines() if line.startswith("Requires-Dist:")]
    return [r for r in reqs if "extra ==" not in r]


@dataclass(frozen=True)
class Installed:
    wheel: Path
    venv: Path
    work: Path  # a folder outside the checkout, the commands' working directory

    def bin(self, name: str) -> str:
        return str(self.venv / "bin" / name)


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Installed:
    """Build the robot wheel, create a fresh venv (no pip, no site packages) and install the wheel into it."""
    base = tmp_path_factory.mktemp("install")
    src = base / "src"
    src.mkdir()
    shutil.copy2(ROOT / "pyproject.toml", src)
    shutil.copy2(ROOT / "README.md", src)
    shutil.copytree(ROOT / "wmr_rt", src / "wmr_rt", ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    build_requires = tomllib.loads((ROOT / "pyproject.toml").read_text())["build-system"]["requires"]
    wh = wheelhouse()
    dist = base / "dist"
    _offline(wh, ["wheel", "--no-deps", "--wheel-dir", str(dist), str(src)], build_requires, cwd=base)
    (wheel,) = dist.glob("wmr_rt-*.whl")
    venv = base / "robot-venv"
    made = _run([sys.executable, "-m", "venv", "--without-pip", str(venv)], cwd=base)
    assert made.returncode == 0, made.stderr
    _offline(wh, ["--python", str(venv / "bin" / "python"), "install", str(wheel)], _requires(wheel), cwd=base)
    work = base / "work"
    work.mkdir()
    return Installed(wheel=wheel, venv=venv, work=work)


def test_the_wheel_holds_wmr_rt_alone_and_names_only_its_modules(installed: Installed) -> None:
    with zipfile.ZipFile(installed.wheel) as z:
        names = z.namelist()
        eps_text = z.read(next(n for n in names if n.endswith(".dist-info/entry_points.txt"))).decode()
    top = {n.split("/", 1)[0] for n in names}
    dist_info = {t for t in top if t.endswith(".dist-info")}
    assert top - dist_info == {"wmr_rt"}, sorted(top)
    assert "wmr_rt/cli/service.py" in names and "wmr_rt/flightlog/retention.py" in names
    modules = {n[: -len(".py")].replace("/", ".").removesuffix(".__init__") for n in names if n.endswith(".py")}
    eps = configparser.ConfigParser(delimiters=("=",))
    eps.optionxform = str  # type: ignore[assignment,method-assign]
    eps.read_string(eps_text)
    targets = {(group, name): value for group in eps.sections() for name, value in eps[group].items()}
    assert targets[("console_scripts", "wmr-rt")] == "wmr_rt.cli.main:main"
    assert {"run", "log", "service"} <= {name for group, name in targets if group == "wmr_rt.commands"}
    assert not any(group == "wmr_rt.log_commands" for group, _ in targets), targets  # log plot is the harness's
    for (group, name), value in targets.items():
        module = value.split(":")[0].strip()
        assert module in modules, f"[{group}] {name} = {value}: the wheel does not ship {module}"
    requires = " ".join(_requires(installed.wheel))
    assert not any(dev in requires for dev in DEV_ONLY), requires


def test_the_fresh_venv_has_the_runtime_dependencies_only(installed: Installed) -> None:
    probe = (
        "import importlib.metadata as m, importlib.util as u, json;"
        "print(json.dumps({'dists': sorted(d.metadata['Name'].lower() for d in m.distributions()),"
        f"'found': [p for p in {list(HARNESS_PACKAGES)!r} if u.find_spec(p)]}}))"
    )
    # -I: the checkout (or any folder) is not on sys.path, and PYTHON* variables are ignored.
    done = _run([installed.bin("python"), "-I", "-c", probe], cwd=installed.work)
    assert done.returncode == 0, done.stderr
    seen = json.loads(done.stdout)
    assert {"wmr-rt", "numpy", "python-can", "pyserial", "mcap", "mcap-ros2-support", "zstandard"} <= set(
        seen["dists"]
    ), seen
    assert not set(DEV_ONLY) & set(seen["dists"]), seen["dists"]
    assert seen["found"] == [], f"the robot venv can import {seen['found']}"
    for pkg in HARNESS_PACKAGES:
        imp = _run([installed.bin("python"), "-I", "-c", f"import {pkg}"], cwd=installed.work)
        assert imp.returncode != 0 and "ModuleNotFoundError" in imp.stderr, (pkg, imp.stderr)
    # Every registered command loads (an entry point into a module not shipped would print a warning).
    helped = _run([installed.bin("wmr-rt"), "--help"], cwd=installed.work)
    assert helped.returncode == 0, helped.stderr
    assert helped.stderr == "", helped.stderr
    for cmd in ("run", "log", "service"):
        assert re.search(rf"^\s+{cmd}\s", helped.stdout, re.M), helped.stdout
    for cmd in ("sim", "demo", "bank"):
        assert not re.search(rf"^\s+{cmd}\s", helped.stdout, re.M), helped.stdout


def _robot_toml(channel: str) -> str:
    """configs/robot.toml on an slcan adapter, with the limits of a functional real-time test on this machine."""
    lim = limits("functional")
    n = lim.periods(0.001)
    text = (ROOT / "configs" / "robot.toml").read_text()
    values = {
        "interface": '"slcan"',
        "channel": json.dumps(channel),
        "sleep_after_open": "0.0",
        "watchdog_timeout": repr(lim.watchdog),
        "stale_periods": str(n),
        "heartbeat_timeout": repr(lim.heartbeat),
        "version_timeout": repr(lim.heartbeat),
        "closed_loop_timeout": repr(lim.heartbeat),
        "max_consecutive_overruns": str(n),
        "command_gap": repr(lim.tolerance),
    }
    for key, value in values.items():
        text, count = re.subn(rf"^{key} = [^#\n]*", f"{key} = {value} ", text, flags=re.M)
        assert count == 1, f"configs/robot.toml: expected one line '{key} = ...', found {count}"
    return text


def test_the_installed_run_drives_the_emulator_process_over_slcan(installed: Installed) -> None:
    lim = limits("functional")
    summary_file = installed.work / "emulator.json"
    log = installed.work / "logs" / "run.mcap"
    log.parent.mkdir(exist_ok=True)  # a given --log's folder must exist (issue 25, item 6)
    args = ("--scenario", "paper-multi", "--slcan-pty", "--watchdog", str(lim.watchdog), "--summary", str(summary_file))
    with spawned(*args, ready="SLCAN_PTY ") as (_, line):
        cfg = installed.work / "robot.toml"
        cfg.write_text(_robot_toml(line.split()[1]))
        cmd = [installed.bin("wmr-rt"), "run", "--config", str(cfg), "--duration", "3", "--json", "--log", str(log)]
        done = _run(cmd, cwd=installed.work, timeout=120.0)
    note = f"{done.stderr[-2000:]}; {lim.describe()}"
    assert done.returncode == 0, note
    summary = json.loads(done.stdout.strip().splitlines()[-1])
    assert summary["result"] == "completed", (summary, note)
    assert summary["ticks"] > 0 and summary["duration"] >= 2.9, (summary, note)
    emulator = json.loads(summary_file.read_text())
    assert [a["state"] for a in emulator["axes"]] == ["IDLE", "IDLE"], emulator  # the installed shutdown ran
    assert all(a["frames_in"] >= summary["ticks"] for a in emulator["axes"]), (emulator["axes"], summary)
    # The log tools work without the harness too.
    info = _run([installed.bin("wmr-rt"), "log", "info", str(log)], cwd=installed.work)
    assert info.returncode == 0, info.stderr
    assert "/wmr_rt/telemetry" in info.stdout, info.stdout
