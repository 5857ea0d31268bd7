"""The python-can ``.mcap`` reader and writer plugins (``can.Logger``, ``can.LogReader``)."""
