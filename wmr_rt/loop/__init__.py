"""The real-time loop: one control tick over the bus (ControlLoop), the fixed-rate scheduler and its accounting, and
the real-time set-up (SCHED_FIFO, mlockall, CPU pinning). Its status codes are the package's (:mod:`wmr_rt.status`).
"""
