"""Benchmark: the adaptive law's step alone (``ModelBank.step``) and the step record's stores, this tree's code
beside another revision's in ONE run.

    python -m tools.bench_step [--rev main] [--steps 2000] [--repeats 21]

The inputs of ``ModelBank.step`` (v_d, omega_d, their derivatives, the measured v, omega and the torque applied)
are recorded once from a closed-loop run of ``paper-single`` (N = 1) and ``paper-multi`` (N = 10) against the plant,
then replayed into a fresh bank of each code: ``wmr_rt/law/adaptive.py`` of this tree, and the same file at
``--rev`` (``git show REV:wmr_rt/law/adaptive.py``, imported as a temporary module). Each repeat times the whole
replay once for each code, alternating between them every :data:`CHUNK` steps (so load on the machine falls on both
alike); the figure is the median of the repeats in microseconds of the thread's CPU time per step
(``time.thread_time``: the time other processes hold the core is not counted), and the ratio this tree / ``--rev``.
The replay also checks that both codes give the same torques bit for bit. Then this tree's bank with the friction
terms (``[controller.dynamic] friction = true``, D83) beside the same bank without, at N = 1 (``geared-adaptive``) and
N = 10 (``geared-multi``), their projection boxes on, and the paper's (``paper-single``, ``paper-multi``: no
projection), on the same recorded inputs; and the whole control step (``Controller.step``: odometry, (17), the bank,
the torque map) with and without the terms, replaying the same recorded wheel feedback.

The step record's stores are timed the same way for N = 10: the flight log's telemetry row (as ``record_step``
stores it) and the simulator's row (``ControllerFields.write``), each code's ``wmr_rt/flightlog/step_record.py``
over a controller carrying that code's bank; the two codes' telemetry rows are compared bit for bit.
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import subprocess
import sys
import tempfile
import time
from array import array
from pathlib import Path
from types import ModuleType
from typing import Any

ROOT = Path(__file__).parent.parent
#: Steps per alternation between the two codes.
CHUNK = 200
#: The friction rows: the geared robot's scenarios (projection box on, as every shipped robot configuration) and the
#: paper's (projection off), N = 1 and N = 10.
FRICTION_ROWS = (
    ("N=1", "geared-adaptive"),
    ("N=10", "geared-multi"),
    ("N=1", "paper-single"),
    ("N=10", "paper-multi"),
)


def load_at(rev: str, path: str, name: str) -> ModuleType | None:
    """The module ``path`` as it is at git revision ``rev``, imported under ``name`` (None: not at that rev)."""
    proc = subprocess.run(["git", "show", f"{rev}:{path}"], cwd=ROOT, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        return None
    tmp = Path(tempfile.mkdtemp(prefix="bench_step_")) / f"{name}.py"
    tmp.write_text(proc.stdout)
    spec = importlib.util.spec_from_file_location(name, tmp)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


def record_inputs(scenario: str, steps: int) -> tuple[Any, list[tuple[float, ...]]]:
    """The scenario's controller config and ``steps`` inputs of ``ModelBank.step`` from a closed-loop run (after 1 s
    of warm-up): (v_d, w_d, v_d_dot, w_d_dot, v, w, tau_v_applied, tau_w_applied)."""
    from hil.plant import DiffDrivePlant
    from hil.scenario import load_scenario
    from wmr_rt.config.trajectory import make_trajectory
    from wmr_rt.law.controller import Controller

    sc = load_scenario(scenario)
    r, init, h = sc.robot, sc.initial, sc.controller.period
    plant = DiffDrivePlant(sc.theta_true, r.r, r.b, r.a)
    plant.reset(init.x, init.y, init.heading)
    ctrl = Controller(r, sc.controller, make_trajectory(sc.trajectory))
    ctrl.activate(init.x, init.y, init.heading, 0.0, 0.0)
    bank = ctrl.bank
    feed: list[tuple[float, ...]] = []
    for k in range(steps):
        applied = (bank.tau_v_applied, bank.tau_w_applied)
        ctrl.step(k * h, plant.theta_right, plant.theta_left, plant.w_right, plant.w_left)
        kin = ctrl.kinematic
        feed.append((kin.v_d, kin.w_d, kin.v_d_dot, kin.w_d_dot, ctrl.v, ctrl.w, *applied))
        plant.step(ctrl.tau_right, ctrl.tau_left, h)
    return sc.controller, feed


def replay(bank: Any, feed: list[tuple[float, ...]], out: list[float] | None = None, reset: bool = True) -> float:
    """Seconds to replay ``feed`` into ``bank`` (from its reset unless ``reset`` is false); the torques into ``out``
    if given."""
    if reset:
        bank.reset()
    step = bank.step
    t0 = time.thread_time()
    for v_d, w_d, v_d_dot, w_d_dot, v, w, tva, twa in feed:
        bank.tau_v_applied = tva
        bank.tau_w_applied = twa
        step(v_d, w_d, v_d_dot, w_d_dot, v, w)
        if out is not None:
            out.append(bank.tau_v)
            out.append(bank.tau_w)
    return time.thread_time() - t0


def bench_bank(old_mod: ModuleType, scenario: str, steps: int, repeats: int) -> dict[str, Any]:
    from wmr_rt.law import adaptive

    cfg, feed = record_inputs(scenario, steps + 1000)
    feed = feed[1000:]
    new, old = adaptive.ModelBank(cfg), old_mod.ModelBank(cfg)
    out_new: list[float] = []
    out_old: list[float] = []
    replay(new, feed, out_new)
    replay(old, feed, out_old)
    t_new, t_old = [], []
    for _ in range(repeats):
        # Alternate in chunks of CHUNK steps (a few ms, about a scheduler's time slice): a burst of load from the
        # rest of the machine then falls on both codes alike. Each bank carries its state from chunk to chunk.
        old.reset()
        new.reset()
        s_old = s_new = 0.0
        for lo in range(0, len(feed), CHUNK):
            part = feed[lo : lo + CHUNK]
            s_old += replay(old, part, reset=False)
            s_new += replay(new, part, reset=False)
        t_old.append(s_old)
        t_new.append(s_new)
    us_old = statistics.median(t_old) / len(feed) * 1e6
    us_new = statistics.median(t_new) / len(feed) * 1e6
    return {"old": us_old, "new": us_new, "ratio": us_new / us_old, "identical": out_new == out_old}


def bench_friction(scenario: str, steps: int, repeats: int) -> dict[str, Any]:
    """us per step of this tree's bank with the friction terms (D83, theta of 7) beside the same tree's bank without,
    at the same N, on the same inputs (recorded friction-off), alternating in chunks as :func:`bench_bank` does."""
    from hil.scenario import load_scenario
    from tools.friction_hil import with_friction
    from wmr_rt.law import adaptive

    cfg, feed = record_inputs(scenario, steps + 1000)
    feed = feed[1000:]
    robot = load_scenario(scenario).robot
    off = adaptive.ModelBank(cfg)
    on = adaptive.make_bank(with_friction(scenario).controller, robot.r, robot.b)
    assert isinstance(on, adaptive.FrictionModelBank)
    t_off, t_on = [], []
    for _ in range(repeats):
        off.reset()
        on.reset()
        s_off = s_on = 0.0
        for lo in range(0, len(feed), CHUNK):
            part = feed[lo : lo + CHUNK]
            s_off += replay(off, part, reset=False)
            s_on += replay(on, part, reset=False)
        t_off.append(s_off)
        t_on.append(s_on)
    us_off = statistics.median(t_off) / len(feed) * 1e6
    us_on = statistics.median(t_on) / len(feed) * 1e6
    return {"off": us_off, "on": us_on, "ratio": us_on / us_off}


def bench_friction_control_step(scenario: str, steps: int, repeats: int) -> dict[str, Any]:
    """us per ``Controller.step`` (the whole control step: odometry, the kinematic law (17), the bank, the torque map)
    with and without the friction terms, replaying the same wheel feedback recorded from a closed-loop run of
    ``scenario`` friction-off, alternating in chunks."""
    from hil.plant import DiffDrivePlant
    from hil.scenario import load_scenario
    from tools.friction_hil import with_friction
    from wmr_rt.config.trajectory import make_trajectory
    from wmr_rt.law.controller import Controller

    sc = load_scenario(scenario)
    r, init, h = sc.robot, sc.initial, sc.controller.period
    plant = DiffDrivePlant(sc.theta_true, r.r, r.b, r.a)
    plant.reset(init.x, init.y, init.heading)
    rec = Controller(r, sc.controller, make_trajectory(sc.trajectory))
    rec.activate(init.x, init.y, init.heading, 0.0, 0.0)
    feed = []
    for k in range(1000 + steps):
        row = (k * h, plant.theta_right, plant.theta_left, plant.w_right, plant.w_left)
        feed.append(row)
        rec.step(*row)
        plant.step(rec.tau_right, rec.tau_left, h)
    feed = feed[1000:]
    fric = with_friction(scenario)
    ctrls = [Controller(r, c.controller, make_trajectory(c.trajectory)) for c in (sc, fric)]

    def run(ctrl: Any, part: list[tuple[float, float, float, float, float]]) -> float:
        step = ctrl.step
        t0 = time.thread_time()
        for t, a1, a2, w1, w2 in part:
            step(t, a1, a2, w1, w2)
        return time.thread_time() - t0

    t_off, t_on = [], []
    for _ in range(repeats):
        for c in ctrls:
            c.activate(init.x, init.y, init.heading, feed[0][1], feed[0][2])
        s_off = s_on = 0.0
        for lo in range(0, len(feed), CHUNK):
            part = feed[lo : lo + CHUNK]
            s_off += run(ctrls[0], part)
            s_on += run(ctrls[1], part)
        t_off.append(s_off)
        t_on.append(s_on)
    us_off = statistics.median(t_off) / len(feed) * 1e6
    us_on = statistics.median(t_on) / len(feed) * 1e6
    return {"off": us_off, "on": us_on, "ratio": us_on / us_off}


def bench_record(old_adaptive: ModuleType, old_record: ModuleType, steps: int, repeats: int) -> dict[str, Any]:
    """us per telemetry row (packer) and per simulator row (write), N = 10, each code over its own bank."""
    from hil.scenario import load_scenario
    from wmr_rt.config.trajectory import make_trajectory
    from wmr_rt.flightlog.producer import step_record
    from wmr_rt.law.controller import Controller

    sc = load_scenario("paper-multi")
    n = len(sc.controller.bank.models)
    loop_args = ("step_duration", "wake_lateness", "feedback_age_right", "feedback_age_left", "stamp")

    def ctrl_with(bank: Any) -> Any:
        ctrl = Controller(sc.robot, sc.controller, make_trajectory(sc.trajectory))
        if bank is not None:
            ctrl.bank = bank
        init = sc.initial
        ctrl.activate(init.x, init.y, init.heading, 0.0, 0.0)
        for k in range(200):
            ctrl.step(k * sc.controller.period, 0.01 * k, 0.012 * k, 1.0, 1.2)
        return ctrl

    c_new = ctrl_with(None)
    c_old = ctrl_with(old_adaptive.ModelBank(sc.controller))
    old_tail = [f"bank.J[{j}]" for j in range(n)] + [f"bank.th{k}[{j}]" for j in range(n) for k in (1, 2, 3)]
    if hasattr(old_record.ControllerFields, "packer"):  # a revision whose row was compiled from strings (exec)
        pack_old = old_record.ControllerFields.packer(old_record.TELEMETRY, loop_args, old_tail)
    else:  # a revision that stores the row as this tree does: its own step record's code
        pack_old = _row_packer(old_record, n)
    pack_new = _row_packer(step_record, n)
    width = len(step_record.TELEMETRY) + 4 * n
    buf_old, buf_new = array("d", bytes(8 * width)), array("d", bytes(8 * width))
    write_old = old_record.ControllerFields(old_record.COLUMNS).write
    write_new = step_record.ControllerFields(step_record.COLUMNS).write
    row_old, row_new = (array("d", bytes(8 * len(step_record.COLUMNS))) for _ in range(2))

    def time_pack(pack: Any, buf: Any, ctrl: Any) -> float:
        t0 = time.thread_time()
        for _ in range(steps):
            pack(buf, 1.0, ctrl, 0, 2e-5, 1e-5, 100.0, 100.0, 1.0)
        return time.thread_time() - t0

    def time_write(write: Any, row: Any, ctrl: Any) -> float:
        t0 = time.thread_time()
        for _ in range(steps):
            write(row, 1.0, ctrl, 0)
        return time.thread_time() - t0

    time_pack(pack_old, buf_old, c_old)
    time_pack(pack_new, buf_new, c_new)
    same = list(buf_old) == list(buf_new)
    res: dict[str, Any] = {"telemetry_identical": same}
    for label, fn, a_old, a_new in (
        ("packer", time_pack, (pack_old, buf_old, c_old), (pack_new, buf_new, c_new)),
        ("write", time_write, (write_old, row_old, c_old), (write_new, row_new, c_new)),
    ):
        t_old, t_new = [], []
        for _ in range(repeats):
            t_old.append(fn(*a_old))
            t_new.append(fn(*a_new))
        us_old = statistics.median(t_old) / steps * 1e6
        us_new = statistics.median(t_new) / steps * 1e6
        res[label] = {"old": us_old, "new": us_new, "ratio": us_new / us_old}
    return res


def _row_packer(record: ModuleType, n: int) -> Any:
    """A telemetry row as ``TelemetrySource.record_step`` stores it, by the step record module ``record`` (this
    tree's or another revision's): the controller's fields and the per-model arrays (``ControllerFields``), then
    the loop's five."""
    store = record.ControllerFields(record.TELEMETRY, n_models=n).write
    i_dur, i_late, i_age_r, i_age_l, i_stamp = (
        record.TELEMETRY.index(f)
        for f in ("step_duration", "wake_lateness", "feedback_age_right", "feedback_age_left", "stamp")
    )

    def pack(
        buf: Any, t: float, ctrl: Any, status: int, dur: float, late: float, ar: float, al: float, st: float
    ) -> None:
        store(buf, t, ctrl, status)
        buf[i_dur] = dur
        buf[i_late] = late
        buf[i_age_r] = ar
        buf[i_age_l] = al
        buf[i_stamp] = st

    return pack


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rev", default="main", help="the git revision to compare with (default main)")
    p.add_argument("--steps", type=int, default=2000, help="steps per timed replay (default 2000)")
    p.add_argument("--repeats", type=int, default=21, help="timed replays of each code (default 21)")
    a = p.parse_args(argv)
    old_adaptive = load_at(a.rev, "wmr_rt/law/adaptive.py", "_bench_old_adaptive")
    if old_adaptive is None:
        raise SystemExit(f"wmr_rt/law/adaptive.py is not at revision {a.rev!r}")
    print(f"ModelBank.step, us per step (median of {a.repeats} replays of {a.steps} steps; ratio this tree / {a.rev})")
    for label, scenario in (("N=1", "paper-single"), ("N=10", "paper-multi")):
        r = bench_bank(old_adaptive, scenario, a.steps, a.repeats)
        print(
            f"  {label:5s} {a.rev}: {r['old']:.3f}  this tree: {r['new']:.3f}  ratio {r['ratio']:.3f}"
            f"  torques bit-identical: {r['identical']}"
        )
    print("ModelBank.step with the friction terms (D83, theta of 7) / without, this tree, us per step")
    for label, scenario in FRICTION_ROWS:
        r = bench_friction(scenario, a.steps, a.repeats)
        print(f"  {label:5s} friction off: {r['off']:.3f}  on: {r['on']:.3f}  ratio {r['ratio']:.3f}  ({scenario})")
    print("Controller.step (the whole control step) with the friction terms / without, this tree, us per step")
    for label, scenario in FRICTION_ROWS:
        r = bench_friction_control_step(scenario, a.steps, a.repeats)
        print(f"  {label:5s} friction off: {r['off']:.3f}  on: {r['on']:.3f}  ratio {r['ratio']:.3f}  ({scenario})")
    old_record = None
    for path in ("wmr_rt/flightlog/step_record.py", "wmr_rt/flightlog/producer/step_record.py"):
        old_record = old_record or load_at(a.rev, path, "_bench_old_step_record")
    if old_record is None:
        print(f"  (no step_record.py at {a.rev}: the step record is not compared)")
        return
    r = bench_record(old_adaptive, old_record, a.steps * 5, a.repeats)
    print(f"step record, N=10, us per row (telemetry rows bit-identical: {r['telemetry_identical']})")
    for label in ("packer", "write"):
        x = r[label]
        print(f"  {label:6s} {a.rev}: {x['old']:.3f}  this tree: {x['new']:.3f}  ratio {x['ratio']:.3f}")


if __name__ == "__main__":
    main()
