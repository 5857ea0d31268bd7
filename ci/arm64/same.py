"""Does a command print the same on aarch64 as on the host? The lines that must differ are named, not guessed.

``python -m ci.arm64 --same-as-host --ignore REGEX -- COMMAND`` runs COMMAND with the host interpreter, then
under the aarch64 route, and compares their standard output line by line, less the lines that match an
``--ignore`` pattern (a wall time, a gc count). The lockstep demo's summary and the allocation probe's counts are
deterministic, so any other difference is a real cross-architecture difference (floating point, an allocation).
"""

from __future__ import annotations

import difflib
import re
from collections.abc import Sequence


def kept(lines: Sequence[str], ignore: Sequence[str]) -> list[str]:
    """``lines`` without those that match any of the ``ignore`` patterns (re.search)."""
    patterns = [re.compile(p) for p in ignore]
    return [line for line in lines if not any(p.search(line) for p in patterns)]


def differences(host: str, guest: str, ignore: Sequence[str]) -> list[str]:
    """A unified diff of the two outputs after the ignored lines are dropped (empty: the same)."""
    a = kept(host.splitlines(), ignore)
    b = kept(guest.splitlines(), ignore)
    return list(difflib.unified_diff(a, b, "host (x86_64)", "aarch64 (qemu-user)", lineterm="", n=1))
