"""The ``wmr-rt`` command (``python -m wmr_rt.cli``): its entry point, the subcommands the controller ships (``run``,
``service``), the shared argument types and the check of output paths.
"""
