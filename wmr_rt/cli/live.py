"""``wmr-rt live-key FILE`` and ``wmr-rt live-send``: the live reference's key file and a signing sender.

``live-key FILE`` creates FILE with a fresh 32-byte key (64 hexadecimal digits), mode 0600, never over an
existing file. ``live-send`` signs packets with that key (docs/live.md, "The packet") and sends them to a running
controller: one per line read from stdin (velocity: ``v omega``; pose: ``x y xdot ydot xddot yddot``; blank lines
and ``#`` comments skipped), or with ``--pattern`` the same values at ``--rate`` Hz for ``--duration`` seconds.

    wmr-rt live-key ~/.config/wmr-rt/live.key
    wmr-rt live-send --key ~/.config/wmr-rt/live.key --link 1 --pattern 0.2,0.1 --duration 5
    printf '0.2 0.0\\n0.2 0.3\\n' | wmr-rt live-send --key live.key --port 47800
"""

from __future__ import annotations

import argparse
import socket
import sys
import time
from collections.abc import Iterator
from typing import Any, TextIO

from wmr_rt.cli.args import int_range_arg
from wmr_rt.config.loader import ConfigError
from wmr_rt.path.live_reference import (
    POSE,
    VELOCITY,
    KeyFileError,
    load_key,
    new_key_file,
    pack,
    pack_signed,
    timestamp_now,
)


def _key(args: argparse.Namespace) -> int:
    try:
        new_key_file(args.file)
    except FileExistsError:
        raise ConfigError(f"{args.file}: exists; a key file is never overwritten (remove it first)") from None
    except OSError as exc:
        raise ConfigError(f"{args.file}: {exc.strerror or exc}") from None
    print(f"live reference key written to {args.file} (mode 0600); name it in [trajectory] key_file")
    return 0


def _values(text: str, n: int, where: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(w) for w in text.replace(",", " ").split())
    except ValueError:
        raise ConfigError(f"{where}: expected {n} numbers") from None
    if len(vals) != n:
        raise ConfigError(f"{where}: expected {n} numbers, got {len(vals)}")
    return vals


def _lines(stream: TextIO, n: int) -> Iterator[tuple[float, ...]]:
    for i, line in enumerate(stream, start=1):
        text = line.split("#", 1)[0].strip()
        if text:
            yield _values(text, n, f"stdin line {i}")


def _pattern(vals: tuple[float, ...], rate: float, duration: float) -> Iterator[tuple[float, ...]]:
    period = 1.0 / rate
    start = time.monotonic()
    k = 0
    while k * period < duration:
        delay = start + k * period - time.monotonic()
        if delay > 0.0:
            time.sleep(delay)
        yield vals
        k += 1


def _send(args: argparse.Namespace) -> int:
    kind = POSE if args.mode == "pose" else VELOCITY
    n = 6 if kind == POSE else 2
    key: bytes | None = None
    if not args.unsigned:
        if not args.key:
            raise ConfigError("live-send: --key FILE is required (or --unsigned for a controller that allows it)")
        try:
            key = load_key(args.key)
        except KeyFileError as exc:
            raise ConfigError(str(exc)) from None
    source: Any
    if args.pattern:
        source = _pattern(_values(args.pattern, n, "--pattern"), args.rate, args.duration)
    else:
        source = _lines(sys.stdin, n)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    dest = (args.host, args.port)
    seq = args.first_seq
    sent = 0
    ts = 0
    try:
        for vals in source:
            if key is None:
                data = pack(kind, seq, vals)
            else:
                ts = max(timestamp_now(), ts + 1)  # strictly increasing: two packets within 10 us too
                data = pack_signed(key, args.link, ts, kind, seq, vals)
            sock.sendto(data, dest)
            seq += 1
            sent += 1
    finally:
        sock.close()
    print(f"live-send: {sent} packet(s) to udp {args.host}:{args.port}", file=sys.stderr)
    return 0


def register_key(subparsers: Any) -> None:
    """Add ``live-key``."""
    p: argparse.ArgumentParser = subparsers.add_parser(
        "live-key", help="create a live reference key file (mode 0600)", description=__doc__
    )
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.add_argument("file", help="the key file to create (never overwritten)")
    p.set_defaults(func=_key)


def register_send(subparsers: Any) -> None:
    """Add ``live-send``."""
    p: argparse.ArgumentParser = subparsers.add_parser(
        "live-send", help="send signed live reference packets (stdin lines or a pattern)", description=__doc__
    )
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.add_argument("--key", default="", help="the key file ([trajectory] key_file's)")
    p.add_argument("--link", type=int_range_arg(0, 255, "link"), default=1, help="this sender's link id (default 1)")
    p.add_argument("--host", default="127.0.0.1", help="the controller's address (default 127.0.0.1)")
    p.add_argument("--port", type=int_range_arg(1, 65535, "port"), default=47800, help="its port (default 47800)")
    p.add_argument("--mode", choices=("velocity", "pose"), default="velocity", help="the packets' kind")
    p.add_argument("--pattern", default="", help="send these values (v,omega or the six of a pose) repeatedly")
    p.add_argument("--rate", type=float, default=50.0, help="--pattern's rate [Hz] (default 50)")
    p.add_argument("--duration", type=float, default=1.0, help="--pattern's duration [s] (default 1)")
    p.add_argument("--first-seq", type=int_range_arg(0, 0xFFFFFFFF, "first-seq"), default=1, help=argparse.SUPPRESS)
    p.add_argument("--unsigned", action="store_true", help="send unsigned packets (allow_unsigned, loopback only)")
    p.set_defaults(func=_send)
