"""Comparison campaigns: scenarios x controllers x seeds, each run a lockstep HIL run (or an offline simulation),
on a serial, process-pool or Dask executor (:mod:`hil.campaign.engine`), from a TOML spec (:mod:`hil.campaign.spec`).
"""
