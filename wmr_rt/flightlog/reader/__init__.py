"""Reading a flight log back (MCAP, finished or not), the streaming statistics of ``wmr-rt log info --full``, and
the identification of theta = [m, I, m_c d] from a log (``wmr-rt identify``).
"""
