"""Benchmark: ``wmr-rt identify`` on one flight log against the mcap package's plain iteration over the same file.

``python -m tools.bench_identify LOG.mcap [--repeat N]``: wall time and peak RSS of ``wmr-rt identify LOG`` as a
child process, and of a child consuming every message with ``mcap.reader.make_reader(f).iter_messages()`` (no
decoding: the reference); their ratios. Then the same for the file's first half (cut: an unfinished log), so that
memory flat in the file's size shows as the same RSS for both (the mcap reader refuses the cut file: n/a).
Best of ``--repeat``. Pattern: tools/bench_logtools.py.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

from tools.bench_logtools import _MEASURE, ROOT

_PLAIN = (
    "import sys\nfrom mcap.reader import make_reader\nn = 0\nwith open(sys.argv[1], 'rb') as fh:\n"
    "    for _ in make_reader(fh).iter_messages():\n        n += 1\n"
)


def _run(argv: list[str]) -> dict[str, float]:
    out = subprocess.run([sys.executable, "-c", _MEASURE, str(ROOT), *argv], capture_output=True, text=True, check=True)
    got: dict[str, float] = json.loads(out.stdout)
    return got


def figures(log: Path, repeat: int) -> dict[str, float]:
    """Best wall [s] and RSS [kB] of identify and of the plain iteration."""
    best: dict[str, float] = {}
    for _ in range(repeat):
        ident = _run([sys.executable, "-m", "wmr_rt.cli", "identify", str(log), "--json"])
        plain = _run([sys.executable, "-c", _PLAIN, str(log)])
        if plain.get("code"):  # the mcap reader refuses a cut file: no reference for it
            plain = {"wall": float("nan"), "rss_kb": float("nan")}
        for k, d in (("identify", ident), ("plain", plain)):
            for m in ("wall", "rss_kb"):
                old = best.get(f"{k}_{m}", float("inf"))
                best[f"{k}_{m}"] = d[m] if d[m] != d[m] else min(old, d[m])
    return best


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log", type=Path)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    log = args.log.resolve()
    with tempfile.TemporaryDirectory() as tmp:
        half = Path(tmp) / "half.mcap"
        data = log.read_bytes()
        half.write_bytes(data[: len(data) // 2])
        del data
        rows = [("whole", log), ("first half (cut)", half)]
        print(f"{'file':<18}{'MB':>7}{'identify s':>12}{'plain s':>9}{'ratio':>7}{'identify MB':>13}{'plain MB':>10}")
        for name, p in rows:
            f = figures(p, args.repeat)
            print(
                f"{name:<18}{p.stat().st_size / 1e6:>7.1f}{f['identify_wall']:>12.2f}{f['plain_wall']:>9.2f}"
                f"{f['identify_wall'] / f['plain_wall']:>7.2f}{f['identify_rss_kb'] / 1024:>13.1f}"
                f"{f['plain_rss_kb'] / 1024:>10.1f}"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
