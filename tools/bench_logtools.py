"""Benchmark: ``wmr-rt log`` on flight logs against the mcap package's plain iteration over the same file.

``python -m tools.bench_logtools LOG.mcap [LOG2.mcap ...] [--tree DIR] [--repeat N]`` measures, per log: the time of
``mcap.reader.make_reader(f).iter_messages()`` consuming every message without decoding (the reference), then
for ``log info`` (and ``--no-verify``), ``log info --full``, ``log frames --limit 4``, ``log frames --filter
0x1:0x1f --limit 100000``, ``log export --csv`` and ``log plot`` the wall time of the command as a child process,
its ratio to the reference and the child's peak RSS (``resource.getrusage(RUSAGE_CHILDREN).ru_maxrss``, each
command in its own short-lived parent so the figures do not mix); ``log --help`` gives the floor, the start of the
``wmr-rt`` command (the imports of every registered subcommand). ``--tree DIR`` runs the commands of another
checkout (``python -m wmr_rt.cli`` with DIR as the working directory, so its ``wmr_rt`` is the one imported): the
code before a change, copied aside. The best of ``--repeat`` runs is kept for each figure. Given two or more logs
(say a 20 s and a 160 s demo), it ends with each command's peak RSS per log side by side: memory flat in the
file's size.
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


def bench_one(path: Path, tree: Path, repeat: int) -> dict[str, float]:
    """Print every command's figures on ``path``; return their peak RSS [MB] by command."""
    log = str(path.resolve())
    out: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as tmp:
        commands = {
            "log --help (the command's start: its imports)": ["log", "--help"],
            "log info": ["log", "info", log],
            "log info --no-verify": ["log", "info", "--no-verify", log],
            "log info --full": ["log", "info", "--full", log],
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
            "log plot": ["log", "plot", log, "--out", str(Path(tmp) / "figs")],
        }
        ref, n = min(plain_iteration(path) for _ in range(repeat))
        size = path.stat().st_size / 1e6
        print(f"{path} ({size:.1f} MB, {n} messages); commands of {tree}")
        print(f"mcap plain iteration (every message, undecoded): {ref:.2f} s")
        print(f"{'command':<48} {'wall [s]':>9} {'ratio':>7} {'peak RSS [MB]':>14}")
        for name, argv in commands.items():
            runs = [measure(tree, argv) for _ in range(repeat)]
            best = min(runs, key=lambda r: r["wall"])
            rss = min(r["rss_kb"] for r in runs) / 1024
            out[name] = rss
            note = "" if best["code"] in (0, 3) else f"  (exit {int(best['code'])}: {best['err']!s:.120})"
            print(f"{name:<48} {best['wall']:9.2f} {best['wall'] / ref:6.3f}x {rss:14.0f}{note}")
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("logs", type=Path, nargs="+")
    ap.add_argument("--tree", type=Path, default=ROOT, help="the checkout whose wmr_rt runs the commands")
    ap.add_argument("--repeat", type=int, default=1)
    args = ap.parse_args()
    table: dict[str, dict[str, float]] = {}
    for path in args.logs:
        for name, rss in bench_one(path, args.tree, args.repeat).items():
            table.setdefault(name, {})[str(path)] = rss
    if len(args.logs) > 1:
        sizes = [f"{p.name} ({p.stat().st_size / 1e6:.0f} MB)" for p in args.logs]
        print("\npeak RSS [MB] per log:")
        print(f"{'command':<48} " + " ".join(f"{s:>22}" for s in sizes))
        for name, per in table.items():
            print(f"{name:<48} " + " ".join(f"{per[str(p)]:22.0f}" for p in args.logs))
    return 0


if __name__ == "__main__":
    sys.exit(main())
