"""Configuration: the controller's parameters and the robot's (bus, drives, loop, log), loaded from TOML and validated
key by key; the reference of every key (docs/config.md).
"""
