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
The replay also checks that both codes give the same torques bit for bit.

Then the friction table: this tree's law with the friction terms (``[controller.dynamic] friction = true``, D83)
beside the same law without, at N = 1 (``geared-adaptive``, ``paper-single``) and N = 10 (``geared-multi``,
``paper-multi``), with the geared scenarios' projection boxes and without a box (the paper's), in one run: the bank
step (``ModelBank.step``, on the inputs recorded from a closed-loop run friction-off) and the whole control step
(``Controller.step``: odometry, (17), the bank, the torque map, replaying the same run's wheel feedback), each the
median of the repeats, friction off -> on and the ratio, and whether the friction bank's step equals its
per-equation methods bit for bit on those inputs. Each configuration runs its own copy of the law's modules
(:func:`fresh_law`), as one controller per process does. Last, the bank's step in parts (each per-equation method
alone, off -> on, N = 1 and N = 10 without a box): where the friction terms' cost lies.

The step record's stores are timed the same way for N = 10: the flight log's telemetry row (as ``record_step``
stores it) and the simulator's row (``ControllerFields.write``), each code's ``wmr_rt/flightlog/step_record.py``
over a controller carrying that code's bank; the two codes' telemetry rows are compared bit for bit.
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import statistics
import subprocess
import sys
import tempfile
import time
import timeit
import types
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
#: The per-part breakdown's scenarios: the paper's, no projection box.
PARTS_ROWS = (("N=1", "paper-single"), ("N=10", "paper-multi"))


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


def fresh_law(tag: str) -> tuple[ModuleType, ModuleType]:
    """A private copy of this tree's ``wmr_rt/law/adaptive.py`` and of ``wmr_rt/law/controller.py`` bound to it
    (imported under names with ``tag``): each configuration timed by the friction table runs its own code objects.

    CPython 3.11 specialises each code object for the types it meets; a method shared by the friction bank and the
    paper's bank (``ModelBank.tracking_error``, ``cost``, ``Controller.step``'s calls on its bank), alternated every
    :data:`CHUNK` steps, would keep missing its caches, which no running controller does (one bank per process).
    """
    law = ROOT / "wmr_rt" / "law"
    adaptive = _import_file(law / "adaptive.py", f"_bench_adaptive_{tag}")
    controller = _import_file(law / "controller.py", f"_bench_controller_{tag}")
    controller.make_bank = adaptive.make_bank  # type: ignore[attr-defined]
    return adaptive, controller


def _import_file(path: Path, name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


def _alternate(runs: list[Any], feeds: list[list[Any]], repeats: int, start: Any) -> list[float]:
    """Median seconds per step of each ``run(part)`` over ``repeats`` replays of its feed (``feeds``, as long as
    each other), alternating between them every :data:`CHUNK` steps (``start()`` before each replay resets them)."""
    times: list[list[float]] = [[] for _ in runs]
    n = len(feeds[0])
    for _ in range(repeats):
        start()
        sums = [0.0] * len(runs)
        for lo in range(0, n, CHUNK):
            for i, run in enumerate(runs):
                sums[i] += run(feeds[i][lo : lo + CHUNK])
        for i in range(len(runs)):
            times[i].append(sums[i])
    return [statistics.median(t) / n for t in times]


def closed_loop(ctl: ModuleType, sc: Any, steps: int) -> tuple[list[Any], list[Any]]:
    """The first ``steps`` steps of a closed-loop run of scenario ``sc`` against the plant with the controller of
    module ``ctl``: the inputs of its ``ModelBank.step`` (v_d, w_d, v_d_dot, w_d_dot, v, w, tau_v_applied,
    tau_w_applied) and its wheel feedback (t, the wheel angles and speeds). Replayed from the bank's reset or the
    controller's activation, either repeats the run exactly."""
    from hil.plant import DiffDrivePlant
    from wmr_rt.config.trajectory import make_trajectory

    r, init, h = sc.robot, sc.initial, sc.controller.period
    plant = DiffDrivePlant(sc.theta_true, r.r, r.b, r.a)
    plant.reset(init.x, init.y, init.heading)
    rec = ctl.Controller(r, sc.controller, make_trajectory(sc.trajectory))
    rec.activate(init.x, init.y, init.heading, 0.0, 0.0)
    bank_feed: list[tuple[float, ...]] = []
    wheel_feed: list[tuple[float, float, float, float, float]] = []
    for k in range(steps):
        applied = (rec.bank.tau_v_applied, rec.bank.tau_w_applied)
        row = (k * h, plant.theta_right, plant.theta_left, plant.w_right, plant.w_left)
        rec.step(*row)
        kin = rec.kinematic
        wheel_feed.append(row)
        bank_feed.append((kin.v_d, kin.w_d, kin.v_d_dot, kin.w_d_dot, rec.v, rec.w, *applied))
        plant.step(rec.tau_right, rec.tau_left, h)
    return bank_feed, wheel_feed


def bench_friction(scenario: str, steps: int, repeats: int) -> dict[str, Any]:
    """us per step, friction off -> on (D83, theta of 7), of this tree's bank (``ModelBank.step``) and of the whole
    control step (``Controller.step``: odometry, (17), the bank, the torque map), at the scenario's N, its projection
    box as it has one. Each configuration runs in its own copy of the law (:func:`fresh_law`) and replays what it
    met in its own closed-loop run of ``scenario`` (:func:`closed_loop`: a replay of another law's feedback would
    not answer its torques, and without a box its estimates would run away); also whether the friction bank's step
    equals its per-equation methods (``ModelBank.step`` on it) bit for bit on its inputs."""
    from hil.scenario import load_scenario
    from tools.friction_hil import with_friction
    from wmr_rt.config.trajectory import make_trajectory

    sc = load_scenario(scenario)
    fric = with_friction(scenario)
    r, init = sc.robot, sc.initial
    tag = scenario.replace("-", "_")
    law_off, ctl_off = fresh_law(f"off_{tag}")
    law_on, ctl_on = fresh_law(f"on_{tag}")
    bank_off, wheel_off = closed_loop(ctl_off, sc, steps)
    bank_on, wheel_on = closed_loop(ctl_on, fric, steps)
    off = law_off.ModelBank(sc.controller)
    on = law_on.make_bank(fric.controller, r.r, r.b)
    assert isinstance(on, law_on.FrictionModelBank)
    per_equation = law_on.make_bank(fric.controller, r.r, r.b)
    out_on: list[float] = []
    out_eq: list[float] = []
    replay(on, bank_on, out_on)
    per_equation.step = types.MethodType(law_on.ModelBank.step, per_equation)  # the methods, one per equation
    replay(per_equation, bank_on, out_eq)
    same = out_on == out_eq and [m.theta_hat for m in on.models] == [m.theta_hat for m in per_equation.models]

    def start_banks() -> None:
        off.reset()
        on.reset()

    bank_us = _alternate(
        [lambda part: replay(off, part, reset=False), lambda part: replay(on, part, reset=False)],
        [bank_off, bank_on],
        repeats,
        start_banks,
    )
    ctrls = [
        ctl_off.Controller(r, sc.controller, make_trajectory(sc.trajectory)),
        ctl_on.Controller(r, fric.controller, make_trajectory(fric.trajectory)),
    ]

    def run(ctrl: Any, part: list[tuple[float, float, float, float, float]]) -> float:
        step = ctrl.step
        t0 = time.thread_time()
        for t, a1, a2, w1, w2 in part:
            step(t, a1, a2, w1, w2)
        return time.thread_time() - t0

    def start_ctrls() -> None:
        for c in ctrls:
            c.activate(init.x, init.y, init.heading, 0.0, 0.0)  # as closed_loop's run

    step_us = _alternate(
        [lambda part: run(ctrls[0], part), lambda part: run(ctrls[1], part)],
        [wheel_off, wheel_on],
        repeats,
        start_ctrls,
    )
    return {
        "bank": [x * 1e6 for x in bank_us],
        "step": [x * 1e6 for x in step_us],
        "box": sc.controller.projection.enabled,
        "identical": same,
    }


def bench_parts(scenario: str, repeats: int, number: int = 2000) -> dict[str, tuple[float, float]]:
    """The bank's step in parts, us per call, friction off and on (each in its own copy of the law), on the state
    its own closed-loop run (:func:`closed_loop`) reaches after 1503 steps: each per-equation method called
    ``number`` times in a row (the median of ``repeats``), and the bank's whole step (its switching instants every
    ``T_min / h``-th call, as in a run; the friction bank's step does (38), (55) and (37) in one pass over the
    models)."""
    from hil.scenario import load_scenario
    from tools.friction_hil import with_friction

    sc = load_scenario(scenario)
    fric = with_friction(scenario)
    tag = scenario.replace("-", "_")
    (law_off, ctl_off), (law_on, ctl_on) = fresh_law(f"parts_off_{tag}"), fresh_law(f"parts_on_{tag}")
    banks = (law_off.ModelBank(sc.controller), law_on.make_bank(fric.controller, sc.robot.r, sc.robot.b))
    feeds = (closed_loop(ctl_off, sc, 1504)[0], closed_loop(ctl_on, fric, 1504)[0])
    table: list[dict[str, Any]] = []
    for bank, feed in zip(banks, feeds, strict=True):
        replay(bank, feed[:-1])
        table.append(_part_calls(bank, feed[-1]))
    times: dict[str, tuple[list[float], list[float]]] = {label: ([], []) for label in table[1]}
    for _ in range(repeats):  # off and on alternate, part by part, as the replays do
        for label, (t_off, t_on) in times.items():
            if label in table[0]:
                t_off.append(timeit.timeit(table[0][label], number=number, timer=time.thread_time))
            t_on.append(timeit.timeit(table[1][label], number=number, timer=time.thread_time))
    return {
        label: (statistics.median(t_off) / number * 1e6 if t_off else math.nan, statistics.median(t_on) / number * 1e6)
        for label, (t_off, t_on) in times.items()
    }


def _part_calls(bank: Any, inputs: tuple[float, ...]) -> dict[str, Any]:
    """The calls :func:`bench_parts` times on ``bank``, at the step inputs ``inputs``."""
    v_d, w_d, v_d_dot, w_d_dot, v, w, tva, twa = inputs
    f = bank.filter
    return {
        "filter (29), (36)": lambda: f.update(v, w, tva, twa),
        "tracking error (18)-(21)": lambda: bank.tracking_error(v_d, w_d, v, w),
        "regressor Y2 (22)": lambda: bank.regressor(v_d, w_d, v_d_dot, w_d_dot, w),
        "identification error (38)": bank.identification_error,
        "cost (55)": bank.cost,
        "switching rule (42)-(43)": bank.switching_rule,
        "torque (39)": bank.torque,
        "update law (37)": bank.update_law,
        "the whole ModelBank.step": lambda: bank.step(v_d, w_d, v_d_dot, w_d_dot, v, w),
    }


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
    print(
        "Friction terms (D83, theta of 7) off -> on, this tree, us per step (median of"
        f" {a.repeats} replays of {a.steps} steps, each configuration in its own copy of the law)"
    )
    print(
        f"  {'':5s} {'box':6s} {'ModelBank.step':>28s}   {'Controller.step (whole step)':>28s}   scenario"
        "  (step = its per-equation methods, bit for bit)"
    )
    for label, scenario in FRICTION_ROWS:
        r = bench_friction(scenario, a.steps, a.repeats)
        (b_off, b_on), (s_off, s_on) = r["bank"], r["step"]
        print(
            f"  {label:5s} {'on' if r['box'] else 'none':6s} {b_off:7.3f} -> {b_on:7.3f}  {b_on / b_off:5.3f}x"
            f"   {s_off:7.3f} -> {s_on:7.3f}  {s_on / s_off:5.3f}x   {scenario}  ({r['identical']})"
        )
    for label, scenario in PARTS_ROWS:
        parts = bench_parts(scenario, a.repeats)
        print(f"The bank's step in parts, {label} ({scenario}), us per call, friction off -> on")
        for part, (p_off, p_on) in parts.items():
            off_txt = "   -   " if math.isnan(p_off) else f"{p_off:7.3f}"
            print(f"  {part:30s} {off_txt} -> {p_on:7.3f}")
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
