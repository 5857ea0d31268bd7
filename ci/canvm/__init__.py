"""Run a command inside a guest Linux kernel that has CAN (vcan0, vcan1 up): User-Mode Linux, else QEMU/TCG."""
