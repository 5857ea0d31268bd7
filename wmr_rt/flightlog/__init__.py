"""The flight log: what the robot records of a run, and the tools that read it back.

- :mod:`~wmr_rt.flightlog.telemetry`: the step's records handed to the writer through preallocated rings in an
  anonymous shared buffer (the control step's side: allocation-free);
- :mod:`~wmr_rt.flightlog.recorder`: the MCAP channels and schemas, and :class:`FlightRecorder`, which runs and
  watches the writer process;
- :mod:`~wmr_rt.flightlog.writer`: the writer process (``python -m wmr_rt.flightlog.writer``);
- :mod:`~wmr_rt.flightlog.reader`: reading a log back, finished or not, damaged chunks reported and skipped;
- :mod:`~wmr_rt.flightlog.cli`: ``wmr-rt log info|frames|export`` (``plot`` comes from the harness: it draws the
  paper's figures);
- :mod:`~wmr_rt.flightlog.mcap_can`: the python-can ``.mcap`` reader and writer plugins.
"""
