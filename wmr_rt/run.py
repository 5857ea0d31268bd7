"""``wmr-rt run --config ROBOT.toml``: drive the robot over its configured bus.

A :class:`~wmr_rt.session.RobotSession` with nothing passed in: the configured bus, the system's clock, the flight
log. It opens the bus, brings both drives to closed loop, runs the loop, and — however the loop ends: its
duration, Ctrl-C, SIGTERM, an exception, a safe stop — sends zero torque and IDLE to every drive before returning.
"""

from __future__ import annotations

from pathlib import Path

from wmr_rt.control_loop import Hook
from wmr_rt.frame_io import FrameIO
from wmr_rt.robot_config import RobotConfig
from wmr_rt.session import Harness, RobotSession, RunReport, open_bus

__all__ = ["RunReport", "open_bus", "run_robot"]


def run_robot(
    cfg: RobotConfig,
    io: FrameIO | None = None,
    log: object = None,
    log_path: str | Path | None = None,
    on_tick: Hook | None = None,
    live: str = "",
) -> RunReport:
    """Run the robot; ``io`` overrides the configured bus (tests); ``log_path`` is the MCAP flight log;
    ``on_tick(t, loop)`` is called after every control tick (a harness's hook, e.g. to inject an event); ``live``:
    ``HOST:PORT`` to serve the log's channels to Foxglove (:mod:`wmr_rt.flightlog.live`)."""
    session = RobotSession(
        cfg,
        Harness(io=io, on_tick=on_tick),
        log=log,  # type: ignore[arg-type]
        log_path=log_path,
        live=live,
    )
    return session.execute()
