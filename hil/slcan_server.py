"""The emulator presented as an slcan (Lawicel) USB-CAN adapter on a pseudo-terminal.

A controller in another process opens the pty's slave with python-can's ``slcan`` interface through pyserial,
exactly as it would open a CANable on the robot. The adapter side here answers the Lawicel commands python-can
sends on open (``C``, ``S6``/``S8``, a blank line, ``O``, ``O``) with ``\\r``, version/serial/status queries with
plausible replies, and turns ``tIIIL<data>`` / ``rIIIL`` lines into frames for the emulator and the emulator's
frames into ``tIIIL<data>`` lines. Unknown commands get the Lawicel error byte ``\\a``.
"""

from __future__ import annotations

import contextlib
import os
import threading
import tty
from collections.abc import Callable

FrameSink = Callable[[int, bytes, bool], None]


class SlcanPty:
    """An slcan adapter on a pty: ``path`` is what the controller opens."""

    def __init__(self) -> None:
        self.master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no echo, no CR/LF translation, before the controller configures it
        self.path = os.ttyname(self._slave)
        os.set_blocking(self.master, False)
        self.is_open = False  # after 'O', frames flow
        self.sink: FrameSink | None = None
        self._buf = b""
        self._wlock = threading.Lock()
        self._out = bytearray()  # bytes not yet taken by the pty
        self.dropped_bytes = 0
        self.lines_in = 0
        self.frames_in = 0
        self.frames_out = 0
        self.commands: list[str] = []  # the adapter commands received (C, S6, O, ...)

    def close(self) -> None:
        """Close both ends."""
        for fd in (self.master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)

    def _write(self, data: bytes) -> None:
        """Queue whole lines and write what the pty takes; a partial write keeps the rest for later, so a line is
        never cut. Past 64 KiB unread (nobody reading), the oldest lines are dropped and counted."""
        with self._wlock:
            self._out += data
            if len(self._out) > 65536:
                # Keep the first line: it may be the rest of one the pty has taken in part, and cutting it would
                # glue its start to the next line on the reader's side (a garbled frame, a receive error).
                head = self._out.find(b"\r") + 1
                cut = self._out.find(b"\r", len(self._out) - 32768)
                if cut >= head:
                    self.dropped_bytes += cut + 1 - head
                    del self._out[head : cut + 1]
            self._flush()

    def _flush(self) -> None:
        while self._out:
            try:
                n = os.write(self.master, self._out)
            except (BlockingIOError, OSError):
                return
            if n <= 0:
                return
            del self._out[:n]

    def emit(self, can_id: int, data: bytes) -> None:
        """A frame from the emulated drives, as an slcan line to the controller."""
        if not self.is_open:
            return
        self._write(f"t{can_id:03X}{len(data)}{data.hex().upper()}\r".encode())
        self.frames_out += 1

    def pump(self) -> int:
        """Read and handle everything the controller wrote; returns the number of frames delivered."""
        with self._wlock:
            self._flush()
        try:
            chunk = os.read(self.master, 65536)
        except (BlockingIOError, OSError):
            chunk = b""
        if not chunk:
            return 0
        self._buf += chunk
        n = 0
        while True:
            cut = min((i for i in (self._buf.find(b"\r"), self._buf.find(b"\n")) if i >= 0), default=-1)
            if cut < 0:
                break
            line, self._buf = self._buf[:cut], self._buf[cut + 1 :]
            self.lines_in += 1
            n += self._handle(line.decode("ascii", "replace"))
        return n

    def _handle(self, line: str) -> int:
        if not line:
            self._write(b"\r")  # python-can sends an empty data-bitrate command
            return 0
        kind = line[0]
        if kind in "tr":
            if len(line) < 5 or not self.is_open:
                self._write(b"\a")
                return 0
            try:
                can_id = int(line[1:4], 16)
                dlc = int(line[4])
                data = bytes.fromhex(line[5 : 5 + 2 * dlc]) if kind == "t" else b""
            except ValueError:
                self._write(b"\a")
                return 0
            # No "z\r" transmit acknowledgement: python-can ignores it, and every such line would cost the
            # controller one empty receive call.
            if self.sink is not None:
                self.sink(can_id, data, kind == "r")
            self.frames_in += 1
            return 1
        self.commands.append(line)
        if kind in {"O", "L"}:
            self.is_open = True
            self._write(b"\r")
        elif kind == "C":
            self.is_open = False
            self._write(b"\r")
        elif kind in "Ss":
            self._write(b"\r")
        elif kind == "V":
            self._write(b"V1013\r")
        elif kind == "N":
            self._write(b"NWMRT\r")
        elif kind == "F":
            self._write(b"F00\r")
        elif kind in "TR":
            self._write(b"Z\r")  # extended frames: acknowledged, not used by CAN Simple here
        else:
            self._write(b"\a")
        return 0
