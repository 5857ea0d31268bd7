"""The drive family a configuration chooses (``[drive] protocol``), built over its link (issue 29, D88).

:func:`make_drive` is the one place a configuration's family becomes a :class:`~wmr_rt.drive.interface.Drive`;
:func:`check_drive` is what only the drive layer can check of a configuration (an ASCII link's line load at the loop
rate), run by the session before anything is opened.
"""

from __future__ import annotations

import math
from pathlib import Path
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
    if family == "cia402":
        from wmr_rt.drive.cia402_drive import Cia402Drive

        return Cia402Drive.from_config(io, cfg)
    raise ConfigError(f"{cfg.source}: [drive] protocol: {cfg.drive.protocol!r} is no drive family")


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
    if cfg.drive.family == "cia402":
        check_cia402(cfg)
        return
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


def cia402_eds(cfg: RobotConfig) -> Path:
    """``[drive.cia402] eds`` as a path (relative: the configuration file's folder's)."""
    eds = Path(cfg.drive.cia402.eds)
    return eds if eds.is_absolute() else Path(cfg.source).parent / eds


def check_cia402(cfg: RobotConfig) -> None:
    """The CiA 402 family's checks (:class:`ConfigError` naming the key): the EDS is there and readable, holds the
    objects the configured mode maps (per axis: the controlword, statusword, position and velocity actual, torque
    actual, error code, and CST's target torque or CSV's target velocity), a dual-axis drive's at +0x800, and for
    ``kind = "hybrid"`` the torque offset 0x60B2 as a PDO-mappable object (the feed-forward)."""
    from wmr_rt.drive import cia402 as co

    where = f"{cfg.source}: [drive.cia402] eds"
    eds = cia402_eds(cfg)
    if not eds.is_file():
        raise ConfigError(f"{where}: no such file {eds}")
    try:
        import canopen
    except ImportError:  # pragma: no cover - installed with the harness and with wmr_rt[cia402]
        raise ConfigError(
            f'{where}: protocol "cia402" needs the canopen package: pip install "wmr_rt[cia402]"'
        ) from None
    try:
        od = canopen.import_od(str(eds), cfg.drive.cia402.node_ids()[0])
    except Exception as exc:  # canopen raises what configparser and its own parser raise
        raise ConfigError(f"{where}: {eds} is not a readable EDS: {exc}") from None
    kind = cfg.controller.kind
    target = co.TARGET_VELOCITY if kind in VELOCITY_LOOP_KINDS else co.TARGET_TORQUE
    need = [co.CONTROLWORD, co.STATUSWORD, co.POSITION_ACTUAL, co.VELOCITY_ACTUAL, co.TORQUE_ACTUAL, co.ERROR_CODE]
    need.append(target)
    axes = 2 if cfg.drive.cia402.dual_axis else 1
    for axis in range(axes):
        o = axis * 0x800
        for index in need:
            if index + o not in od:
                raise ConfigError(
                    f"{where}: {eds.name} has no object 0x{index + o:04X}"
                    + (" (the second axis's, at +0x800)" if o else "")
                    + f", which [controller] kind {kind!r} maps"
                )
        if kind == "hybrid":
            offset = od.get(co.TORQUE_OFFSET + o) if hasattr(od, "get") else None
            if offset is None or not getattr(offset, "pdo_mappable", False):
                raise ConfigError(
                    f'{cfg.source}: [controller] kind: "hybrid" sends its torque feed-forward as the torque offset'
                    f' 0x{co.TORQUE_OFFSET + o:04X}, which {eds.name} does not map to a PDO; kind "velocity" needs'
                    " no feed-forward"
                )
