"""The drive family a configuration chooses (``[drive] protocol``), built over its link (issue 29, D88).

:func:`make_drive` is the one place a configuration's family becomes a :class:`~wmr_rt.drive.interface.Drive`;
:func:`check_drive` is what only the drive layer can check of a configuration (an ASCII link's line load at the loop
rate), run by the session before anything is opened.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from wmr_rt.config.loader import ConfigError
from wmr_rt.drive.interface import Drive

if TYPE_CHECKING:
    from wmr_rt.config.robot import RobotConfig


def make_drive(io: Any, cfg: RobotConfig) -> Drive:
    """The configured family's drives over ``io`` (CAN Simple: a :class:`~wmr_rt.drive.frame_io.FrameIO`)."""
    family = cfg.drive.family
    if family == "cansimple":
        from wmr_rt.drive.wheels import DriveIO

        return DriveIO.from_config(io, cfg)
    raise ConfigError(f"{cfg.source}: [drive] protocol: {cfg.drive.protocol!r} is not wired to the loop yet")


def check_drive(cfg: RobotConfig) -> None:
    """The drive layer's checks of a configuration (:class:`ConfigError` naming the key); nothing for CAN Simple
    (its bus load is the bus's)."""
    return None
