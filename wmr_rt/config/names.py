"""The rules of the names and paths that reach the operating system: a network interface's name (the kernel's),
a serial device, a user (useradd's), a systemd unit's name, and a path written into a unit file.

Each ``*_problem`` function returns ``""`` for a good value and otherwise what is wrong with it, in words that never
quote the value (a caller names the key; the value may be anything, a newline included). :func:`shown` is how a
message may show a value: ``repr`` (a control character is an escape, never a line break), cut at 40 characters.
"""

from __future__ import annotations

import re

__all__ = [
    "IFNAMSIZ",
    "control_problem",
    "device_problem",
    "file_name_problem",
    "ifname_problem",
    "shown",
    "unit_name_problem",
    "unit_path_problem",
    "user_problem",
]

#: The kernel's IFNAMSIZ: an interface name is at most 15 bytes and its NUL.
IFNAMSIZ = 16
#: useradd(8): "[a-z_][a-z0-9_-]*[$]?", at most 32 characters.
_USER = re.compile(r"[a-z_][a-z0-9_-]{0,30}\$?|[a-z_][a-z0-9_-]{0,31}")
#: A unit's name without its ".service" (systemd.unit: ASCII letters, digits, ":", "-", "_", ".", "\"; here no "\"
#: and no ":", since the name is also /var/lib/NAME and the journal's identifier), a letter or digit first.
_UNIT = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
#: pyserial's URL handlers (``socket://host:port``, ``rfc2217://...``, ``loop://``): not device paths.
_URL = re.compile(r"[a-z][a-z0-9+.-]*://")
PATH_MAX = 4096


def shown(value: object) -> str:
    """A value as a message may show it: its ``repr`` (escapes, one line), at most 40 characters of it."""
    text = value if isinstance(value, str) else str(value)
    return repr(text) if len(text) <= 40 else repr(text[:40]) + "..."


def control_problem(text: str) -> str:
    """A control character (a newline, a tab, NUL, DEL, C1) or text that is not UTF-8 (a surrogate)."""
    for c in text:
        o = ord(c)
        if o < 0x20 or 0x7F <= o < 0xA0:
            return f"contains the control character U+{o:04X}"
        if 0xD800 <= o < 0xE000:
            return "is not UTF-8 text"
    return ""


def ifname_problem(name: str) -> str:
    """A network interface name by the kernel's rules (``dev_valid_name``): 1 to 15 bytes, not ``.`` or ``..``,
    no ``/``, ``:`` or white space; and no control character."""
    if not name:
        return "is empty (a network interface name is 1 to 15 bytes)"
    bad = control_problem(name)
    if bad:
        return bad
    size = len(name.encode())
    if size >= IFNAMSIZ:
        return f"is {size} bytes: a network interface name is at most {IFNAMSIZ - 1}"
    if name in (".", ".."):
        return "is not a network interface name ('.' and '..' are not)"
    for c in name:
        if c in {"/", ":"} or c.isspace():
            return f"contains {c!r}: a network interface name has no '/', ':' or white space"
    return ""


def device_problem(channel: str) -> str:
    """An slcan channel: an absolute device path (``/dev/ttyACM0``, optionally ``@BAUD``) or a pyserial URL;
    normalised (no ``.`` or ``..`` component, no ``//``), no white space, no control character."""
    if not channel:
        return "is empty (a serial device such as /dev/ttyACM0)"
    bad = control_problem(channel)
    if bad:
        return bad
    if any(c.isspace() for c in channel):
        return "contains white space"
    device, at, baud = channel.partition("@")
    if at and not (baud.isascii() and baud.isdigit() and 0 < int(baud) <= 10_000_000):
        return "has an '@' not followed by a baud rate (DEVICE@BAUD)"
    if _URL.match(device):
        return ""
    if not device.startswith("/"):
        return "is not an absolute device path (such as /dev/ttyACM0) or a pyserial URL"
    if len(device.encode()) >= PATH_MAX:
        return f"is longer than {PATH_MAX - 1} bytes"
    parts = device.split("/")[1:]
    if any(p in ("", ".", "..") for p in parts):
        return "is not a normalised path (an empty, '.' or '..' component)"
    return ""


def user_problem(user: str) -> str:
    """A user name by useradd's rules: ``[a-z_][a-z0-9_-]*[$]?``, at most 32 characters."""
    if _USER.fullmatch(user):
        return ""
    if not user or len(user) > 32:
        return "must be 1 to 32 characters (useradd's rule)"
    return (
        "is not a user name: lower-case letters, digits, '_', '-', a letter or '_' first, at most 32 (useradd's rule)"
    )


def unit_name_problem(name: str) -> str:
    """A unit's name (without ``.service``): letters, digits, ``_``, ``.``, ``-``, at most 64, a letter or digit
    first, and not ending in ``.service``."""
    if name.endswith(".service"):
        return "ends in '.service' twice (the unit is NAME.service)"
    if _UNIT.fullmatch(name):
        return ""
    return "must be letters, digits, '_', '.', '-' (at most 64), a letter or digit first"


def unit_path_problem(path: str) -> str:
    """A path written into a unit: absolute, no control character (a newline would start a new setting)."""
    bad = control_problem(path)
    if bad:
        return bad
    if not path.startswith("/"):
        return "is not an absolute path"
    if len(path.encode()) >= PATH_MAX:
        return f"is longer than {PATH_MAX - 1} bytes"
    return ""


#: A name that becomes a file's name in a folder (a campaign's CSV): a letter or digit first, then letters, digits,
#: "_", ".", "-"; at most 100.
_FILE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,99}")


def file_name_problem(name: str) -> str:
    """A name that is made a file's name: one path component of letters, digits, ``_``, ``.``, ``-`` (a letter or
    digit first, at most 100): never ``/``, ``..`` or a hidden file."""
    if _FILE_NAME.fullmatch(name):
        return ""
    return "must be a plain name: letters, digits, '_', '.', '-' (at most 100), a letter or digit first; no '/'"
