"""``python -m ci.canvm [--route auto|uml|qemu] [--timeout S] -- COMMAND ...``: run COMMAND with vcan0/vcan1.

The command runs in the current folder (the host's, seen read-only through the guest with a RAM overlay) with the
host's PATH/HOME/VIRTUAL_ENV, and ``WMR_RT_REQUIRE_SOCKETCAN=1`` so that SocketCAN tests fail rather than skip.
Exit status: the command's; 125 when the guest gave none; 124 when no VM could be set up.
"""

from __future__ import annotations

import argparse
import signal
import sys
import time
from pathlib import Path

from ci.canvm.common import VmSetupError, cache_dir
from ci.canvm.route import ROUTES, prepare

SETUP_FAILED = 124


def _log(msg: str) -> None:
    print(f"canvm: {msg}", file=sys.stderr, flush=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m ci.canvm", description=__doc__.splitlines()[0])
    parser.add_argument("--route", choices=ROUTES, default="auto", help="VM route (default: UML, else QEMU/TCG)")
    parser.add_argument("--timeout", type=float, default=900.0, help="kill the guest after this many seconds")
    parser.add_argument("--cache", type=Path, default=None, help="downloads and unpacked VM files")
    parser.add_argument("--prepare", action="store_true", help="only set up the VM (and its smoke boot)")
    parser.add_argument("command", nargs=argparse.REMAINDER, help="-- COMMAND ARGS...")
    args = parser.parse_args(argv)
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not command and not args.prepare:
        parser.error("no command given (python -m ci.canvm -- COMMAND ...)")
    # SIGTERM (a cancelled CI job) unwinds like Ctrl-C: the guest's process group is killed on the way out.
    signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(128 + signum))
    started = time.monotonic()
    try:
        backend = prepare(args.route, args.cache or cache_dir(), _log)
    except VmSetupError as exc:
        _log(f"FAILED to set up a VM with CAN: {exc}")
        return SETUP_FAILED
    _log(f"route: {backend.name} (ready in {time.monotonic() - started:.1f} s)")
    if args.prepare:
        return 0
    status = backend.run(command, Path.cwd(), {}, args.timeout, _log)
    _log(f"{' '.join(command)} -> exit status {status}")
    return status


if __name__ == "__main__":
    sys.exit(main())
