"""The harness's subcommands of ``wmr-rt`` (sim, demo, bank, campaign, log plot), registered through the
``wmr_rt.commands`` and ``wmr_rt.log_commands`` entry points of harness/pyproject.toml."""
