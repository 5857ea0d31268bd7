"""Downloads for the aarch64 route: the signed Release file, Packages indices and .deb files, each checked.

``InRelease`` is verified with ``gpgv`` against the system's Debian archive keyring and only its signed text is read;
every other file is checked against the SHA256 and size that the signed text (or a Packages index it vouches for)
names, and is renamed into place only after the check, so a cache never holds a partial or unverified file.
"""

from __future__ import annotations

import hashlib
import lzma
import os
import shutil
import subprocess
import tempfile
import time
import urllib.error
import urllib.request
from pathlib import Path

from ci.arm64.debian import FileEntry, Package, parse_release

KEYRING = Path("/usr/share/keyrings/debian-archive-keyring.gpg")
ATTEMPTS = 3
TIMEOUT = 120.0


class FetchError(RuntimeError):
    """A download that failed, or a file whose checksum or signature did not hold."""


def sha256_of(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _get(url: str, dest: Path) -> None:
    """``url`` into ``dest`` (a temporary name), with two more tries after a network error."""
    for attempt in range(1, ATTEMPTS + 1):
        try:
            with urllib.request.urlopen(url, timeout=TIMEOUT) as resp, dest.open("wb") as out:
                shutil.copyfileobj(resp, out, 1 << 20)
            return
        except (urllib.error.URLError, OSError) as exc:
            if attempt == ATTEMPTS:
                raise FetchError(f"GET {url} failed {ATTEMPTS} times: {exc}") from exc
            time.sleep(2 * attempt)


def download(url: str, dest: Path, sha256: str, size: int | None = None) -> Path:
    """``url`` to ``dest`` unless ``dest`` already holds a file with this SHA256; the checksum (and size) is checked
    before the file is renamed into place. Returns ``dest``."""
    if dest.is_file() and (size is None or dest.stat().st_size == size) and sha256_of(dest) == sha256:
        return dest
    dest.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=dest.name + ".", suffix=".part", dir=dest.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        _get(url, tmp)
        got_size = tmp.stat().st_size
        if size is not None and got_size != size:
            raise FetchError(f"{url}: {got_size} bytes, the index says {size}")
        got = sha256_of(tmp)
        if got != sha256:
            raise FetchError(f"{url}: SHA256 {got}, the index says {sha256}")
        tmp.replace(dest)
    finally:
        tmp.unlink(missing_ok=True)
    return dest


def verified_release(mirror: str, suite: str, dest: Path, keyring: Path = KEYRING) -> dict[str, FileEntry]:
    """Download ``dists/SUITE/InRelease``, verify its signature with gpgv and return the SHA256 entries of its
    signed text (the verified text is kept as ``dest``)."""
    if shutil.which("gpgv") is None:
        raise FetchError("gpgv is not installed: the Debian Release file cannot be verified")
    if not keyring.is_file():
        raise FetchError(f"no Debian archive keyring at {keyring}: the Release file cannot be verified")
    dest.parent.mkdir(parents=True, exist_ok=True)
    signed = dest.with_name(dest.name + ".signed")
    _get(f"{mirror}/dists/{suite}/InRelease", signed)
    plain = dest.with_name(dest.name + ".part")
    done = subprocess.run(
        ["gpgv", "--keyring", str(keyring), "--output", str(plain), str(signed)],
        capture_output=True,
        text=True,
        check=False,
        timeout=60,
    )
    signed.unlink(missing_ok=True)
    if done.returncode != 0:
        plain.unlink(missing_ok=True)
        raise FetchError(f"{suite} InRelease: bad signature: {done.stderr.strip()}")
    plain.replace(dest)
    return parse_release(dest.read_text())


def packages_index(mirror: str, suite: str, arch: str, release: dict[str, FileEntry], cache: Path) -> str:
    """The text of ``main/binary-ARCH/Packages`` (fetched as .xz, checked against the Release file)."""
    key = f"main/binary-{arch}/Packages.xz"
    entry = release.get(key)
    if entry is None:
        raise FetchError(f"the {suite} Release file names no {key}")
    path = download(f"{mirror}/dists/{suite}/{key}", cache / f"{suite}_{arch}_Packages.xz", entry.sha256, entry.size)
    return lzma.decompress(path.read_bytes()).decode("utf-8")


def fetch_deb(mirror: str, pkg: Package, debs: Path) -> Path:
    """The package's .deb in ``debs`` (downloaded unless a copy with the index's SHA256 is there)."""
    if not pkg.filename or not pkg.sha256:
        raise FetchError(f"{pkg}: the index gives no Filename/SHA256")
    return download(f"{mirror}/{pkg.filename}", debs / pkg.deb_name, pkg.sha256, pkg.size)
