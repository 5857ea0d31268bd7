"""Benchmark: campaign throughput on each executor, and a 1,000-run campaign's wall time and memory per worker.

    python -m tools.bench_campaign [--runs 24] [--robot-time 5] [--workers 2] [--big 1000] [--big-on pool]

(1) One small campaign (random payloads and start offsets x paper-single, paper-multi; ``--runs`` runs of
``--robot-time`` s each, lockstep) serially in this process, on a process pool of ``--workers`` and on a Dask
``LocalCluster`` of as many single-thread worker processes: runs/s of wall time (the pool's start-up included;
the cluster's is not: a campaign meets a cluster already up) and CPU seconds per run; every executor's CSV must
equal the serial one, bit for bit. The same campaign serially with the offline runner gives the speed-up that the
default runner costs. (2) ``--big`` runs of the same kind on ``--big-on`` (pool or dask): the wall time and the
peak RSS of each worker process (``ru_maxrss``). Figures only: this machine is shared, nothing here asserts a time.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

from hil.campaign import report
from hil.campaign.engine import DaskExecutor, Executor, PoolExecutor, SerialExecutor
from hil.campaign.spec import RunSpec, plan, spec_from_dict
from hil.cli.campaign import run_campaign


def campaign(runs: int, robot_time: float, runner: str = "lockstep") -> list[RunSpec]:
    """``runs`` runs (half per controller) of random payloads (0-50 % of the chassis) and start offsets."""
    data: dict[str, Any] = {
        "name": "bench",
        "seed": 1,
        "duration": robot_time,
        "runner": runner,
        "controllers": ["paper-single", "paper-multi"],
        "scenarios": [
            {
                "name": "random-payloads",
                "seeds": max(1, runs // 2),
                "random": {"payload": [0.0, 0.5], "start_x": [-0.5, 0.5], "start_y": [-0.5, 0.5]},
            }
        ],
    }
    return plan(spec_from_dict(data, str(Path.cwd() / "bench.toml")))


def measure(name: str, runs: list[RunSpec], ex: Executor) -> tuple[str, float]:
    """Run the campaign on ``ex``; print and return its CSV text and runs/s."""
    t0 = time.perf_counter()
    rows = run_campaign(runs, ex)
    wall = time.perf_counter() - t0
    bad = [r for r in rows if r["result"] != "completed"]
    rate = len(runs) / wall
    rss = sorted(ex.worker_rss.values())
    print(
        f"  {name:34} {len(runs):5d} runs  {wall:8.2f} s  {rate:7.2f} runs/s  "
        f"{ex.cpu_seconds / len(runs):6.3f} CPU s/run  RSS peak/worker {', '.join(f'{x / 2**20:.0f}' for x in rss)} MiB"
        + (f"  ({len(bad)} not completed)" if bad else ""),
        flush=True,
    )
    return report.csv_text(rows), rate


def dask_cluster(workers: int) -> tuple[Any, Any]:
    """A ``LocalCluster`` of ``workers`` single-thread worker processes and a client of it, all workers up."""
    from distributed import Client, LocalCluster

    cluster: Any = LocalCluster(  # type: ignore[no-untyped-call]
        n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None, silence_logs=40
    )
    client: Any = Client(cluster)  # type: ignore[no-untyped-call]
    client.wait_for_workers(workers)
    return cluster, client


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=24, help="runs of the throughput campaign")
    ap.add_argument("--robot-time", type=float, default=5.0, help="robot time of each run [s]")
    ap.add_argument("--workers", type=int, default=2, help="processes of the pool and of the cluster")
    ap.add_argument("--big", type=int, default=1000, help="runs of the large campaign (0: skip it)")
    ap.add_argument("--big-on", choices=("pool", "dask"), default="pool")
    args = ap.parse_args()
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f} at the start, "
        f"Python {platform.python_version()}"
    )
    print(f"(1) throughput: {args.runs} lockstep runs of {args.robot_time:g} s robot time (random payloads x 2)")
    runs = campaign(args.runs, args.robot_time)
    serial, r_serial = measure("serial (this process)", runs, SerialExecutor())
    pooled, r_pool = measure(f"process pool, {args.workers} workers", runs, PoolExecutor(args.workers))
    cluster, client = dask_cluster(args.workers)
    try:
        dasked, r_dask = measure(f"Dask LocalCluster, {args.workers} workers", runs, DaskExecutor(client=client))
    finally:
        client.close()
        cluster.close()
    same = serial == pooled == dasked
    print(f"  the same CSV from all three: {'yes' if same else 'NO'}")
    _, r_off = measure("offline runner, serial", campaign(args.runs, args.robot_time, "offline"), SerialExecutor())
    print(
        f"  speed-ups over serial lockstep: pool x{r_pool / r_serial:.2f}, Dask x{r_dask / r_serial:.2f}; "
        f"offline runner x{r_off / r_serial:.2f}"
    )
    if args.big > 0:
        print(
            f"(2) {args.big} lockstep runs of {args.robot_time:g} s robot time on {args.big_on} "
            f"({args.workers} workers)"
        )
        big = campaign(args.big, args.robot_time)
        if args.big_on == "pool":
            measure(f"process pool, {args.workers} workers", big, PoolExecutor(args.workers))
        else:
            cluster, client = dask_cluster(args.workers)
            try:
                measure(f"Dask LocalCluster, {args.workers} workers", big, DaskExecutor(client=client))
            finally:
                client.close()
                cluster.close()
        print(f"  load average at the end {os.getloadavg()[0]:.1f}")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
