"""The flight log: what the robot records of a run, and the tools that read it back.

- :mod:`~wmr_rt.flightlog.producer.step_record`: the step record, the one list of what a control step produces
  (name, unit, source, ROS type), from which the telemetry, the simulator's record and the CSV derive;
- :mod:`~wmr_rt.flightlog.producer.telemetry`: the step's records handed to the writer through preallocated rings in an
  anonymous shared buffer (the control step's side: allocation-free);
- :mod:`~wmr_rt.flightlog.recorder`: the MCAP channels and schemas, and
  :class:`~wmr_rt.flightlog.recorder.FlightRecorder`, which runs and watches the writer process;
- :mod:`~wmr_rt.flightlog.writer`: the writer process (``python -m wmr_rt.flightlog.writer``);
- :mod:`~wmr_rt.flightlog.writer.cdr` and :mod:`~wmr_rt.flightlog.writer.mcap_block`: the writer's CDR encoders,
  compiled once per schema, and its MCAP writer of whole blocks of messages (D46, D73);
- :mod:`~wmr_rt.flightlog.writer.live`: the live view, the log's channels served to Foxglove from the writer process;
- :mod:`~wmr_rt.flightlog.layout`: the Foxglove layout shipped with the project;
- :mod:`~wmr_rt.flightlog.reader.reader`: reading a log back, finished or not, damaged chunks reported and skipped;
- :mod:`~wmr_rt.cli.log`: ``wmr-rt log info|frames|export`` (``plot`` comes from the harness: it draws the
  paper's figures);
- :mod:`~wmr_rt.flightlog.retention`: logs kept within a disk budget;
- :mod:`~wmr_rt.flightlog.plugin.mcap_can`: the python-can ``.mcap`` reader and writer plugins.
"""
