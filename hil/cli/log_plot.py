"""``wmr-rt log plot``: the paper's figures from flight logs (registered through ``wmr_rt.log_commands``)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

from wmr_rt.cli.log import EXIT_DAMAGED, _notes
from wmr_rt.cli.outputs import OutputError, check_writable_dir
from wmr_rt.flightlog.reader.reader import LogError, LogFile, check_readable
from wmr_rt.flightlog.recorder import TOPIC_TELEMETRY, TOPIC_TRUTH

#: The columns the figures draw (hil.plots), in this order in the rows kept.
PLOT_COLUMNS = ("t", "x_d", "y_d", "x", "y", "e_v", "e_omega", "int_e_v", "int_e_omega", "active_model")
#: Rows kept per log at most before the envelope is coarsened (about 4 MB of float64): a log of fewer steps is
#: drawn from every step, a longer one from per-bucket envelopes (see :class:`Envelope`).
MAX_ROWS = 50_000
#: The figures' zoomed windows end by this time [s]: every step up to it is kept (Figs. 4, 7, 9, 11, 13).
ZOOM_T = 10.0


def register(sub: Any) -> None:
    """Add ``log plot``."""
    pl: argparse.ArgumentParser = sub.add_parser("plot", help="the paper's figures from one or more logs, as PNG")
    pl.add_argument("files", nargs="+")
    pl.add_argument("--out", type=Path, default=Path("out/log-plots"))
    pl.set_defaults(func=cmd_plot)


def cmd_plot(args: argparse.Namespace) -> int:
    """The paper's figures from logs."""
    check_writable_dir(args.out, "figure folder")  # before reading: a bad output is refused at once (exit 2)
    try:
        runs = [read_for_plot(f) for f in args.files]  # streamed, memory flat in the file's size
    except LogError as exc:
        print(f"wmr-rt: error: {exc}", file=sys.stderr)
        return 2
    from hil.plots import write_figures

    try:
        paths = write_figures(runs, args.out)  # type: ignore[arg-type]
    except OSError as exc:  # a full disk, a quota
        raise OutputError(f"figure folder {args.out}: {exc.strerror or exc}") from None
    print(f"wrote {len(paths)} figures to {args.out}/")
    return EXIT_DAMAGED if any(r.damaged for r in runs) else 0


class Envelope:
    """The rows of a long series reduced as they stream in, to at most :data:`MAX_ROWS`: the steps are grouped in
    buckets of ``k`` consecutive steps (k doubling whenever the rows kept pass the cap) and of each bucket the
    first and last rows are kept and, for every column, the rows of its minimum and maximum. So every curve keeps
    its extremes (a spike, a short switch of the active model) at any length; memory is flat in the log's length.
    Rows are (step index, columns...)."""

    def __init__(self, width: int, cap: int = MAX_ROWS) -> None:
        self.cap = cap
        self.k = 1
        self.kept = np.zeros((0, width + 1))
        self._new: list[np.ndarray] = []
        self._pending = 0

    def add(self, index0: int, rows: np.ndarray) -> None:
        """Add rows for steps ``index0...``."""
        if not len(rows):
            return
        idx = np.arange(index0, index0 + len(rows), dtype=np.float64)[:, None]
        self._new.append(np.hstack([idx, rows]))
        self._pending += len(rows)
        if len(self.kept) + self._pending > self.cap:
            self._flush()
            while len(self.kept) > self.cap // 2:
                self.k *= 2
                self.kept = self._reduce(self.kept)

    def _flush(self) -> None:
        if self._new:
            self.kept = self._reduce(np.vstack([self.kept, *self._new]))
            self._new, self._pending = [], 0

    def _reduce(self, rows: np.ndarray) -> np.ndarray:
        if self.k == 1 or not len(rows):
            return rows
        bucket = (rows[:, 0] // self.k).astype(np.int64)
        starts = np.flatnonzero(np.r_[True, bucket[1:] != bucket[:-1]])
        ends = np.r_[starts[1:], len(rows)] - 1
        pick = [starts, ends]
        for c in range(1, rows.shape[1]):
            v = np.nan_to_num(rows[:, c], nan=0.0)
            for key in (v, -v):
                order = np.lexsort((key, bucket))  # by bucket, then value: the first of each bucket is its min
                first = np.flatnonzero(np.r_[True, bucket[order][1:] != bucket[order][:-1]])
                pick.append(order[first])
        keep = np.unique(np.concatenate(pick))
        out: np.ndarray = rows[keep]
        return out

    def rows(self) -> np.ndarray:
        """The rows kept, in step order."""
        self._flush()
        return self.kept


class PlotRun:
    """A flight log seen through the simulator's record interface, for the figures (:data:`PLOT_COLUMNS`)."""

    def __init__(self, path: Path, cols: dict[str, np.ndarray], n_models: int, damaged: bool) -> None:
        self.path = path
        self._cols = cols
        self.damaged = damaged

        class _Bank:
            models = [(0.0, 0.0, 0.0)] * n_models

        class _Ctrl:
            bank = _Bank()

        class _Sc:
            name = path.stem
            controller = _Ctrl()

        self.scenario = _Sc()

    def col(self, name: str) -> np.ndarray:
        """One column by name."""
        return self._cols[name]


def read_for_plot(path: str, cap: int = MAX_ROWS) -> PlotRun:
    """The figures' columns of one log, streamed chunk by chunk: every step up to :data:`ZOOM_T` and, after it,
    every step while the log has at most ``cap`` of them, else the :class:`Envelope` of at most ``cap`` rows. As
    ``LogRun``: x, y, phi are the true pose when the log has one per step (a simulation), else the odometry. Notes
    on stderr for an unfinished or damaged file, as every log command."""
    with LogFile(path) as log:
        if log.has_data_crc:
            log.verify()
        counts = log.summary_counts() if log.verified_at_once() else None
        if counts is None:
            counts = {}
            for batch in log.batches(()):
                for k, v in batch.counts.items():
                    counts[k] = counts.get(k, 0) + v
        check_readable(log, counts)
        steps = counts.get(TOPIC_TELEMETRY, 0)
        use_truth = steps > 0 and counts.get(TOPIC_TRUTH, 0) == steps
        names = [c if c not in ("x", "y") or use_truth else f"{c}_odo" for c in PLOT_COLUMNS]
        zoom: list[np.ndarray] = []
        env = Envelope(len(PLOT_COLUMNS), cap)
        tel_parts: list[np.ndarray] = []
        pose_parts: list[np.ndarray] = []
        n_models = 0
        done = 0  # steps paired so far
        topics = {TOPIC_TELEMETRY} | ({TOPIC_TRUTH} if use_truth else set())
        for batch in log.batches(topics):
            tel = batch.telemetry
            if tel is not None and len(tel):
                if n_models and tel.cost.shape[1] != n_models:
                    raise LogError(f"{log.path}: telemetry of different model banks in one file: not one run")
                n_models = int(tel.cost.shape[1])
                tel_parts.append(np.stack([tel.col(c) for c in names if c not in ("x", "y")], axis=1))
            if use_truth and batch.truth is not None and len(batch.truth):
                pose_parts.append(batch.truth[:, 1:3])
            if not tel_parts:
                continue
            t_rows = np.concatenate(tel_parts)
            p_rows = np.concatenate(pose_parts) if pose_parts else np.zeros((0, 2))
            n = min(len(t_rows), len(p_rows)) if use_truth else len(t_rows)
            tel_parts = [t_rows[n:]]
            pose_parts = [p_rows[n:]]
            if not n:
                continue
            rows = _assemble(t_rows[:n], p_rows[:n] if use_truth else None, names)
            early = rows[:, 0] <= ZOOM_T
            if early.any():
                zoom.append(rows[early])
            env.add(done, rows)
            done += n
        damaged = bool(log.damaged or log.damage_notes)
        _notes(path, log.finished, log.problem, log.damaged, log.damage_notes)
    kept = env.rows()[:, 1:]
    if zoom and len(kept) < done:  # reduced: every step of the zoomed windows, then the envelope after them
        z = np.concatenate(zoom)
        kept = np.concatenate([z, kept[kept[:, 0] > z[-1, 0]]])
    return PlotRun(Path(path), {c: kept[:, i] for i, c in enumerate(PLOT_COLUMNS)}, n_models, damaged)


def _assemble(tel: np.ndarray, pose: np.ndarray | None, names: list[str]) -> np.ndarray:
    """Rows in :data:`PLOT_COLUMNS` order from the telemetry's columns (``names`` without x, y when ``pose``)."""
    out = np.empty((len(tel), len(PLOT_COLUMNS)))
    j = 0
    for i, c in enumerate(names):
        if c in ("x", "y"):
            assert pose is not None
            out[:, i] = pose[:, ("x", "y").index(c)]
        else:
            out[:, i] = tel[:, j]
            j += 1
    return out
