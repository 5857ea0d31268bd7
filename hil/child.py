"""A harness module as its own process (``python -m MODULE ARGS``), once it has said it is ready.

The second processes of the tests and campaigns (:func:`hil.emulator_main.spawned`, :func:`hil.cia402_server.spawned`)
both start this way: the child's first line of stdout is its ready line; at the block's end it is sent SIGTERM
(SIGKILL after 10 s) and reaped.
"""

from __future__ import annotations

import contextlib
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

#: The checkout's root: the child's working directory (``python -m hil...`` imports from it).
ROOT = Path(__file__).resolve().parents[1]


@contextlib.contextmanager
def spawned_module(
    module: str, *args: str, ready: str, what: str, new_session: bool = False, stderr: Any = subprocess.PIPE
) -> Iterator[tuple[subprocess.Popen[str], str]]:
    """``python -m MODULE ARGS`` as a child process, once its first line starts with ``ready``: yields the process and
    that line; a first line that does not (or none: it exited) is a RuntimeError naming ``what`` with what it said and
    the end of its stderr. At exit it is sent SIGTERM (SIGKILL after 10 s) and reaped. ``new_session``: its own
    process group (to kill it as a whole). ``stderr``: where its stderr goes (``subprocess.PIPE``: read for the
    error)."""
    proc = subprocess.Popen(
        [sys.executable, "-m", module, *args],
        stdout=subprocess.PIPE,
        stderr=stderr,
        text=True,
        start_new_session=new_session,
        cwd=ROOT,
    )
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline().strip()
        if not line or not line.startswith(ready):
            proc.kill()
            err = proc.communicate(timeout=10)[1] or ""
            raise RuntimeError(f"{what} did not start (said {line!r}): {err.strip()[-500:]}")
        yield proc, line
    finally:
        if proc.poll() is None:
            proc.terminate()
        try:
            proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate(timeout=10)
