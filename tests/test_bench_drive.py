"""tools.bench_drive's tick timers (the benchmark prints figures; here only what it times, never how fast)."""

from __future__ import annotations

import math
from typing import Any

import pytest

from tools import bench_drive


class _Rig:
    """A rig whose drives "answer" between ticks: it records the order of serve, tick and close."""

    h = 0.004

    def __init__(self, fail_at: int = -1) -> None:
        self.calls: list[tuple[str, float]] = []
        self.fail_at = fail_at
        self.loop = self

    def serve(self, t: float) -> None:
        self.calls.append(("serve", t))

    def tick(self, t: float) -> int:
        if len(self.calls) // 2 == self.fail_at:
            raise RuntimeError("tick failed")
        self.calls.append(("tick", t))
        return 0

    def close(self) -> None:
        self.calls.append(("close", 0.0))


def test_the_served_tick_timer_serves_before_each_tick_times_the_ticks_after_500_and_closes_the_rig() -> None:
    rig = _Rig()
    us = bench_drive._served_tick_us(rig, 30)
    assert math.isfinite(us) and us >= 0.0
    assert len(rig.calls) == 2 * 530 + 1 and rig.calls[-1] == ("close", 0.0)
    for i in range(530):
        t = (i + 1) * rig.h
        (what, at), (then, tick_at) = rig.calls[2 * i], rig.calls[2 * i + 1]
        assert (what, then) == ("serve", "tick") and at == tick_at == pytest.approx(t), (i, at, tick_at)
    failing = _Rig(fail_at=7)
    with pytest.raises(RuntimeError, match="tick failed"):
        bench_drive._served_tick_us(failing, 30)
    assert failing.calls[-1] == ("close", 0.0) and len(failing.calls) == 2 * 7 + 1 + 1  # 7 ticks, the 8th's serve


@pytest.mark.parametrize(
    ("timer", "kw"),
    [
        (bench_drive._ascii_tick, {}),
        (bench_drive._ascii_tick, {"log": True}),
        (bench_drive._cia402_tick, {}),
        (bench_drive._cia402_tick, {"dual": False}),
    ],
)
def test_the_ascii_and_cia402_timers_run_their_rigs_ticks(timer: Any, kw: dict[str, Any]) -> None:
    us = timer(20, **kw)
    assert math.isfinite(us) and us > 0.0


def test_canopens_pdo_cost_runs_on_both_pdos_as_mapped_beside_the_familys_codec() -> None:
    res = bench_drive.canopen_per_frame(frames=20)
    keys = {f"{who}_{pdo}_us" for who in ("canopen", "own") for pdo in ("rpdo", "tpdo")}
    assert set(res) == keys and all(math.isfinite(v) and v >= 0.0 for v in res.values()), res
