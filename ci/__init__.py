"""The CI plumbing, apart from the product's tools: ``ci.canvm`` (the CAN VM the SocketCAN tests run in) and
``ci.arm64`` (the aarch64 route under qemu-user). ``make test-socketcan`` and ``make test-aarch64`` run them."""
