"""``wmr-rt doctor``: the checks of whether this machine is ready to drive the robot (the command is
:mod:`wmr_rt.cli.doctor`)."""
