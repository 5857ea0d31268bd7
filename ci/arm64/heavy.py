"""Measure which tests of the aarch64 selection are heavy, and write :data:`ci.arm64.selection.HEAVY_FILE`.

    python -m ci.arm64.heavy [--threshold S] [--from MEASURED.json] [--keep MEASURED.json] [-- extra pytest arguments]

Runs the aarch64 selection on the host (``-p ci.arm64.selection -m "not socketcan"``, the heavy list itself not
applied) with :data:`~ci.arm64.selection.MEASURE_ENV` set, so each test's set-up, call and teardown seconds and the
module fixtures its set-up built are recorded; then lists every test and module fixture that took the host
``--threshold`` seconds or more (:func:`~ci.arm64.selection.heavy_from_measure`) and prints what the list holds. A
quiet host gives the fairest list: a loaded one lists more. ``make arm64-heavy`` runs it.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path

from ci.arm64.selection import HEAVY_FILE, HEAVY_SECONDS, MEASURE_ENV, heavy_from_measure


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m ci.arm64.heavy", description=__doc__.splitlines()[0])
    parser.add_argument(
        "--threshold", type=float, default=HEAVY_SECONDS, help="seconds on the host (default %(default)s)"
    )
    parser.add_argument("--from", dest="source", type=Path, help="a measured run's JSON instead of running pytest")
    parser.add_argument("--out", type=Path, default=HEAVY_FILE, help="where to write the list (default %(default)s)")
    parser.add_argument("--keep", type=Path, help="also write the measured run's JSON here (for a later --from)")
    parser.add_argument("pytest_args", nargs="*", help="after --: more pytest arguments")
    args = parser.parse_args(argv)
    if args.source is None:
        with tempfile.TemporaryDirectory() as tmp:
            measured_path = Path(tmp) / "measured.json"
            env = {**os.environ, MEASURE_ENV: str(measured_path)}
            command = [sys.executable, "-m", "pytest", "-q", "-p", "ci.arm64.selection", "-p", "no:cacheprovider"]
            command += ["-m", "not socketcan", *args.pytest_args]
            status = subprocess.call(command, env=env)
            if status not in (0, 1) or not measured_path.exists():
                print(f"ci.arm64.heavy: pytest exited {status} without a measurement; {args.out} left as it was")
                return 2
            measured = json.loads(measured_path.read_text())
            if args.keep is not None:
                args.keep.write_text(measured_path.read_text())
    else:
        measured = json.loads(args.source.read_text())
    listed = heavy_from_measure(measured, args.threshold)
    args.out.write_text(json.dumps(listed, indent=1) + "\n")
    total = sum(
        sum(float(v) for k, v in m.items() if k in ("setup", "call", "teardown")) for m in measured["tests"].values()
    )
    heavy_s = sum(listed["tests"].values()) + sum(sum(d.values()) for d in listed["fixtures"].values())
    n_fix = sum(len(d) for d in listed["fixtures"].values())
    print(
        f"ci.arm64.heavy: {len(listed['tests'])} tests and {n_fix} module fixtures of {len(measured['tests'])} took"
        f" >= {args.threshold:g} s: {heavy_s:.0f} s of the selection's {total:.0f} s on this host -> {args.out}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
