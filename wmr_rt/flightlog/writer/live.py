"""The live view: the flight log's channels served to Foxglove over its WebSocket protocol, from the writer process.

The writer (:mod:`wmr_rt.flightlog.writer`) encodes every record once, as CDR bytes for the MCAP file; with a live
view it hands the same bytes, with the same topics, schemas (``ros2msg``) and log times, to a Foxglove WebSocket
server (the ``foxglove-sdk`` package, a Rust server: the ``live`` extra). Foxglove (the app or a browser) opens
``ws://HOST:PORT`` and shows what the log would show, while the robot runs; ``docs/foxglove-layout.json`` lays
out the paper's figures for either. The control loop never sees any of it: it writes its rings as always, and
a slow or absent viewer costs the loop nothing (the server keeps a bounded backlog per client and drops the
oldest messages of a slow one).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from wmr_rt.errors import WmrRtError

DEFAULT_HOST = "127.0.0.1"  # another machine's viewer: ssh -L 8765:localhost:8765 ROBOT (no authentication here)
BACKLOG = 4096  # messages buffered per client before the oldest are dropped (about 0.4 s of a 1 kHz run)


#: The WebSocket subprotocol the server (foxglove-sdk 0.30.3) accepts. A client that offers only the older
#: ``foxglove.websocket.v1`` (or none) is refused in the handshake by the SDK itself: HTTP 400, body "Missing expected
#: sec-websocket-protocol header" (docs/live.md); the SDK has no hook to say more.
SUBPROTOCOL = "foxglove.sdk.v1"


def exposure_warning(address: str) -> str:
    """The warning line for a live view bound to ``HOST:PORT`` off loopback ("" on loopback)."""
    from wmr_rt.path.live_reference import is_loopback

    host = address.rpartition(":")[0].strip("[]")
    if is_loopback(host):
        return ""
    port = address.rpartition(":")[2]
    return (
        f"warning: the live view listens on {address}, beyond this machine, with no authentication: anyone who can"
        f" reach it sees the robot's telemetry (the safe route: loopback, and ssh -L {port}:localhost:{port} ROBOT)"
    )


class LiveError(WmrRtError, RuntimeError):
    """The live view cannot be served (the port is taken, the SDK is not installed); the message says which."""


def parse_address(text: str) -> tuple[str, int]:
    """``[HOST:]PORT`` as (host, port); PORT 0 asks the system for a free port. Raises ValueError naming the
    problem."""
    host, sep, port_text = text.rpartition(":")
    if not sep:
        host = DEFAULT_HOST
    elif not host:
        raise ValueError(f"--live {text!r}: a host before ':' expected (or give the port alone)")
    try:
        port = int(port_text)
    except ValueError:
        raise ValueError(f"--live {text!r}: the port must be an integer in 0..65535") from None
    if not 0 <= port <= 65535:
        raise ValueError(f"--live {text!r}: the port must be in 0..65535, got {port}")
    return host, port


class LiveView:
    """A Foxglove WebSocket server with one channel per flight-log topic. ``topics``: (topic, schema name,
    ``ros2msg`` schema text) of each; :meth:`log` takes a message's CDR bytes and log time [ns]."""

    def __init__(self, host: str, port: int, topics: Sequence[tuple[str, str, str]], name: str = "wmr-rt") -> None:
        try:
            import foxglove
        except ImportError:
            raise LiveError("the live view needs the foxglove-sdk package (pip install 'wmr-rt[live]')") from None
        foxglove.set_log_level("ERROR")  # the SDK's own logging goes to stderr: only what is wrong
        self._context = foxglove.Context()
        try:
            self._server: Any = foxglove.start_server(
                name=name, host=host, port=port, context=self._context, message_backlog_size=BACKLOG
            )
        except Exception as exc:  # the SDK raises its own error types (address in use, bad host)
            raise LiveError(f"cannot serve the live view on {host}:{port}: {exc}") from None
        self.host = host
        self.port = int(self._server.port)
        self._channels: dict[str, Any] = {}
        for topic, schema_name, text in topics:
            schema = foxglove.Schema(name=schema_name, encoding="ros2msg", data=text.encode())
            self._channels[topic] = foxglove.Channel(
                topic, schema=schema, message_encoding="cdr", context=self._context
            )

    @property
    def address(self) -> str:
        """``HOST:PORT`` as bound (the port the system chose for 0)."""
        return f"{self.host}:{self.port}"

    def wants(self, topic: str) -> bool:
        """Whether any viewer is subscribed to ``topic`` now (nothing to do for it otherwise)."""
        return bool(self._channels[topic].has_sinks())

    def log(self, topic: str, data: bytes, log_time: int) -> None:
        """One message of ``topic``: its CDR bytes, its log time [ns]."""
        self._channels[topic].log(data, log_time=log_time)

    def block(self, topic: str, data: bytes, size: int, log_times: Sequence[int]) -> None:
        """Consecutive fixed-size messages of ``topic`` (``data``: ``size`` bytes each, as the writer's blocks)."""
        ch = self._channels[topic]
        if not ch.has_sinks():
            return
        log = ch.log
        for i, ns in enumerate(log_times):
            log(data[i * size : (i + 1) * size], log_time=ns)

    def close(self) -> None:
        """Stop the server (viewers see the connection close)."""
        for ch in self._channels.values():
            ch.close()
        self._server.stop()
