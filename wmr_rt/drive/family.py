"""The drive family a configuration chooses (``[drive] protocol``), built over its link (issue 29, D88).

:func:`make_drive` is the one place a configuration's family becomes a :class:`~wmr_rt.drive.interface.Drive`;
:func:`check_drive` is what only the drive layer can check of a configuration (an ASCII link's line load at the loop
rate), run by the session before anything is opened.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from wmr_rt.config.loader import ConfigError
from wmr_rt.drive import odrive_ascii as oa
from wmr_rt.drive.interface import Drive
from wmr_rt.drive.odrive_ascii import LineLoad

if TYPE_CHECKING:
    from wmr_rt.config.robot import RobotConfig


def make_drive(io: Any, cfg: RobotConfig) -> Drive:
    """The configured family's drives over ``io`` (CAN Simple: a :class:`~wmr_rt.drive.frame_io.FrameIO`)."""
    family = cfg.drive.family
    if family == "cansimple":
        from wmr_rt.drive.wheels import DriveIO

        return DriveIO.from_config(io, cfg)
    if family == "ascii":
        from wmr_rt.drive.ascii_drive import AsciiDrive

        return AsciiDrive.from_config(io, cfg)
    raise ConfigError(f"{cfg.source}: [drive] protocol: {cfg.drive.protocol!r} is not wired to the loop yet")


#: The share of the serial link a loop may use each way (room for jitter and bring-up's reads).
LINE_MARGIN = 0.8


def ascii_line_load(rate: float, baud: int, velocity: bool = False) -> LineLoad:
    """The ASCII family's traffic at ``rate`` [Hz] over ``baud`` (8N1): per tick both axes' fixed-width command
    lines and feedback requests (with their checksums), and the longest feedback replies (:mod:`ascii_drive`)."""
    if not (rate > 0.0 and baud > 0):
        raise ValueError(f"ascii_line_load: rate and baud must be > 0, got {rate!r}, {baud!r}")
    from wmr_rt.drive.ascii_drive import fixed_line

    cmd = b"v 0 +000.0000 +000.0000" if velocity else b"c 0 +000.0000"
    tx = 2 * (len(fixed_line(cmd)) + len(fixed_line(b"f 0")))
    rx = 2 * (oa.MAX_FEEDBACK_REPLY + len(b"*255"))
    per_s = baud / oa.BITS_PER_BYTE
    return LineLoad(rate, baud, tx, rx, tx * rate / per_s, rx * rate / per_s, per_s / max(tx, rx))


def check_drive(cfg: RobotConfig) -> None:
    """The drive layer's checks of a configuration (:class:`ConfigError` naming the key): an ASCII link must
    carry the loop's lines at its rate with :data:`LINE_MARGIN` to spare. Nothing for CAN Simple (its bus load is
    the bus's)."""
    if cfg.drive.family != "ascii":
        return
    rate = 1.0 / cfg.controller.period
    load = ascii_line_load(rate, cfg.bus.baud, cfg.controller.kind == "velocity")
    if not load.fits(LINE_MARGIN):
        worse = max(load.tx_load, load.rx_load)
        raise ConfigError(
            f"{cfg.source}: [bus] baud: {cfg.bus.baud} bit/s carries the ASCII loop's {load.tx_bytes} bytes out and"
            f" {load.rx_bytes} in per tick at {worse:.0%} of the link at [controller] period {cfg.controller.period:g}"
            f" s ({rate:g} Hz); at most {LINE_MARGIN:.0%}: {LINE_MARGIN * load.max_rate:.0f} Hz at this baud rate"
            " (a faster baud rate or a longer period)"
        )
