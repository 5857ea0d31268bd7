"""Run the project on aarch64 without an aarch64 machine: Debian's arm64 CPython under qemu-user, set up without root.

``python -m ci.arm64 -- COMMAND`` (see ``__main__``); ``route`` sets up and runs (one process, N pytest shards,
or the host and aarch64 side by side), ``debian`` reads the archive's metadata and resolves dependencies,
``fetch`` downloads and checks, ``wheels`` brings aarch64 wheels from PyPI, ``project`` turns the checkout's
pyprojects into metadata, console scripts and requirements, ``cache`` keeps it all, ``same`` compares outputs,
and ``selection`` is the pytest plug-in that chooses the tests that mean something under emulation.
"""
