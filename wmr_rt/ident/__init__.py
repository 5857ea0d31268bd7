"""Identification: the robot's parameters theta from its own flight log (``wmr-rt identify``, issue 28), by least
squares on the law's own filtered regressor. It reads logs (the flight log's reader) and runs the law's filter
(:class:`~wmr_rt.law.adaptive.IdentificationFilter`): a unit above both."""
