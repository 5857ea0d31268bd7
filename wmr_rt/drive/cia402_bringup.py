"""Bring-up and shutdown of CiA 402 drives with the ``canopen`` package (issue 29 item 2; decision D90).

canopen's :class:`canopen.RemoteNode` (one per node, its object dictionary from the configured EDS: the harness's
``firmware_model/data/wmr_rt_cia402.eds`` or the user's own drive's) does the SDO transfers and the PDO mapping;
nothing of canopen runs after bring-up. Its :class:`canopen.Network` sits on the loop's own
:class:`~wmr_rt.drive.frame_io.FrameIO` (:class:`FrameIOBus`: canopen's sends become ``FrameIO.send_frame``, which the
flight log's tap sees), never ``connect()``-ed: no python-can ``Notifier``, no thread of canopen's reads the bus. The
frames reach canopen only while bring-up or shutdown waits (:meth:`Cia402Bringup.pump`: the FrameIO polled and each
frame handed to ``Network.notify`` and to the drive's own decoder), on the session's clock and sleep, so the lockstep
harness's simulated time runs the emulated node meanwhile. canopen's SDO client waits on a queue
(:class:`PumpedQueue`) that pumps instead of blocking. While the loop runs nobody calls canopen: its subscriptions
see nothing, allocate nothing, steal nothing.

Bring-up, node by node, each step bounded and its failure a :class:`~wmr_rt.drive.bringup.BringupError` naming the
node (and axis), the object and the state, after the shutdown:

1. NMT reset communication, the boot-up message within ``timeouts.heartbeat`` (a missing node stops here), NMT
   pre-operational;
2. SDO: per axis the modes of operation 0x6060 (CST 10, CSV 9), the rated torque 0x6076 read (unless
   ``[drive.cia402] rated_torque`` gives it), the quick stop option 0x605A = 2 (slow down on the quick stop ramp, then
   switch on disabled); the node's heartbeat producer 0x1017 (``heartbeat_ms``) and consumer 0x1016 sub 1 (the
   master's id and ``[drive] watchdog_timeout``); the PDOs with canopen's pdo API: per axis one RPDO and two TPDOs
   (:mod:`~wmr_rt.drive.cia402_drive`'s layouts), transmission type 1 (on SYNC), the EDS's other PDOs disabled;
3. NMT start, a heartbeat saying OPERATIONAL within ``timeouts.heartbeat``;
4. per axis the 402 state machine to OPERATION ENABLED over SDO (0x6040 written, 0x6041 read;
   :func:`~wmr_rt.drive.cia402.enable_step`: a FAULT first gets its fault reset) within ``timeouts.closed_loop``;
5. the zero command and a SYNC: both wheels' TPDOs (feedback, OPERATION ENABLED) within ``timeouts.closed_loop``.

The master's heartbeat goes out every ``heartbeat_ms`` through every wait (the drives' consumer watches it from step 2
on). Shutdown: the zero target, disable voltage (0x6040 = 0x00, on the RPDOs and over SDO), each axis's state read
back, NMT pre-operational; it never raises for the bus.
"""

from __future__ import annotations

import queue
from collections.abc import Callable
from pathlib import Path
from typing import Any

from wmr_rt.drive import cia402 as co
from wmr_rt.drive.bringup import BringupError, BringupSession, Timeouts
from wmr_rt.drive.cia402 import (
    NMT_STATES,
    Command,
    State,
    decode_state,
    enable_step,
    feedback_layout,
    pdo_cobs,
    state_layout,
)

#: NMT commands (CiA 301).
NMT_START, NMT_STOP, NMT_PREOP, NMT_RESET_COMM = 0x01, 0x02, 0x80, 0x82
#: The quick stop option bring-up writes: slow down on the quick stop ramp, then SWITCH ON DISABLED.
QUICK_STOP_OPTION = 2


def import_canopen() -> Any:
    """The canopen package (bring-up's only), or a BringupError saying how to install it."""
    try:
        import canopen
    except ImportError:  # pragma: no cover - installed with the harness and with wmr_rt[cia402]
        raise BringupError(
            'protocol "cia402" brings the drives up with the canopen package: pip install "wmr_rt[cia402]"'
        ) from None
    return canopen


class FrameIOBus:
    """The loop's FrameIO as the python-can bus canopen's Network sends on (receiving: :meth:`Cia402Bringup.pump`)."""

    def __init__(self, io: Any) -> None:
        self.io = io
        self.channel_info = getattr(io, "description", "frame-io")

    def send(self, msg: Any, timeout: float | None = None) -> None:
        import can

        if self.io.send_frame(msg.arbitration_id, bytes(msg.data)) != 0:
            raise can.CanOperationError(self.io.last_error or "send failed")


class PumpedQueue:
    """canopen's SDO response queue, waited on by pumping the bus on the session's clock (never a thread's block)."""

    def __init__(self, pump: Callable[[], None], clock: Callable[[], float], sleep: Callable[[float], None]) -> None:
        self.items: list[bytes] = []
        self.pump = pump
        self.clock = clock
        self.sleep = sleep
        self.interval = 0.001

    def put(self, item: bytes) -> None:
        self.items.append(item)

    def empty(self) -> bool:
        """canopen asks before each request whether stale responses wait (and would replace the queue): they are
        dropped here, and the queue stays this one."""
        self.items.clear()
        return True

    def get(self, block: bool = True, timeout: float | None = None) -> bytes:
        end = self.clock() + (timeout or 0.0)
        while True:
            if not self.items:
                self.pump()
            if self.items:
                return self.items.pop(0)
            if not block or self.clock() >= end:
                raise queue.Empty
            self.sleep(self.interval)


class Cia402Bringup(BringupSession[Any, Any]):
    """Bring-up and shutdown of the CiA 402 drives (the drive interface's :class:`~wmr_rt.drive.interface.Bringup`;
    module docstring)."""

    def __init__(
        self,
        drive: Any,  # a Cia402Drive (wmr_rt.drive.cia402_drive builds this one: not imported here, no cycle)
        clock: Callable[[], float],
        sleep: Callable[[float], None],
        timeouts: Timeouts | None,
        on_line: Callable[[str], None] | None,
    ) -> None:
        super().__init__(drive, drive.io, clock, sleep, timeouts, on_line)
        self.canopen: Any = None
        self.network: Any = None
        self.remote: dict[int, Any] = {}
        self.heard: dict[int, int] = {}  # node -> the NMT state of its last heartbeat
        self.booted: set[int] = set()  # nodes whose boot-up message came since their reset
        self.emcy: dict[int, int] = {}  # node -> its last EMCY's error code
        self._hb_next = -1.0
        self.wheels: tuple[tuple[Any, str], ...] = ((drive.right, "right wheel"), (drive.left, "left wheel"))

    def waiting(self) -> str:
        d = self.drive
        if d.dual:
            what = f"the dual-axis CiA 402 drive node {d.nodes[0]}"
        else:
            what = f"the CiA 402 drives nodes {d.nodes[0]} (right wheel) and {d.nodes[1]} (left wheel)"
        return f"waiting for {what} on {self.io.description}"

    def _name(self, node: int) -> str:
        names = [side for w, side in self.wheels if w.node == node]
        return f"node {node} ({' and '.join(names)})"

    # --- the bus while bring-up waits ----------------------------------------------------------------------------

    def _deliver(self, node_id: int, cmd_id: int, data: Any, dlc: int) -> int:
        can_id = (node_id << 5) | cmd_id
        payload = bytes(data[:dlc])
        if 0x701 <= can_id <= 0x77F and dlc >= 1:
            self.heard[can_id - 0x700] = payload[0] & 0x7F
            if payload[0] == 0:
                self.booted.add(can_id - 0x700)
        elif 0x081 <= can_id <= 0x0FF and dlc >= 2:
            code = payload[0] | (payload[1] << 8)
            if code:
                self.emcy[can_id - 0x080] = code
        if self.network is not None:
            self.network.notify(can_id, payload, self.io.rx_time)
        return int(self.drive.on_frame(node_id, cmd_id, data, dlc))

    def pump(self) -> None:
        """What arrived, to canopen and to the drive's decoder; the master's heartbeat when it is due."""
        self.io.poll(self._deliver)
        now = self.clock()
        if self._hb_next >= 0.0 and now >= self._hb_next:
            self.drive.send_heartbeat()
            self._hb_next = now + self.drive.heartbeat_ms / 1000.0

    def wait(self, done: Callable[[], bool], timeout: float) -> bool:
        """Pump until ``done()`` or ``timeout`` [s] on the session's clock."""
        end = self.clock() + timeout
        while True:
            self.pump()
            if done():
                return True
            if self.clock() >= end:
                return False
            self.sleep(self.timeouts.poll_interval)

    def nmt(self, command: int, node: int) -> None:
        if self.io.send_frame(co.NMT, bytes((command, node))) != 0:
            raise BringupError(f"{self._name(node)}: sending NMT command 0x{command:02X} failed: {self.io.last_error}")

    # --- SDO ------------------------------------------------------------------------------------------------------

    def _sdo_error(self, node: int, what: str, index: int, sub: int, exc: Exception) -> BringupError:
        return BringupError(f"{self._name(node)}: SDO {what} of 0x{index:04X} sub {sub}: {exc}")

    def _var(self, node: int, index: int, sub: int = 0) -> Any:
        od = self.remote[node].object_dictionary
        if index not in od:
            raise BringupError(f"{self._name(node)}: object 0x{index:04X} is not in its EDS {self.drive.eds}")
        entry = od[index]
        if sub:
            if sub not in entry:
                raise BringupError(f"{self._name(node)}: object 0x{index:04X} sub {sub} is not in its EDS")
            return self.remote[node].sdo[index][sub]
        return self.remote[node].sdo[index]

    def read(self, node: int, index: int, sub: int = 0) -> int:
        var = self._var(node, index, sub)
        try:
            return int(var.raw)
        except (self.canopen.SdoAbortedError, self.canopen.SdoCommunicationError) as exc:
            raise self._sdo_error(node, "upload", index, sub, exc) from None

    def write(self, node: int, index: int, value: int, sub: int = 0) -> None:
        var = self._var(node, index, sub)
        try:
            var.raw = value
        except (self.canopen.SdoAbortedError, self.canopen.SdoCommunicationError) as exc:
            raise self._sdo_error(node, f"download of {value}", index, sub, exc) from None

    # --- the steps ------------------------------------------------------------------------------------------------

    def _connect(self) -> None:
        canopen = self.canopen = import_canopen()
        eds = Path(self.drive.eds)
        if not eds.is_file():
            raise BringupError(f"[drive.cia402] eds: no EDS file at {eds}")
        self.network = canopen.Network(FrameIOBus(self.io))  # never connect()-ed: no notifier thread (D90)
        for node in dict.fromkeys(self.drive.nodes):
            remote = canopen.RemoteNode(node, str(eds))
            self.network.add_node(remote)
            remote.sdo.responses = PumpedQueue(self.pump, self.clock, self.sleep)
            remote.sdo.RESPONSE_TIMEOUT = max(self.timeouts.version, 10 * self.timeouts.poll_interval)
            self.remote[node] = remote

    def _boot(self, node: int) -> None:
        t = self.timeouts
        self.booted.discard(node)
        self.nmt(NMT_RESET_COMM, node)
        if not self.wait(lambda: node in self.booted, t.heartbeat):
            raise BringupError(
                f"{self._name(node)}: no boot-up message within {t.heartbeat:g} s of NMT reset communication"
                f" (heard {self._heard(node)}): is it powered, on this bus, at this bit rate, at this node id?"
            )
        self.nmt(NMT_PREOP, node)

    def _heard(self, node: int) -> str:
        state = self.heard.get(node)
        return "nothing" if state is None else f"NMT {NMT_STATES.get(state, str(state))}"

    def _configure(self, node: int) -> None:
        d = self.drive
        for w, side in self.wheels:
            if w.node != node:
                continue
            o = w.offset
            self.write(node, co.MODES_OF_OPERATION + o, int(d.mode))
            if d.rated_override > 0.0:
                rated = d.rated_override
            else:
                od = self.remote[node].object_dictionary
                if co.RATED_TORQUE + o not in od:
                    raise BringupError(
                        f"{w.where} ({side}): its EDS has no rated torque 0x{co.RATED_TORQUE + o:04X}: give"
                        " [drive.cia402] rated_torque"
                    )
                milli = self.read(node, co.RATED_TORQUE + o)
                if milli <= 0:
                    raise BringupError(
                        f"{w.where} ({side}): rated torque 0x{co.RATED_TORQUE + o:04X} reads {milli} mN m: give"
                        " [drive.cia402] rated_torque"
                    )
                rated = milli / 1000.0
            w.set_rated(rated)
            self.write(node, co.QUICK_STOP_OPTION + o, QUICK_STOP_OPTION)
        self.write(node, 0x1017, d.heartbeat_ms)
        consumer_ms = round(d.watchdog_timeout * 1000.0)
        self.write(node, 0x1016, (d.master_id << 16) | consumer_ms, sub=1)
        self._map_pdos(node)

    def _map_pdos(self, node: int) -> None:
        remote = self.remote[node]
        od = remote.object_dictionary
        want_rx: dict[int, tuple[int, Any]] = {}
        want_tx: dict[int, tuple[int, Any]] = {}
        for w, _ in self.wheels:
            if w.node != node:
                continue
            rx, fb, st = pdo_cobs(node, w.axis)
            want_rx[1 + w.axis] = (rx, w.rpdo)
            want_tx[1 + 2 * w.axis] = (fb, feedback_layout(w.axis))
            want_tx[2 + 2 * w.axis] = (st, state_layout(w.axis))
        for maps, comm, want in ((remote.rpdo, 0x1400, want_rx), (remote.tpdo, 0x1800, want_tx)):
            for n in range(1, 5):
                if comm + n - 1 not in od:
                    if n in want:
                        raise BringupError(
                            f"{self._name(node)}: its EDS has no PDO 0x{comm + n - 1:04X}, which this layout needs"
                        )
                    continue
                pdo = maps[n]
                pdo.clear()
                if n in want:
                    cob, layout = want[n]
                    for e in layout.entries:
                        if e.index not in od:
                            raise BringupError(
                                f"{self._name(node)}: object 0x{e.index:04X} (PDO-mapped) is not in its EDS"
                            )
                        pdo.add_variable(e.index, e.subindex)
                    pdo.cob_id = cob
                    pdo.trans_type = 1  # synchronous: on every SYNC
                    pdo.enabled = True
                else:
                    base = 0x180 if comm == 0x1800 else 0x200  # the predefined connection set's
                    pdo.cob_id = pdo.predefined_cob_id or base + 0x100 * (n - 1) + node
                    pdo.enabled = False
                try:
                    pdo.save()
                except (self.canopen.SdoAbortedError, self.canopen.SdoCommunicationError) as exc:
                    raise BringupError(f"{self._name(node)}: writing PDO {pdo.name}'s mapping: {exc}") from None

    def _start(self, node: int) -> None:
        t = self.timeouts
        self.heard.pop(node, None)
        self.nmt(NMT_START, node)
        if not self.wait(lambda: self.heard.get(node) == 5, t.heartbeat + self.drive.heartbeat_ms / 1000.0):
            raise BringupError(
                f"{self._name(node)}: not OPERATIONAL within {t.heartbeat:g} s of NMT start (heard {self._heard(node)})"
            )

    def _enable(self, w: Any, side: str) -> None:
        t = self.timeouts
        node, o = w.node, w.offset
        end = self.clock() + t.closed_loop
        cw = 0
        sw = self.read(node, co.STATUSWORD + o)
        first = decode_state(sw)
        if first is State.FAULT:
            code = self.read(node, co.ERROR_CODE + o) if co.ERROR_CODE + o in self.remote[node].object_dictionary else 0
            self.say(f"{w.where} ({side}): FAULT (error code 0x{code:04X}) at bring-up: fault reset")
        while True:
            state = decode_state(sw)
            if state is State.OPERATION_ENABLED:
                break
            if self.clock() >= end:
                shown = state.name.replace("_", " ")
                raise BringupError(
                    f"{w.where} ({side}): statusword 0x{co.STATUSWORD + o:04X} = 0x{sw:04X} ({shown})"
                    f" did not reach OPERATION ENABLED within {t.closed_loop:g} s (controlword 0x{cw:02X} last)"
                )
            cw = enable_step(sw, cw)
            self.write(node, co.CONTROLWORD + o, cw)
            self.pump()
            sw = self.read(node, co.STATUSWORD + o)
        self.say(f"{w.where} ({side}): OPERATION ENABLED, {self.drive.mode.name}, rated torque {w.rated:g} N m")

    def _first_sync(self) -> None:
        d = self.drive
        t = self.timeouts
        d.set_controlword(Command.ENABLE_OPERATION)
        for w, _ in self.wheels:
            w.received = 0.0
            w.heartbeats = 0.0
        if d.velocity_mode:
            d.encode_velocity(0.0, 0.0)
        else:
            d.encode(0.0, 0.0)

        def fed() -> bool:
            return all(w.received > 0.0 and w.heartbeats > 0.0 for w, _ in self.wheels)

        end = self.clock() + t.closed_loop
        while True:
            if d.send() != 0:
                raise BringupError(f"sending the first RPDOs and SYNC failed: {self.io.last_error}")
            if self.wait(fed, 10 * t.poll_interval):
                break
            if self.clock() >= end:
                missing = [f"{w.where} ({side})" for w, side in self.wheels if not (w.received and w.heartbeats)]
                raise BringupError(
                    f"{', '.join(missing)}: no TPDOs (feedback 0x6064/0x606C, state 0x6041) answer the SYNC within"
                    f" {t.closed_loop:g} s"
                )
        for w, side in self.wheels:
            if w.axis_state != int(State.OPERATION_ENABLED):
                raise BringupError(f"{w.where} ({side}): its TPDO's statusword says {w.state.name} after enabling")

    def bring_up(self) -> list[str]:
        d = self.drive
        try:
            self._connect()
            self._hb_next = self.clock()  # the master's heartbeat from now on
            nodes = list(self.remote)
            for node in nodes:
                self._boot(node)
                self.say(f"{self._name(node)}: boot-up, PRE-OPERATIONAL")
            for node in nodes:
                self._configure(node)
                self._start(node)
                self.say(
                    f"{self._name(node)}: configured (heartbeat {d.heartbeat_ms} ms, consumer of master"
                    f" {d.master_id} at {d.watchdog_timeout:g} s, PDOs on SYNC), OPERATIONAL"
                )
            for w, side in self.wheels:
                self._enable(w, side)
            self._first_sync()
        except BaseException:
            self.shut_down()
            raise
        for w, _ in self.wheels:
            w.fault = False
            w.axis_error = False
            w.emcy_code = 0
            w.nmt_state = 5
        d.silent[0] = d.silent[1] = False
        self._hb_next = -1.0  # the loop's sends carry the heartbeat from here
        return self.log

    def shut_down(self) -> list[str]:
        """The zero target, disable voltage on the RPDOs and over SDO, each axis's state read back, NMT
        pre-operational. Never raises for the bus."""
        d = self.drive
        out: list[str] = []
        try:
            if d.velocity_mode:
                d.encode_velocity(0.0, 0.0)
            else:
                d.encode(0.0, 0.0)
            d.set_controlword(Command.DISABLE_VOLTAGE)
            d.send()
        except Exception as exc:  # a bus that is gone
            out.append(f"shutdown: {exc}")
        for w, side in self.wheels:
            if w.node not in self.remote:
                out.append(f"{w.where} ({side}): disable voltage sent on its RPDO (not confirmed: no SDO yet)")
                continue
            try:
                self.write(w.node, co.CONTROLWORD + w.offset, int(Command.DISABLE_VOLTAGE))
                state = decode_state(self.read(w.node, co.STATUSWORD + w.offset)).name.replace("_", " ")
                out.append(f"{w.where} ({side}): voltage disabled, {state}")
            except BringupError as exc:
                out.append(f"{w.where} ({side}): disable voltage sent, not confirmed ({exc})")
        for node in dict.fromkeys(d.nodes):
            if self.io.send_frame(co.NMT, bytes((NMT_PREOP, node))) == 0:
                out.append(f"{self._name(node)}: NMT pre-operational")
        self._hb_next = -1.0
        self.log.extend(out)
        return out
