"""Choose the VM route: User-Mode Linux when it can be set up, else QEMU/TCG; say which one is used."""

from __future__ import annotations

from pathlib import Path

from ci.canvm import uml
from ci.canvm.common import Backend, Log, VmSetupError

ROUTES = ("auto", "uml", "qemu")


def prepare(route: str, cache: Path, log: Log) -> Backend:
    """Prepare ``route`` (``auto`` tries UML, then QEMU/TCG); raise VmSetupError naming every route's failure."""
    if route not in ROUTES:
        raise VmSetupError(f"unknown VM route {route!r}; choose one of {', '.join(ROUTES)}")
    failures: list[str] = []
    if route in ("auto", "uml"):
        try:
            return uml.prepare(cache, log)
        except VmSetupError as exc:
            failures.append(f"uml: {exc}")
            if route == "uml":
                raise
            log(f"User-Mode Linux unavailable ({exc}); falling back to QEMU/TCG")
    try:
        from ci.canvm import qemu  # written separately; imported only when the fallback is needed

        return qemu.prepare(cache, log)
    except VmSetupError as exc:
        failures.append(f"qemu-tcg: {exc}")
    raise VmSetupError("no VM with CAN could be started: " + "; ".join(failures))
