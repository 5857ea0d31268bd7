"""The trajectory object for a ``[trajectory]`` table: configuration in, :class:`~wmr_rt.path.trajectory.Trajectory`
out.

The one place that knows both the configuration's classes and the path unit's objects: the path unit
(:mod:`wmr_rt.path`) is below the configuration and imports nothing of it, and the live reference, a subclass of
:class:`~wmr_rt.path.trajectory.Trajectory`, is built here rather than from the module it derives from (so the two
no longer import each other; tests/test_layout.py).
"""

from __future__ import annotations

from wmr_rt.config.controller import (
    CircleConfig,
    ExciteConfig,
    FigureEightConfig,
    FileTrajectoryConfig,
    LineConfig,
    LiveTrajectoryConfig,
    TrajectoryConfig,
)
from wmr_rt.config.loader import ConfigError
from wmr_rt.path.live_reference import KeyFileError, LiveReference, load_key
from wmr_rt.path.trajectory import Circle, Excite, FigureEight, FileTrajectory, Line, Trajectory
from wmr_rt.path.trajectory_file import spline_of


def make_trajectory(cfg: TrajectoryConfig) -> Trajectory:
    """The trajectory object for a validated trajectory configuration."""
    if isinstance(cfg, FigureEightConfig):
        return FigureEight(cfg.x_g, cfg.y_g, cfg.omega_r, cfg.R)
    if isinstance(cfg, CircleConfig):
        return Circle(cfg.x_c, cfg.y_c, cfg.radius, cfg.omega, cfg.phase)
    if isinstance(cfg, LineConfig):
        return Line(cfg.x0, cfg.y0, cfg.heading, cfg.speed)
    if isinstance(cfg, FileTrajectoryConfig):
        return FileTrajectory(spline_of(cfg))
    if isinstance(cfg, ExciteConfig):
        return Excite(cfg)
    if isinstance(cfg, LiveTrajectoryConfig):
        try:
            key = load_key(cfg.key_file) if cfg.key_file else None
        except KeyFileError as exc:  # changed since the configuration was checked
            raise ConfigError(str(exc)) from None
        return LiveReference(
            cfg.mode,
            host=cfg.host,
            port=cfg.port,
            key_file=cfg.key_file,
            timeout=cfg.timeout,
            max_speed=cfg.max_speed,
            max_accel=cfg.max_accel,
            max_angular_speed=cfg.max_angular_speed,
            max_angular_accel=cfg.max_angular_accel,
            max_jump=cfg.max_jump,
            key=key,
            allow_unsigned=cfg.allow_unsigned,
            links=cfg.links,
            sources=cfg.sources,
        )
    raise TypeError(f"unknown trajectory configuration {cfg!r}")
