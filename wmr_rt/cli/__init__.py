"""The ``wmr-rt`` command (``python -m wmr_rt.cli``): its entry point, two of the subcommands the controller ships
(``run``, ``service``; ``log`` and ``doctor`` live in ``flightlog/`` and ``doctor/``), the shared argument types and
the check of output paths.
"""
