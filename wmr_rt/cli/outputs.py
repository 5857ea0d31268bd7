"""Output paths checked before a run starts, so a run never ends in a traceback after its work is done.

:func:`check_writable` is the one check every command uses for the files it will write (a flight log, a CSV, a
folder of figures): a path that cannot be created or written is refused with one line naming it and the
operating system's reason, before anything is computed or sent.
"""

from __future__ import annotations

import errno
import os
from pathlib import Path

from wmr_rt.errors import WmrRtError

__all__ = ["OutputError", "check_writable", "check_writable_dir"]


class OutputError(WmrRtError, ValueError):
    """An output cannot be written; the message is one line naming the path and the reason."""


def _reason(exc: OSError) -> str:
    return exc.strerror or errno.errorcode.get(exc.errno or 0, str(exc))


def check_writable(path: str | Path, what: str = "output", create_folder: bool = False) -> Path:
    """Refuse (:class:`OutputError`) a file path that cannot be written, or whose folder does not exist (a typo in
    a folder's name is refused, never created); ``create_folder``: a command's own default path, whose folders
    are made.

    An existing file is checked for write permission without being touched; a new one is created and removed
    again (this finds a read-only file system, a full quota of inodes, a parent that is a file).
    """
    p = Path(path)
    if str(path) == "":
        raise OutputError(f"{what}: empty path")
    if p.is_dir():
        raise OutputError(f"{what} {p}: is a directory")
    if create_folder:
        try:
            p.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise OutputError(f"{what} {p}: cannot create its folder {p.parent} ({_reason(exc)})") from None
    elif not p.parent.is_dir():
        why = "is not a folder" if p.parent.exists() else "does not exist (create it first)"
        raise OutputError(f"{what} {p}: its folder {p.parent} {why}")
    if p.exists():
        if not os.access(p, os.W_OK):
            raise OutputError(f"{what} {p}: not writable (permission denied)")
        return p
    try:
        fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    except OSError as exc:
        raise OutputError(f"{what} {p}: cannot be written ({_reason(exc)})") from None
    os.close(fd)
    os.unlink(p)
    return p


def check_writable_dir(path: str | Path, what: str = "output folder", create_parents: bool = False) -> Path:
    """Refuse a folder that cannot be created or written into; create it if missing, in a folder that exists
    (``create_parents``: a command's own default, made with its parents)."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise OutputError(f"{what} {p}: is a file, not a folder")
    if not create_parents and not p.exists() and not p.absolute().parent.is_dir():
        why = "is not a folder" if p.absolute().parent.exists() else "does not exist (create it first)"
        raise OutputError(f"{what} {p}: its folder {p.absolute().parent} {why}")
    try:
        p.mkdir(parents=create_parents, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"{what} {p}: cannot be created ({_reason(exc)})") from None
    if not os.access(p, os.W_OK | os.X_OK):
        raise OutputError(f"{what} {p}: not writable (permission denied)")
    return p
