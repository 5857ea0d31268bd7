"""The cache of the aarch64 route: keyed folders that are either complete (with a stamp) or rebuilt.

Each part of the route (the Debian trees, the installed wheels, the checkout's metadata) lives in a folder named by
a key, the SHA-256 of the JSON *spec* it was built from: the suite and package roots, the pinned requirements,
the pyproject tables. A folder counts as built only when its ``stamp.json`` holds the same key and the layout
version; building writes the stamp last, so a run that died half-way leaves a folder that the next run removes
and rebuilds. A spec that changes (a new pin, another root package) gets a new folder; old folders of the same
kind are pruned, the newest :data:`KEEP` kept. Nothing here touches the network: a run whose stamps all match
uses the cache as it is.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

#: Bump when the folders' layout changes, so an older cache is rebuilt rather than misread.
LAYOUT = 1
STAMP = "stamp.json"
#: Folders of one kind kept after a build (the current one and the one before, for a checkout on another branch).
KEEP = 2


def default_root() -> Path:
    """``$WMR_RT_ARM64_CACHE``, else ``$XDG_CACHE_HOME/wmr-rt/aarch64`` (``~/.cache/wmr-rt/aarch64``)."""
    explicit = os.environ.get("WMR_RT_ARM64_CACHE")
    if explicit:
        return Path(explicit)
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "wmr-rt" / "aarch64"


def spec_key(spec: Mapping[str, Any]) -> str:
    """The SHA-256 of the spec's canonical JSON (sorted keys, no spaces), with the layout version in it."""
    text = json.dumps({"layout": LAYOUT, **spec}, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


@dataclass(frozen=True)
class Entry:
    """One keyed folder: ``ROOT/KIND-KEY12``."""

    root: Path
    kind: str
    key: str

    @property
    def path(self) -> Path:
        return self.root / f"{self.kind}-{self.key[:12]}"

    @property
    def stamp_path(self) -> Path:
        return self.path / STAMP

    def stamp(self) -> dict[str, Any] | None:
        """The stamp's content when the folder is complete for this key, else None."""
        try:
            data = json.loads(self.stamp_path.read_text())
        except (OSError, ValueError):
            return None
        if not isinstance(data, dict) or data.get("key") != self.key or data.get("layout") != LAYOUT:
            return None
        return data

    def ready(self) -> bool:
        return self.stamp() is not None

    def start(self) -> Path:
        """A clean folder to build into (what a half-finished build left is removed)."""
        shutil.rmtree(self.path, ignore_errors=True)
        self.path.mkdir(parents=True)
        return self.path

    def finish(self, record: Mapping[str, Any]) -> None:
        """Write the stamp (atomically, last): the folder now counts as built."""
        data = {"layout": LAYOUT, "key": self.key, "kind": self.kind, "built": time.time(), **record}
        tmp = self.stamp_path.with_suffix(".tmp")
        tmp.write_text(json.dumps(data, indent=1, sort_keys=True) + "\n")
        tmp.replace(self.stamp_path)

    def prune(self, keep: int = KEEP) -> list[Path]:
        """Remove the oldest folders of this kind beyond ``keep`` (this one always stays); return what went."""
        others = []
        for folder in self.root.glob(f"{self.kind}-*"):
            if folder == self.path or not folder.is_dir():
                continue
            try:
                built = float(json.loads((folder / STAMP).read_text()).get("built", 0.0))
            except (OSError, ValueError, AttributeError):
                built = 0.0
            others.append((built, folder))
        others.sort(reverse=True)
        gone = [folder for _, folder in others[max(keep - 1, 0) :]]
        for folder in gone:
            shutil.rmtree(folder, ignore_errors=True)
        return gone
