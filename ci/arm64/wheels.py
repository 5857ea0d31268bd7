"""aarch64 wheels from PyPI with the host's pip: resolve, download against PyPI's hashes, install into a folder.

Three pip calls, all for the target (``--platform manylinux_2_X_aarch64 --python-version 3.Y --implementation cp
--abi cp3Y --only-binary=:all:``, so no sdist is ever built):

1. ``pip install --dry-run --report``: the full set of wheels for the requirements (pinned to the host's versions
   by a constraints file), each with the SHA-256 that the index publishes;
2. ``pip download --no-deps --require-hashes``: exactly those files, which pip checks against those hashes;
3. ``pip install --no-index --no-deps --target``: unpacked into the folder that goes on the aarch64 PYTHONPATH
   (``--no-compile``: the aarch64 interpreter writes its own bytecode on first import).

Only the first two use the network; the command lines are built by pure functions (tested).
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ci.arm64.fetch import sha256_of

#: The oldest perennial manylinux tag that aarch64 wheels use (manylinux2014 is manylinux_2_17).
OLDEST_GLIBC_MINOR = 17


class WheelError(RuntimeError):
    """A pip step that failed, or a wheel whose checksum did not hold."""


def platform_tags(glibc: tuple[int, int], machine: str = "aarch64") -> list[str]:
    """The platform tags a target with this glibc accepts, newest first: manylinux_2_N for N from the target's
    minor down to 17, and the legacy manylinux2014 alias."""
    major, minor = glibc
    if major != 2 or minor < OLDEST_GLIBC_MINOR:
        raise ValueError(f"glibc {major}.{minor}: no manylinux {machine} wheels for it")
    tags = [f"manylinux_2_{n}_{machine}" for n in range(minor, OLDEST_GLIBC_MINOR - 1, -1)]
    return [*tags, f"manylinux2014_{machine}"]


def target_options(python_version: str, glibc: tuple[int, int], machine: str = "aarch64") -> list[str]:
    """pip's options for the target interpreter: binary wheels only, for its platform, version and ABI."""
    major, minor = python_version.split(".")[:2]
    opts = ["--only-binary=:all:", "--python-version", f"{major}.{minor}", "--implementation", "cp"]
    opts += ["--abi", f"cp{major}{minor}"]
    for tag in platform_tags(glibc, machine):
        opts += ["--platform", tag]
    return opts


def constraints_text(pins: Mapping[str, str]) -> str:
    return "".join(f"{name}=={version}\n" for name, version in sorted(pins.items()))


@dataclass(frozen=True)
class Wheel:
    """One resolved wheel: name, version, file name, and the SHA-256 the index gave for it."""

    name: str
    version: str
    filename: str
    sha256: str

    def requirement(self) -> str:
        """A ``--require-hashes`` line."""
        return f"{self.name}=={self.version} --hash=sha256:{self.sha256}"


def parse_report(report: Mapping[str, Any]) -> list[Wheel]:
    """The wheels of a ``pip install --dry-run --report`` (report version 1), sorted by name."""
    out = []
    for item in report.get("install", []):
        meta = item["metadata"]
        info = item["download_info"]
        url = str(info["url"])
        sha = (info.get("archive_info") or {}).get("hashes", {}).get("sha256")
        if not sha:
            raise WheelError(f"{meta['name']}: the index gave no SHA-256 for {url}")
        filename = url.rsplit("/", 1)[-1].split("#", 1)[0]
        if not filename.endswith(".whl"):
            raise WheelError(f"{meta['name']}: {filename} is not a wheel")
        out.append(Wheel(str(meta["name"]), str(meta["version"]), filename, str(sha)))
    return sorted(out, key=lambda w: w.name.lower())


def _pip(args: Sequence[str], what: str, timeout: float = 900.0) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", "pip", "--disable-pip-version-check", *args]
    try:
        done = subprocess.run(cmd, capture_output=True, text=True, check=False, timeout=timeout)
    except subprocess.TimeoutExpired as exc:
        raise WheelError(f"{what} did not finish within {timeout:.0f} s") from exc
    if done.returncode != 0:
        tail = "\n".join(done.stderr.strip().splitlines()[-8:])
        raise WheelError(f"{what} failed ({done.returncode}):\n{tail}")
    return done


def resolve(reqs: Sequence[str], pins: Mapping[str, str], options: Sequence[str]) -> list[Wheel]:
    """Resolve ``reqs`` for the target with the host's pins as constraints (network: the package indexes)."""
    with tempfile.TemporaryDirectory(prefix="arm64-pip-") as tmp:
        constraints = Path(tmp) / "constraints.txt"
        constraints.write_text(constraints_text(pins))
        report = Path(tmp) / "report.json"
        args = ["install", "--dry-run", "--ignore-installed", "--quiet", "--report", str(report)]
        _pip([*args, "-c", str(constraints), *options, *reqs], "pip install --dry-run (resolving aarch64 wheels)")
        return parse_report(json.loads(report.read_text()))


def download(wheels: Sequence[Wheel], dest: Path, options: Sequence[str]) -> list[Path]:
    """The wheels into ``dest``, each checked by pip against its index hash (files already there and matching
    are not fetched again); returns their paths, each checked once more here."""
    dest.mkdir(parents=True, exist_ok=True)
    missing = [w for w in wheels if not _matches(dest / w.filename, w.sha256)]
    if missing:
        with tempfile.TemporaryDirectory(prefix="arm64-pip-") as tmp:
            req_file = Path(tmp) / "hashed.txt"
            req_file.write_text("".join(w.requirement() + "\n" for w in missing))
            args = ["download", "--no-deps", "--require-hashes", "--quiet", "--dest", str(dest), "-r", str(req_file)]
            _pip([*args, *options], f"pip download ({len(missing)} aarch64 wheels)")
    paths = []
    for w in wheels:
        path = dest / w.filename
        if not _matches(path, w.sha256):
            raise WheelError(f"{w.filename}: missing after pip download, or its SHA-256 is not the index's")
        paths.append(path)
    return paths


def _matches(path: Path, sha256: str) -> bool:
    return path.is_file() and sha256_of(path) == sha256


def install(paths: Sequence[Path], target: Path, options: Sequence[str]) -> None:
    """Unpack the wheels into ``target`` (no index, no dependencies: the set is complete)."""
    args = ["install", "--no-index", "--no-deps", "--no-compile", "--quiet", "--target", str(target)]
    _pip([*args, *options, *(str(p) for p in paths)], "pip install --target (aarch64 wheels)")
