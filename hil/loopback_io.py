"""An in-process, allocation-free :class:`~wmr_rt.drive.frame_io.FrameIO` for tests and benchmarks.

The controller's sends stay in their slots (read them with :meth:`LoopbackIO.sent`); the test side injects
frames into preallocated receive slots with :meth:`LoopbackIO.inject` and they are delivered at the next poll.
"""

from __future__ import annotations

from wmr_rt.drive.frame_io import FrameHandler, FrameIO, TxSlot


class _Tx:
    __slots__ = ("count",)

    def __init__(self) -> None:
        self.count = 0.0


class LoopbackIO(FrameIO):
    """Frames held in preallocated buffers; nothing leaves the process."""

    def __init__(self, rx_capacity: int = 16) -> None:
        super().__init__()
        self.rx_data = [bytearray(8) for _ in range(rx_capacity)]
        self.rx_node = [0] * rx_capacity
        self.rx_cmd = [0] * rx_capacity
        self.rx_dlc = [0] * rx_capacity
        self.rx_count = 0  # frames waiting (small int)
        self.slots: dict[int, TxSlot] = {}
        self.fail_sends = False  # set to make every send fail (bus-error tests)
        self.one_off: list[tuple[int, bytes, bool]] = []  # frames sent with send_frame

    def tx_slot(self, can_id: int, dlc: int) -> TxSlot:
        slot = TxSlot(can_id, bytearray(dlc), _Tx())
        self.slots[can_id] = slot
        return slot

    def _send(self, slot: TxSlot) -> int:
        if self.fail_sends:
            self.send_errors += 1.0
            self.last_error = "loopback: sends disabled"
            return 1
        slot.native.count += 1.0
        return 0

    def _send_frame(self, can_id: int, data: bytes, remote: bool, dlc: int | None) -> int:
        if self.fail_sends:
            self.send_errors += 1.0
            self.last_error = "loopback: sends disabled"
            return 1
        self.one_off.append((can_id, bytes(data), remote))
        return 0

    def inject(self, node_id: int, cmd_id: int, dlc: int) -> bytearray:
        """Reserve the next receive slot for a frame and return its 8-byte payload buffer to pack into."""
        i = self.rx_count
        if i >= len(self.rx_data):
            self.dropped += 1.0
            return self.rx_data[-1]
        self.rx_node[i] = node_id
        self.rx_cmd[i] = cmd_id
        self.rx_dlc[i] = dlc
        self.rx_count = i + 1
        return self.rx_data[i]

    def _poll(self, handler: FrameHandler) -> int:
        n = self.rx_count
        i = 0
        while i < n:
            handler(self.rx_node[i], self.rx_cmd[i], self.rx_data[i], self.rx_dlc[i])
            i += 1
        self.rx_count = 0
        return n

    def sent(self, can_id: int) -> TxSlot:
        """The slot of a transmitted id (its ``data`` holds the last payload)."""
        return self.slots[can_id]
