"""Status codes returned by the control step: :class:`Status`, an ``IntEnum`` (its members are ints, compared
and stored as ints: the hot path raises nothing and allocates nothing).

A non-zero code other than :attr:`Status.OK` means the step commanded zero torque. Codes at or above
:attr:`Status.SAFE_STOP` latch: the controller stays stopped until it is activated again. The values are written
into the flight log's telemetry and must not change (logs written before must still read).
"""

from __future__ import annotations

import signal as _signal
from enum import IntEnum


class Status(IntEnum):
    """The control step's status (written into the telemetry's ``status`` column as its integer value)."""

    OK = 0
    NOT_ACTIVE = 1  # step() called before activate(): zero torque
    SAFE_STOP = 16  # latched safe stop (generic)
    NONFINITE_INPUT = 17  # a measurement was NaN or infinite
    NONFINITE_OUTPUT = 18  # the law produced a NaN or infinite torque
    STALE_FEEDBACK = 19  # a wheel's feedback is older than the configured number of periods
    BUS_ERROR = 20  # a command frame could not be sent
    OVERRUN_LIMIT = 21  # too many consecutive deadline overruns
    NODE_ERROR = 22  # a drive's heartbeat reports an error or that it left closed loop
    RECORDER_FAILED = 23  # the flight recorder could not write (or died) and the configuration says stop
    COMMAND_GAP = 24  # the time between two torque commands sent exceeded the configured limit (a stalled loop)
    # Reported by the session, never returned by the step: the live reference refused a packet beyond its limits and
    # brought the reference to rest (a controlled stop; the torques were not cut).
    REFERENCE_REFUSED = 25


def name(code: int) -> str:
    """A readable name for a status code (``stale_feedback``); one not in :class:`Status` (a newer log's):
    ``status_N``."""
    try:
        return Status(code).name.lower()
    except ValueError:
        return f"status_{code}"


#: Every signal whose default action would end the process, and that a process can catch: the controller stops
#: under control on each (zero torque, IDLE, the log finished; exit status 128 + N) and the flight log's writer
#: ignores them (its parent decides when the log ends). Left out: SIGKILL and SIGSTOP (they cannot be caught), the
#: signals whose default is to ignore or to suspend (SIGCHLD, SIGCONT, SIGURG, SIGWINCH, SIGTSTP, SIGTTIN, SIGTTOU),
#: and the hardware faults SIGSEGV, SIGBUS, SIGILL and SIGFPE: a handler that returns from a real one re-runs the
#: faulting instruction for ever (the drives' watchdog is the protection against a crashed interpreter). And
#: SIGPIPE: Python ignores it from the start, so a write to a closed pipe fails with EPIPE where it happens (a lost
#: output, a writer gone), and one sent by ``kill`` changes nothing; a handler could not tell the two apart.
STOP_SIGNALS: tuple[int, ...] = tuple(
    int(s)
    for s in sorted(_signal.valid_signals())
    if int(s)
    not in {
        int(getattr(_signal, n))
        for n in (
            "SIGKILL",
            "SIGSTOP",
            "SIGCHLD",
            "SIGCONT",
            "SIGURG",
            "SIGWINCH",
            "SIGTSTP",
            "SIGTTIN",
            "SIGTTOU",
            "SIGSEGV",
            "SIGPIPE",
            "SIGBUS",
            "SIGILL",
            "SIGFPE",
        )
        if hasattr(_signal, n)
    }
)


def signal_name(signum: int) -> str:
    """``SIGHUP``, ..., and ``SIGRTMIN+N`` for the real-time signals that have no name of their own."""
    try:
        return _signal.Signals(signum).name
    except ValueError:
        return f"SIGRTMIN+{signum - int(_signal.SIGRTMIN)}"
