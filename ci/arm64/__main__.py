"""``python -m ci.arm64 [--prepare] [--offline] [--timeout S] -- COMMAND ...``: run COMMAND on aarch64.

COMMAND runs in the current folder with ``python``/``python3`` (and a leading ``python``, ``python3``, or a path to
one such as ``.venv/bin/python``) meaning Debian bookworm's arm64 CPython under qemu-user, the checkout and
aarch64 wheels of its dependencies on PYTHONPATH, and ``gcc`` an aarch64 cross compiler. Set up once and cached
(``$WMR_RT_ARM64_CACHE``, default ``~/.cache/wmr-rt/aarch64``); a run with the cache in place uses no network.
Before COMMAND a line says what the interpreter reports from inside (platform.machine(), uname, libc).
``--shards N`` runs a ``pytest -p ci.arm64.selection`` command as N concurrent processes, each with its share
of the test files and a /dev/shm of its own; ``--same-as-host`` also runs COMMAND on the host and compares.
Exit status: COMMAND's; 124 after --timeout; 123 when the route could not be set up.
"""

from __future__ import annotations

import argparse
import signal
import sys
import tempfile
import time
from pathlib import Path

from ci.arm64.cache import default_root
from ci.arm64.route import Runtime, SetupError, prepare, run, run_host, run_shards
from ci.arm64.same import differences, kept

SETUP_FAILED = 123


def _log(msg: str) -> None:
    print(f"arm64: {msg}", file=sys.stderr, flush=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m ci.arm64", description=__doc__.splitlines()[0])
    parser.add_argument(
        "--cache",
        type=Path,
        default=None,
        help="the cache folder (default: $WMR_RT_ARM64_CACHE, else ~/.cache/wmr-rt/aarch64)",
    )
    parser.add_argument("--timeout", type=float, default=1800.0, help="kill the command after this many seconds")
    parser.add_argument("--prepare", action="store_true", help="only set up (and smoke-test) the route")
    parser.add_argument("--offline", action="store_true", help="fail instead of using the network")
    parser.add_argument("--quiet", action="store_true", help="no line about the interpreter before the command")
    parser.add_argument(
        "--same-as-host",
        action="store_true",
        help="run COMMAND on the host too and fail unless both print the same (less --ignore lines)",
    )
    parser.add_argument("--ignore", action="append", default=[], metavar="REGEX", help="with --same-as-host")
    parser.add_argument(
        "--shards",
        type=int,
        default=1,
        metavar="N",
        help="pytest with -p ci.arm64.selection only: N concurrent processes, the test files split between them",
    )
    parser.add_argument("command", nargs=argparse.REMAINDER, help="-- COMMAND ARGS...")
    args = parser.parse_args(argv)
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not command and not args.prepare:
        parser.error("no command given (python -m ci.arm64 -- COMMAND ...)")
    if args.shards < 1:
        parser.error("--shards must be 1 or more")
    if args.shards > 1 and "ci.arm64.selection" not in command:
        parser.error("--shards splits a pytest run: the command needs -p ci.arm64.selection")
    if args.shards > 1 and args.same_as_host:
        parser.error("--shards and --same-as-host do not go together")
    # SIGTERM (a cancelled CI job) unwinds like Ctrl-C: the command's process group is killed on the way out.
    signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(128 + signum))
    started = time.monotonic()
    try:
        cache_root = args.cache or default_root()
        runtime = prepare(cache_root, _log, offline=args.offline)
        info = runtime.describe() if not args.quiet or args.prepare else None
    except SetupError as exc:
        _log(f"FAILED to set up the aarch64 route: {exc}")
        return SETUP_FAILED
    if info is not None:
        libc = "-".join(str(p) for p in info["libc"])
        _log(
            f"inside: platform.machine()={info['machine']} uname -m={info['uname']} Python {info['version']} "
            f"({info['soabi']}, {libc}), {runtime.env()['WMR_RT_ARM64']}; ready in {time.monotonic() - started:.1f} s"
        )
    if args.prepare:
        return 0
    if args.same_as_host:
        return _same_as_host(runtime, command, args.timeout, args.ignore)
    if args.shards > 1:
        status = run_shards(runtime, command, args.shards, args.timeout, _log, cache_root / "durations.json")
        _log(f"{' '.join(command)} -> exit status {status} ({time.monotonic() - started:.1f} s)")
        return status
    status = run(runtime, command, args.timeout, _log)
    _log(f"{' '.join(command)} -> exit status {status} ({time.monotonic() - started:.1f} s)")
    return status


def _same_as_host(runtime: Runtime, command: list[str], timeout: float, ignore: list[str]) -> int:
    """COMMAND on the host, then on aarch64 (its output shown); 1 when the outputs differ beyond ``ignore``."""
    outputs = []
    for where in ("host", "aarch64"):
        with tempfile.TemporaryFile("w+") as out:
            started = time.monotonic()
            if where == "host":
                status = run_host(command, timeout, out)
            else:
                status = run(runtime, command, timeout, _log, stdout=out)
            out.seek(0)
            text = out.read()
        _log(f"{where}: {' '.join(command)} -> exit status {status} ({time.monotonic() - started:.1f} s)")
        if status != 0:
            sys.stdout.write(text)
            return status
        outputs.append(text)
    sys.stdout.write(outputs[1])
    diff = differences(outputs[0], outputs[1], ignore)
    if diff:
        _log("the aarch64 output differs from the host's:")
        print("\n".join(diff), file=sys.stderr)
        return 1
    dropped = len(outputs[1].splitlines()) - len(kept(outputs[1].splitlines(), ignore))
    _log(f"same output on aarch64 as on the host ({dropped} line(s) ignored: {', '.join(ignore) or 'none'})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
