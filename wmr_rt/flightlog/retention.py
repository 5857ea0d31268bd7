"""Flight logs kept within a disk budget: the oldest deleted first, the newest always kept.

``wmr-rt run`` calls :func:`prune` on its log's folder before it opens a new log, when ``[log] disk_budget_mb`` is
set: the logs already there are brought under the budget, so the folder holds at most the budget plus the run
being written. Only files named as ``wmr-rt run`` names its logs (``wmr-rt-YYYYMMDD-HHMMSS.mcap``, the pattern
:data:`PATTERN`) are ever considered: a log named on the command line, or anything else in the folder, is not
touched.

:func:`plan` is the decision alone (which files go, from names, sizes and times: no file system); :func:`prune`
lists the folder, applies the plan and reports what it removed and what it could not.
"""

from __future__ import annotations

import os
import stat
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["PATTERN", "LogFile", "PruneReport", "plan", "prune"]

#: The names ``wmr-rt run`` gives its logs (``logs/wmr-rt-YYYYMMDD-HHMMSS.mcap``).
PATTERN = "wmr-rt-*.mcap"


@dataclass(frozen=True)
class LogFile:
    """A log as the plan sees it: its name, size [bytes] and modification time [s since the epoch]."""

    name: str
    size: int
    mtime: float


@dataclass
class PruneReport:
    """What :func:`prune` did: the files removed (oldest first), the bytes they held, the bytes left in the
    matching logs, and the files it could not remove (``(name, reason)``)."""

    removed: list[str] = field(default_factory=list)
    freed: int = 0
    kept: int = 0
    failed: list[tuple[str, str]] = field(default_factory=list)


def plan(files: Sequence[LogFile], budget_bytes: int, keep_newest: int = 1) -> list[LogFile]:
    """The files to delete, oldest first, so that the rest hold at most ``budget_bytes``; the ``keep_newest``
    newest are never among them (so the rest may stay above the budget when those alone exceed it). Age is the
    modification time, ties broken by name (the default names sort by their time stamp)."""
    if budget_bytes < 0:
        raise ValueError(f"budget_bytes must be >= 0, got {budget_bytes}")
    if keep_newest < 0:
        raise ValueError(f"keep_newest must be >= 0, got {keep_newest}")
    by_age = sorted(files, key=lambda f: (f.mtime, f.name))
    deletable = by_age[: max(0, len(by_age) - keep_newest)]
    total = sum(f.size for f in by_age)
    out: list[LogFile] = []
    for f in deletable:
        if total <= budget_bytes:
            break
        out.append(f)
        total -= f.size
    return out


def _listing(log_dir: Path, pattern: str) -> list[LogFile]:
    found: list[LogFile] = []
    for p in log_dir.glob(pattern):
        try:
            st = p.lstat()
        except FileNotFoundError:  # removed meanwhile
            continue
        if stat.S_ISREG(st.st_mode):  # never a folder, a link or a device that happens to match
            found.append(LogFile(p.name, st.st_size, st.st_mtime))
    return found


def prune(
    log_dir: str | os.PathLike[str], budget_bytes: int, keep_newest: int = 1, pattern: str = PATTERN
) -> PruneReport:
    """Delete the oldest logs matching ``pattern`` in ``log_dir`` until the rest fit in ``budget_bytes``
    (:func:`plan`). A missing folder has nothing to prune. A file that cannot be removed is reported in
    :attr:`PruneReport.failed` and counted as kept; nothing raises for it."""
    folder = Path(log_dir)
    report = PruneReport()
    if not folder.is_dir():
        return report
    files = _listing(folder, pattern)
    report.kept = sum(f.size for f in files)
    for f in plan(files, budget_bytes, keep_newest):
        try:
            (folder / f.name).unlink()
        except FileNotFoundError:  # removed meanwhile: its bytes are gone all the same
            report.kept -= f.size
            continue
        except OSError as exc:
            report.failed.append((f.name, exc.strerror or str(exc)))
            continue
        report.removed.append(f.name)
        report.freed += f.size
        report.kept -= f.size
    return report
