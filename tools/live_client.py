"""A minimal Foxglove WebSocket viewer: subscribes to a live view's channels and collects their messages.

    python -m tools.live_client ws://127.0.0.1:8765 [--seconds 5] [--topic /wmr_rt/telemetry ...]

It speaks the protocol the Foxglove app speaks (subprotocol ``foxglove.sdk.v1``: the server's ``serverInfo`` and
``advertise`` JSON, a ``subscribe`` request, then binary ``messageData``: opcode 1, subscription id u32, log
time u64, the message's bytes), so the tests and ``tools.bench_recorder --live`` see what a viewer sees. Prints
one JSON line: messages and bytes per topic.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import struct
import sys
import time
from collections.abc import Sequence
from typing import Any

SUBPROTOCOL = "foxglove.sdk.v1"
_MESSAGE_DATA = 0x01
_HEADER = struct.Struct("<BIQ")  # opcode, subscription id, log time [ns]


async def collect(
    url: str,
    topics: Sequence[str] | None = None,
    seconds: float = 5.0,
    max_messages: int = 1 << 30,
    subscribed: Any = None,
) -> tuple[dict[str, dict[str, Any]], dict[str, list[tuple[int, bytes]]]]:
    """Connect, subscribe to ``topics`` (default: every advertised one), collect for ``seconds`` or until
    ``max_messages`` arrived. Returns (the advertised channels by topic, the messages by topic as (log time [ns],
    bytes)). ``subscribed``: a ``threading.Event`` set once the subscription is sent."""
    import websockets

    channels: dict[str, dict[str, Any]] = {}
    got: dict[str, list[tuple[int, bytes]]] = {}
    from websockets.typing import Subprotocol

    async with websockets.connect(url, subprotocols=[Subprotocol(SUBPROTOCOL)], max_size=None) as ws:
        while not channels:
            msg = json.loads(await asyncio.wait_for(ws.recv(), 10.0))
            if msg.get("op") == "advertise":
                channels = {c["topic"]: c for c in msg["channels"]}
        wanted = [t for t in (topics or list(channels)) if t in channels]
        by_sub = {i + 1: t for i, t in enumerate(wanted)}
        subs = [{"id": i, "channelId": channels[t]["id"]} for i, t in by_sub.items()]
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
        if subscribed is not None:
            subscribed.set()
        got = {t: [] for t in wanted}
        n = 0
        deadline = time.monotonic() + seconds
        while n < max_messages:
            left = deadline - time.monotonic()
            if left <= 0.0:
                break
            try:
                frame = await asyncio.wait_for(ws.recv(), left)
            except (TimeoutError, websockets.ConnectionClosed):
                break
            if isinstance(frame, bytes) and frame and frame[0] == _MESSAGE_DATA:
                _, sub, log_time = _HEADER.unpack_from(frame)
                got[by_sub[sub]].append((log_time, frame[_HEADER.size :]))
                n += 1
    return channels, got


def main(argv: Sequence[str] | None = None) -> int:
    """Print what a viewer received."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("url")
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--topic", action="append", default=None)
    args = ap.parse_args(argv)
    _, got = asyncio.run(collect(args.url, args.topic, args.seconds))
    print(json.dumps({t: {"messages": len(m), "bytes": sum(len(b) for _, b in m)} for t, m in got.items()}))
    sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
