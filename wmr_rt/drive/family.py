"""The drive family a configuration chooses (``[drive] protocol``), built over its link (issue 29, D88).

:func:`make_drive` is the one place a configuration's family becomes a :class:`~wmr_rt.drive.interface.Drive`;
:func:`check_drive` is what only the drive layer can check of a configuration (an ASCII link's line load at the loop
rate), run by the session before anything is opened.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

from wmr_rt.config.controller import VELOCITY_LOOP_KINDS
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
    """The ASCII family's traffic at ``rate`` [Hz] over ``baud`` (8N1): out, both axes' fixed-width command lines
    and requests, on average over the request cycle (``f`` requests, and every
    :data:`~wmr_rt.drive.ascii_drive.STATE_EVERY` ticks the longer state and error reads); in, the longest
    feedback replies (:mod:`~wmr_rt.drive.ascii_drive`). The cycle's longest tick out is :func:`ascii_worst_tick`."""
    if not (rate > 0.0 and baud > 0):
        raise ValueError(f"ascii_line_load: rate and baud must be > 0, got {rate!r}, {baud!r}")
    from wmr_rt.drive.ascii_drive import STATE_EVERY, fixed_line

    cmd = 2 * len(fixed_line(b"v 0 +000.0000 +000.0000" if velocity else b"c 0 +000.0000"))
    feedback = 2 * len(fixed_line(b"f 0"))
    state = 2 * len(fixed_line(b"r axis0.current_state"))
    error = 2 * len(fixed_line(b"r axis0.error"))
    tx = cmd + math.ceil(((STATE_EVERY - 2) * feedback + state + error) / STATE_EVERY)
    rx = 2 * (oa.MAX_FEEDBACK_REPLY + len(b"*255"))
    per_s = baud / oa.BITS_PER_BYTE
    return LineLoad(rate, baud, tx, rx, tx * rate / per_s, rx * rate / per_s, per_s / max(tx, rx))


def ascii_worst_tick(velocity: bool = False) -> int:
    """The longest tick out [bytes]: both command lines and both state reads (they must leave within a period)."""
    from wmr_rt.drive.ascii_drive import fixed_line

    cmd = len(fixed_line(b"v 0 +000.0000 +000.0000" if velocity else b"c 0 +000.0000"))
    return 2 * (cmd + len(fixed_line(b"r axis0.current_state")))


def check_drive(cfg: RobotConfig) -> None:
    """The drive layer's checks of a configuration (:class:`ConfigError` naming the key): an ASCII link must
    carry the loop's lines at its rate with :data:`LINE_MARGIN` to spare (on average over the request cycle), and
    its longest tick within a period. Nothing for CAN Simple (its bus load is
    the bus's)."""
    if cfg.drive.family != "ascii":
        return
    rate = 1.0 / cfg.controller.period
    velocity = cfg.controller.kind in VELOCITY_LOOP_KINDS  # v lines: "hybrid"'s carry its feed-forward
    load = ascii_line_load(rate, cfg.bus.baud, velocity)
    worst = ascii_worst_tick(velocity)
    if load.fits(LINE_MARGIN) and worst * rate * oa.BITS_PER_BYTE > cfg.bus.baud:
        raise ConfigError(
            f"{cfg.source}: [bus] baud: {cfg.bus.baud} bit/s cannot carry the ASCII loop's longest tick ({worst} bytes"
            f" out: the state reads) within a [controller] period of {cfg.controller.period:g} s"
        )
    if not load.fits(LINE_MARGIN):
        worse = max(load.tx_load, load.rx_load)
        raise ConfigError(
            f"{cfg.source}: [bus] baud: {cfg.bus.baud} bit/s carries the ASCII loop's {load.tx_bytes} bytes out and"
            f" {load.rx_bytes} in per tick at {worse:.0%} of the link at [controller] period {cfg.controller.period:g}"
            f" s ({rate:g} Hz); at most {LINE_MARGIN:.0%}: {LINE_MARGIN * load.max_rate:.0f} Hz at this baud rate"
            " (a faster baud rate or a longer period)"
        )
