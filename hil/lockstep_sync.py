"""Lockstep across two processes: the controller's clock drives the emulator's over a second CAN channel.

In one process, :func:`hil.hil_run.run_lockstep` calls ``emulator.advance_to(t)`` and ``port.pump()`` directly. With
the emulator in its own process (``python -m hil.emulator_main --socketcan vcan0 --lockstep vcan1``) the same two
calls become frames on a *sync* channel, so that the control channel carries nothing but the ODrive protocol:

=========  ======  ====================  ==========================================================================
frame      id      payload (little-end)  meaning
=========  ======  ====================  ==========================================================================
DRAIN      0x7E0   u32 n                 deliver the controller's frames until n have arrived (the ``pump()``)
ADVANCE    0x7E1   f64 t [s]             integrate the plant to t, run the axes' timers; answer ACK
FINISH     0x7E2   (none)                the run is over; answer ACK, write the summary, exit
ACK        0x7E3   u32 in, u32 out       the emulator's frame counts on the control channel, after the request
=========  ======  ====================  ==========================================================================

``n`` counts the frames the controller has *sent* on the control channel (a :class:`CountingBus` wraps its bus),
so delivery is exact whatever the kernel's scheduling: the emulator waits for frame n and takes no frame beyond
it, as ``port.pump()`` in one process would have seen. The other way, the ACK carries how many frames the
emulator has sent, and the controller's side reads that many off its socket before it ticks.
"""

from __future__ import annotations

import math
import struct
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

from hil.emulator import DriveEmulator
from wmr_rt.errors import WmrRtError

DRAIN_ID = 0x7E0
ADVANCE_ID = 0x7E1
FINISH_ID = 0x7E2
ACK_ID = 0x7E3
_U32 = struct.Struct("<I")
_F64 = struct.Struct("<d")
_ACK = struct.Struct("<II")


class LockstepError(WmrRtError, RuntimeError):
    """The other side did not answer, or answered out of order; the message names the channel and the count."""


class CountingBus:
    """A python-can bus that counts the frames sent and received through it, and can read ahead: after the
    emulator's ACK, :meth:`fill_until` takes its frames off the socket into a queue that :meth:`recv` serves first,
    so that the controller's next poll sees all of them whatever the kernel's delivery order across channels.
    Everything else is the wrapped bus's."""

    def __init__(self, bus: Any) -> None:
        self._bus = bus
        self.sent = 0
        self.received = 0
        self._queue: deque[Any] = deque()

    def send(self, msg: Any, timeout: float | None = None) -> None:
        self._bus.send(msg, timeout)
        self.sent += 1

    def recv(self, timeout: float | None = None) -> Any:
        if self._queue:
            return self._queue.popleft()
        msg = self._bus.recv(timeout)
        if msg is not None:
            self.received += 1
        return msg

    def fill_until(self, n: int, timeout: float) -> None:
        """Read until ``n`` frames have arrived in all (LockstepError if they do not within ``timeout`` s)."""
        deadline = time.monotonic() + timeout
        while self.received < n:
            msg = self._bus.recv(max(deadline - time.monotonic(), 0.0))
            if msg is None:
                raise LockstepError(f"control channel: frame {self.received + 1} of {n} from the emulator never came")
            self._queue.append(msg)
            self.received += 1

    def __getattr__(self, name: str) -> Any:
        return getattr(self._bus, name)


class NoTruth:
    """The plant as the controller's process sees it in a two-process run: not at all (the emulator records it)."""

    x = math.nan
    y = math.nan
    phi = math.nan


class LockstepClient:
    """The controller's side: ``advance_to`` and ``pump`` of an emulator in another process."""

    plant = NoTruth()

    def __init__(self, sync_bus: Any, control: CountingBus, timeout: float = 10.0) -> None:
        import can

        self._can = can
        self.sync = sync_bus
        self.control = control
        self.timeout = timeout
        self._pumped = 0  # frames the emulator is to have taken at its next request
        self._drained = 0  # frames it was told to take
        self.frames_in = 0  # the emulator's last reported counts
        self.frames_out = 0
        self.dead = False  # set by the first failure: later requests return at once (shutdown must not hang)

    def _send(self, can_id: int, data: bytes) -> None:
        self.sync.send(self._can.Message(arbitration_id=can_id, data=data, is_extended_id=False))

    def _flush_drain(self) -> None:
        if self._pumped != self._drained:
            self._send(DRAIN_ID, _U32.pack(self._pumped))
            self._drained = self._pumped

    def _ack(self) -> None:
        try:
            self._wait_ack()
        except LockstepError:
            self.dead = True
            raise

    def _wait_ack(self) -> None:
        deadline = time.monotonic() + self.timeout
        while True:
            left = deadline - time.monotonic()
            msg = self.sync.recv(max(left, 0.0)) if left > 0 else None
            if msg is None:
                raise LockstepError(
                    f"sync channel {self.sync.channel_info}: no ACK from the emulator within {self.timeout:.0f} s "
                    f"(it was told to take {self._drained} frames)"
                )
            if msg.arbitration_id == ACK_ID and len(msg.data) == _ACK.size:
                self.frames_in, self.frames_out = _ACK.unpack(bytes(msg.data))
                if self.frames_in != self._drained:
                    raise LockstepError(f"emulator took {self.frames_in} frames, {self._drained} were sent")
                self.control.fill_until(self.frames_out, self.timeout)
                return

    def pump(self) -> None:
        """Let the emulator take every frame sent so far (before its next advance, as in one process)."""
        self._pumped = self.control.sent

    def advance_to(self, t: float) -> None:
        """The emulator integrates to ``t`` [s]; returns once its frames for ``t`` are on the control channel."""
        if self.dead:
            return
        self._flush_drain()
        self._send(ADVANCE_ID, _F64.pack(t))
        self._ack()

    def finish(self) -> None:
        """Deliver the last frames and end the emulator's run."""
        if self.dead:
            return
        self._flush_drain()
        self._send(FINISH_ID, b"")
        self._ack()


@dataclass
class ServeResult:
    """What the emulator saw in a lockstep run: its true pose at every ADVANCE, the request counts."""

    truth: list[tuple[float, float, float, float]] = field(default_factory=list)
    advances: int = 0
    finished: bool = False


def serve(emu: DriveEmulator, port: Any, sync_bus: Any, idle_timeout: float = 30.0) -> ServeResult:
    """The emulator's side: answer DRAIN/ADVANCE/FINISH on ``sync_bus`` until FINISH (``port`` is its
    :class:`~hil.emulator.PythonCanPort` on the control channel). Raises LockstepError on silence or loss."""
    out = ServeResult()
    while True:
        msg = sync_bus.recv(idle_timeout)
        if msg is None:
            raise LockstepError(f"sync channel {sync_bus.channel_info}: no request for {idle_timeout:.0f} s")
        cid, data = msg.arbitration_id, bytes(msg.data)
        if cid == DRAIN_ID and len(data) == _U32.size:
            _take_until(port, _U32.unpack(data)[0])
        elif cid == ADVANCE_ID and len(data) == _F64.size:
            t = _F64.unpack(data)[0]
            emu.advance_to(t)
            p = emu.plant
            out.truth.append((t, p.x, p.y, p.phi))
            out.advances += 1
            _send_ack(sync_bus, port)
        elif cid == FINISH_ID:
            out.finished = True
            _send_ack(sync_bus, port)
            return out


def _take_until(port: Any, n: int, timeout: float = 10.0) -> None:
    """Deliver control-channel frames one at a time until ``n`` have arrived, never one more."""
    assert port.emulator is not None
    deadline = time.monotonic() + timeout
    while port.frames_in < n:
        msg = port.bus.recv(max(deadline - time.monotonic(), 0.0))
        if msg is None:
            raise LockstepError(f"control channel: frame {port.frames_in + 1} of {n} never arrived")
        if msg.is_extended_id or msg.is_error_frame:
            continue
        port.emulator.on_frame(msg.arbitration_id, bytes(msg.data), msg.is_remote_frame)
        port.frames_in += 1


def _send_ack(sync_bus: Any, port: Any) -> None:
    import can

    data = _ACK.pack(port.frames_in, port.frames_out)
    sync_bus.send(can.Message(arbitration_id=ACK_ID, data=data, is_extended_id=False))
