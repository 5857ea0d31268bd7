"""The writer process (``python -m wmr_rt.flightlog.writer``): it drains the rings, encodes CDR, writes the MCAP
file in blocks and serves the live view.
"""
