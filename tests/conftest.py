"""Shared helpers: scenario variants built from the shipped files."""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

import pytest

from hil.scenario import Scenario, load_scenario_data, scenario_from_dict


def scenario_dict(name: str) -> dict[str, Any]:
    """The parsed TOML of a shipped scenario (a fresh copy to modify)."""
    return load_scenario_data(name)


def variant(name: str, edit: Callable[[dict[str, Any]], None]) -> Scenario:
    """A shipped scenario with ``edit`` applied to its parsed tables."""
    data = scenario_dict(name)
    edit(data)
    return scenario_from_dict(data, f"{name}-variant.toml")


@pytest.fixture(scope="session")
def paper_runs() -> dict[str, Any]:
    """The two full 160 s paper runs, computed once for the whole session."""
    from hil.scenario import load_scenario
    from hil.simulator import simulate

    return {name: simulate(load_scenario(name)) for name in ("paper-single", "paper-multi")}


# --- SocketCAN --------------------------------------------------------------------------------------------------
# Tests marked ``socketcan`` need AF_CAN with vcan0 and vcan1 up. Outside a kernel with CAN they skip ("no AF_CAN");
# ``make test`` runs them inside a VM (ci.canvm), which sets WMR_RT_REQUIRE_SOCKETCAN=1: there a missing vcan is
# a failure, never a skip.
SOCKETCAN_CHANNELS = ("vcan0", "vcan1")


def socketcan_problem() -> str | None:
    """Why SocketCAN tests cannot run here (None when AF_CAN sockets bind to vcan0 and vcan1)."""
    import socket

    af_can = getattr(socket, "AF_CAN", None)
    if af_can is None:
        return "no AF_CAN: this Python was built without it"
    for channel in SOCKETCAN_CHANNELS:
        try:
            with socket.socket(af_can, socket.SOCK_RAW, socket.CAN_RAW) as s:
                s.bind((channel,))
        except OSError as exc:
            return f"no AF_CAN with {channel} here ({exc})"
    return None


@pytest.fixture(autouse=True)
def _socketcan_gate(request: pytest.FixtureRequest) -> None:
    if request.node.get_closest_marker("socketcan") is None:
        return
    problem = socketcan_problem()
    if problem is None:
        return
    if os.environ.get("WMR_RT_REQUIRE_SOCKETCAN") == "1":
        pytest.fail(f"SocketCAN required here (WMR_RT_REQUIRE_SOCKETCAN=1) but unusable: {problem}")
    pytest.skip(problem)


def pytest_terminal_summary(terminalreporter: Any) -> None:
    """Say which limits the real-time tests used, and the stalls they were derived from (tests/rt_limits.py)."""
    from tests import rt_limits

    used = rt_limits.used()
    if used:
        terminalreporter.write_sep("-", "real-time test limits (tests/rt_limits.py)")
        for line in used:
            terminalreporter.write_line(line)
        ends = rt_limits.outcomes()
        stops = [e for e in ends if e != rt_limits.COMPLETED]
        terminalreporter.write_line(f"judged runs: {len(ends) - len(stops)} completed, {len(stops)} stopped by a stall")
        for line in stops:
            terminalreporter.write_line(f"  {line}")
