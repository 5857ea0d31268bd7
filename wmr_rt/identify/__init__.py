"""Learning theta = [m, I, m_c d] from a flight log: least squares on the law's own filtered regressor."""

from wmr_rt.identify.core import Identification, identify_log

__all__ = ["Identification", "identify_log"]
