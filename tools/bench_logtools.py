"""Benchmark: ``wmr-rt log`` on one flight log against the mcap package's plain iteration over the same file.

``python -m tools.bench_logtools LOG.mcap [--tree DIR] [--repeat N]`` measures, in one run: the time of
``mcap.reader.make_reader(f).iter_messages()`` consuming every message without decoding (the reference), then
for ``log info`` (and ``--no-verify``), ``log frames --limit 4``, ``log frames --filter 0x1:0x1f --limit 100000``
and ``log export --csv`` the wall time of the command as a child process, its ratio to the reference and the child's
peak RSS (``resource.getrusage(RUSAGE_CHILDREN).ru_maxrss``, each command in its own short-lived parent so the figures
do not mix); ``log --help`` gives the floor, the start of the ``wmr-rt`` command (the imports of every registered
subcommand). ``--tree DIR`` runs the commands of another checkout (``python -m wmr_rt.cli`` with DIR as the working
directory, so its ``wmr_rt`` is the one imported): the code before a change, copied aside. The best of
``--repeat`` runs is kept for each figure.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

#: Runs one command as a grandchild and prints its wall time and peak RSS [kB] as JSON.
_MEASURE = """
import json, resource, subprocess, sys, time
t0 = time.perf_counter()
proc = subprocess.run(sys.argv[2:], cwd=sys.argv[1], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
wall = time.perf_counter() - t0
rss = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
print(json.dumps({"wall": wall, "rss_kb": rss, "code": proc.returncode, "err": proc.stderr[-500:]}))
"""


def plain_iteration(path: Path) -> tuple[float, int]:
    """Seconds to consume every message of ``path`` with the mcap package, undecoded; the message count."""
    from mcap.reader import make_reader

    t0 = time.perf_counter()
    n = 0
    with path.open("rb") as fh:
        for _ in make_reader(fh).iter_messages():
            n += 1
    return time.perf_counter() - t0, n


def measure(tree: Path, argv: list[str]) -> dict[str, float]:
    """Wall time [s] and peak RSS [kB] of ``python -m wmr_rt.cli ARGV`` run in ``tree``."""
    cmd = [sys.executable, "-c", _MEASURE, str(tree), sys.executable, "-m", "wmr_rt.cli", *argv]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
    got: dict[str, float] = json.loads(out)
    return got


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log", type=Path)
    ap.add_argument("--tree", type=Path, default=ROOT, help="the checkout whose wmr_rt runs the commands")
    ap.add_argument("--repeat", type=int, default=1)
    args = ap.parse_args()
    log = str(args.log.resolve())
    with tempfile.TemporaryDirectory() as tmp:
        commands = {
            "log --help (the command's start: its imports)": ["log", "--help"],
            "log info": ["log", "info", log],
            "log info --no-verify": ["log", "info", "--no-verify", log],
            "log frames --limit 4": ["log", "frames", log, "--limit", "4"],
            "log frames --filter 0x1:0x1f --limit 100000": [
                "log",
                "frames",
                log,
                "--filter",
                "0x1:0x1f",
                "--limit",
                "100000",
            ],
            "log export --csv": ["log", "export", log, "--csv", str(Path(tmp) / "out.csv")],
        }
        ref, n = min(plain_iteration(args.log) for _ in range(args.repeat))
        size = args.log.stat().st_size / 1e6
        print(f"{args.log} ({size:.1f} MB, {n} messages); commands of {args.tree}")
        print(f"mcap plain iteration (every message, undecoded): {ref:.2f} s")
        print(f"{'command':<48} {'wall [s]':>9} {'ratio':>7} {'peak RSS [MB]':>14}")
        for name, argv in commands.items():
            runs = [measure(args.tree, argv) for _ in range(args.repeat)]
            best = min(runs, key=lambda r: r["wall"])
            rss = min(r["rss_kb"] for r in runs) / 1024
            note = "" if best["code"] in (0, 3) else f"  (exit {int(best['code'])}: {best['err']!s:.120})"
            print(f"{name:<48} {best['wall']:9.2f} {best['wall'] / ref:6.3f}x {rss:14.0f}{note}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
