"""An emulated CiA 402 drive axis: the power state machine, its statusword, and what it does with the targets
(issue 29 item 4, the device side; the CANopen node around it, NMT, SDO, PDOs on SYNC, EMCY and heartbeat, comes
with the canopen package's LocalNode).

The transitions are CiA 402's (IEC 61800-7-201 figure "state machine"), numbered as there; the controlword is
decoded by its command bits (bit 0 switch on, 1 enable voltage, 2 quick stop (low active), 3 enable operation, 7
fault reset):

=====================  ==================  =============================================
command                bits 7,3,2,1,0      transitions
=====================  ==================  =============================================
shutdown               0 x 1 1 0           2, 6, 8
switch on              0 0 1 1 1           3 (5 from OPERATION ENABLED: disable operation)
enable operation       0 1 1 1 1           4, 16 (3 + 4 from READY TO SWITCH ON)
disable voltage        0 x x 0 x           7, 9, 10, 12
quick stop             0 x 0 1 x           7, 10, 11
fault reset            0 -> 1              15 (the rising edge)
=====================  ==================  =============================================

Quick stop option code (0x605A): 1-3 (default 2, "slow down on quick stop ramp") end the quick stop in SWITCH ON
DISABLED once stopped (transition 12, automatic); 5-7 stay in QUICK STOP ACTIVE, from which enable operation
resumes (16). A fault (:meth:`Cia402Device.fault`) goes through FAULT REACTION ACTIVE (13) to FAULT (14) at the
next :meth:`Cia402Device.step`.
"""

from __future__ import annotations

from wmr_rt.drive.cia402 import Mode, State

#: The statusword's state bits per state (bit 5 quick stop is high when NOT quick-stopping), before bits 4 and 9.
_STATE_BITS = {
    State.NOT_READY_TO_SWITCH_ON: 0x0000,
    State.SWITCH_ON_DISABLED: 0x0040,
    State.READY_TO_SWITCH_ON: 0x0021,
    State.SWITCHED_ON: 0x0023,
    State.OPERATION_ENABLED: 0x0027,
    State.QUICK_STOP_ACTIVE: 0x0007,
    State.FAULT_REACTION_ACTIVE: 0x000F,
    State.FAULT: 0x0008,
}
VOLTAGE_ENABLED = 0x0010  # bit 4: the power stage is supplied
REMOTE = 0x0200  # bit 9: the drive takes its commands from the bus
TARGET_REACHED = 0x0400  # bit 10 (quick stop: stopped)


class Cia402Device:
    """One axis of a CiA 402 drive (:data:`State`), powered on into SWITCH ON DISABLED (transitions 0 and 1)."""

    def __init__(self, quick_stop_option: int = 2) -> None:
        if quick_stop_option not in (0, 1, 2, 3, 5, 6, 7):
            raise ValueError(f"quick stop option code 0x605A: 0-3 or 5-7, got {quick_stop_option!r}")
        self.quick_stop_option = quick_stop_option
        self.state = State.SWITCH_ON_DISABLED
        self.controlword = 0
        self.mode = 0  # modes of operation 0x6060 (the display 0x6061 follows it at once here)
        self.target_torque = 0  # 0x6071 [per mille of rated]
        self.target_velocity = 0  # 0x60FF [increments/s]
        self.torque_offset = 0  # 0x60B2 [per mille of rated]: CSV's torque feed-forward
        self.error_code = 0  # 0x603F: the last fault's EMCY error code
        self.fault_stuck = False  # a fault that a reset cannot clear (the hardware still faulty)
        self.stopped = False  # quick stop: the axis has come to rest (the plant says so)
        self.transitions: list[tuple[State, State, int]] = []  # (from, to, number): what happened, in order

    # --- the words ------------------------------------------------------------------------------------------

    @property
    def statusword(self) -> int:
        """0x6041 for the current state: the state bits, voltage enabled where the power stage is on, remote."""
        sw = _STATE_BITS[self.state] | REMOTE
        if self.state in (
            State.READY_TO_SWITCH_ON,
            State.SWITCHED_ON,
            State.OPERATION_ENABLED,
            State.QUICK_STOP_ACTIVE,
        ):
            sw |= VOLTAGE_ENABLED
        if self.state is State.QUICK_STOP_ACTIVE and self.stopped:
            sw |= TARGET_REACHED
        return sw

    def _go(self, to: State, number: int) -> None:
        self.transitions.append((self.state, to, number))
        self.state = to

    def write_controlword(self, cw: int) -> None:
        """0x6040 written (an RPDO or SDO): the transition its command asks for in the current state, if any."""
        prev, self.controlword = self.controlword, cw & 0xFFFF
        s = self.state
        if s is State.FAULT:
            if cw & 0x80 and not prev & 0x80 and not self.fault_stuck:
                self.error_code = 0
                self._go(State.SWITCH_ON_DISABLED, 15)
            return
        if cw & 0x80 or s in (State.FAULT_REACTION_ACTIVE, State.NOT_READY_TO_SWITCH_ON):
            return  # fault reset outside FAULT does nothing; the automatic states do not listen
        voltage = bool(cw & 0x02)
        quick = not cw & 0x04  # quick stop is low active
        low = cw & 0x0F
        if not voltage:  # disable voltage: 7, 9, 10, 12
            number = {
                State.READY_TO_SWITCH_ON: 7,
                State.OPERATION_ENABLED: 9,
                State.SWITCHED_ON: 10,
                State.QUICK_STOP_ACTIVE: 12,
            }.get(s)
            if number is not None:
                self._go(State.SWITCH_ON_DISABLED, number)
            return
        if quick:  # quick stop: 11 from OPERATION ENABLED; 7 / 10 leave to SWITCH ON DISABLED
            if s is State.OPERATION_ENABLED:
                self.stopped = False
                self._go(State.QUICK_STOP_ACTIVE, 11)
            elif s is State.READY_TO_SWITCH_ON:
                self._go(State.SWITCH_ON_DISABLED, 7)
            elif s is State.SWITCHED_ON:
                self._go(State.SWITCH_ON_DISABLED, 10)
            return
        if low & 0x07 == 0x06:  # shutdown (x110)
            number = {State.SWITCH_ON_DISABLED: 2, State.SWITCHED_ON: 6, State.OPERATION_ENABLED: 8}.get(s)
            if number is not None:
                self._go(State.READY_TO_SWITCH_ON, number)
        elif low == 0x07:  # switch on / disable operation
            if s is State.READY_TO_SWITCH_ON:
                self._go(State.SWITCHED_ON, 3)
            elif s is State.OPERATION_ENABLED:
                self._go(State.SWITCHED_ON, 5)
        elif low == 0x0F:  # enable operation
            if s is State.SWITCHED_ON:
                self._go(State.OPERATION_ENABLED, 4)
            elif s is State.READY_TO_SWITCH_ON:
                self._go(State.SWITCHED_ON, 3)
                self._go(State.OPERATION_ENABLED, 4)
            elif s is State.QUICK_STOP_ACTIVE and self.quick_stop_option >= 5:
                self._go(State.OPERATION_ENABLED, 16)

    def fault(self, error_code: int, stuck: bool = False) -> None:
        """The drive detects a fault (EMCY ``error_code``, CiA 301/402: e.g. 0x2310 over-current, 0x3210 DC link
        over-voltage, 0x4310 drive over-temperature, 0x8130 heartbeat/life guard): transition 13 from any state."""
        self.error_code = error_code
        self.fault_stuck = stuck
        if self.state not in (State.FAULT, State.FAULT_REACTION_ACTIVE):
            self._go(State.FAULT_REACTION_ACTIVE, 13)

    def clear_hardware_fault(self) -> None:
        """The cause is gone: a fault reset can now clear FAULT."""
        self.fault_stuck = False

    def step(self, speed_abs: float = 0.0, rest: float = 1e-3) -> None:
        """The automatic transitions, once per drive cycle: 14 (the fault reaction done), and with a quick stop
        option 1-3, 12 once the axis is at rest (``speed_abs`` [turn/s] below ``rest``)."""
        if self.state is State.FAULT_REACTION_ACTIVE:
            self._go(State.FAULT, 14)
        elif self.state is State.QUICK_STOP_ACTIVE:
            self.stopped = speed_abs < rest
            if self.stopped and self.quick_stop_option in (1, 2, 3):
                self._go(State.SWITCH_ON_DISABLED, 12)

    # --- what the power stage does --------------------------------------------------------------------------

    @property
    def enabled(self) -> bool:
        """The targets reach the motor (OPERATION ENABLED)."""
        return self.state is State.OPERATION_ENABLED

    @property
    def braking(self) -> bool:
        """Quick stop: the drive brakes on its own ramp, whatever the targets say."""
        return self.state is State.QUICK_STOP_ACTIVE and not self.stopped

    def torque_target_permille(self) -> int:
        """The torque the targets ask for [per mille of rated]: CST's target torque when enabled, else 0."""
        return self.target_torque if self.enabled and self.mode == Mode.CST else 0
