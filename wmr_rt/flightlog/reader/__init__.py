"""Reading a flight log back (MCAP, finished or not), and the streaming statistics of ``wmr-rt log info --full``."""
