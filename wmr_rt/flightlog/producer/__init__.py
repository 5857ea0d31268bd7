"""The producer: what the control step records (the step record) and hands to the writer process through
preallocated rings in shared memory (the telemetry). The only part of the flight log that runs in the control loop.
"""
