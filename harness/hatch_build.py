"""Build hook of wmr-rt-harness: only the editable install is allowed (see pyproject.toml beside this file)."""

from __future__ import annotations

from typing import Any

from hatchling.builders.hooks.plugin.interface import BuildHookInterface


class EditableOnly(BuildHookInterface):  # type: ignore[misc]
    """Refuse a wheel or an sdist: the harness is never published (its top-level names are hil, tools, ...)."""

    def initialize(self, version: str, build_data: dict[str, Any]) -> None:
        if version != "editable":
            raise RuntimeError(
                "wmr-rt-harness is installed editable from a checkout only (pip install -e . -e './harness[dev]'),"
                " never built as a wheel or sdist; the robot installs wmr-rt alone (README: Installing on the robot)"
            )
