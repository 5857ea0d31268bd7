"""The real-time loop: one control tick over the bus (ControlLoop), the fixed-rate scheduler and its accounting, the
real-time set-up (SCHED_FIFO, mlockall, CPU pinning) and the status codes.
"""
