"""Tune every controller that has gains by one procedure; print the step tests, the grid and the pick.

    python -m tools.tune_baseline [--kinds velocity,fixed,adaptive] [--duration 160] [--jobs 1] [--profile NAME]
                                  [--scenario KIND=SCENARIO ...] [--reference SCENARIO ...]
                                  [--step-scale 1] [--step-time 1]

The three ``[controller] kind`` values of the paper scenario (the figure-eight of section 4, one model with the
initial estimate [20, 7, 3]) are tuned the same way, each on its own pair of gains (P, I):

- ``velocity``: the drives' velocity PI, P = ``vel_gain`` [N m/(turn/s)], I = ``vel_integrator_gain`` [N m/turn];
- ``fixed`` (Gamma = 0) and ``adaptive`` (Gamma of the paper): the dynamic law (18)-(28), P = ``K_v`` (both entries),
  I = ``K_v lambda`` (lambda = I / P). The kinematic law (17) in front of all three keeps the paper's gains, as does
  the adaptive law's Gamma, alpha and switching.

The procedure is ODrive's own tuning guidance (docs/control.rst "Tuning", firmware 0.5.6), on the emulated robot:

1. I = 0; from the default (ODrive's vel_gain 1/6; the paper's K_v 10) raise P by 30 % per iteration until a small
   step of the wheel-speed reference (forward 0.1 m/s, then turning 1 rad/s, from rest) makes the response vibrate:
   its error changes sign (three times, beyond 0.1 % of the step) at the loop's own rate (the drive's 8 kHz cycle;
   the control period for the dynamic law);
2. back P off to 50 % of that vibrating value;
3. "bandwidth" = 1 / the settling time (2 %) of that P-only step response, and I = 0.5 * bandwidth * P;
4. then the best of a small grid around that point (P x 0.25, 0.5, 1; I x 0.25, 1, 4) and the default gains, by RMS
   ||h~|| from 20 s to the end of the nominal paper scenario in lockstep (the robot's session against the emulated
   drives over the in-process bus, as ``wmr-rt demo``). A run that does not complete scores infinity.

The emulated drives are the scenario's (its ``[emulator]`` table): with an encoder model (``encoder_cpr`` > 0) the
step tests and the runs see the drives' PLL estimates, in both the drives' velocity loop and the robot's law;
with ``encoder_cpr = 0`` the exact wheel speeds. ``--scenario KIND=SCENARIO`` tunes a kind on another scenario (a
shipped name or a path; default: paper-velocity, paper-fixed, paper-adaptive); ``--reference SCENARIO`` adds
lockstep runs of scenarios as they are (e.g. the paper's own gains: paper-single-encoder) to the final table.
``--step-scale`` and ``--step-time`` change the step tests' size and length (a sensitivity check of steps 1-3; a step
below the encoder's velocity resolution, 1 mm/s, dithers and never settles within 2 %, which gives I = 0).

``--profile NAME`` tunes on a hardware profile (hil/profiles.py, decision D79): each kind on the profile's shipped
variant (hil/scenarios/NAME-velocity.toml, -fixed, -adaptive; another scenario with ``--scenario``, put on the
profile), the robot speaking the profile's firmware's CAN Simple, the velocity step at the profile's drive rate. Two
adaptations: the velocity kind starts from (and the grid's default point is) the gains of the vendor's saved
configuration (the hoverboard guide's 0.02 and 0.1 Kt cpr; firmware 0.6's 0.16, 0.32); and step 3 measures the
settling time to the P-only response's own final value, since with friction a P loop settles with an offset
(friction / P) and never within 2 % of the step. With 90-count hall sensors the steps need ``--step-scale 3``: at
0.1 m/s the PLL's ripple alone is 5 % of the step.

Prints each kind's emulator, step tests, its grid (RMS ||h~|| 0-5 s and 20 s-end, the run's result) and its pick,
then the picks side by side, and the references.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace

from firmware_model.odrive_axis import ODRIVE3_LOOP_RATE
from hil import metrics
from hil.emulator import DriveEmulator
from hil.hil_run import run_lockstep
from hil.profiles import add_profile_argument, get_profile
from hil.scenario import Scenario, load_scenario, scenario_dir, with_profile
from wmr_rt.cli.args import OneLineParser
from wmr_rt.config.controller import ControllerConfig, VelocityLoopConfig
from wmr_rt.config.loader import ConfigError
from wmr_rt.drive.odrive_can import (
    ENCODER_ESTIMATES,
    INPUT_TORQUE,
    INPUT_VEL,
    SET_AXIS_STATE,
    SET_CONTROLLER_MODE,
    VEL_GAINS,
    AxisState,
    Cmd,
    ControlMode,
    InputMode,
    arbitration_id,
)
from wmr_rt.law.adaptive import ModelBank

KINDS = ("velocity", "fixed", "adaptive")
#: The scenario each kind is tuned on: the paper's figure-eight with one model (hil/scenarios/paper-*.toml).
SCENARIOS = {"velocity": "paper-velocity", "fixed": "paper-fixed", "adaptive": "paper-adaptive"}
#: Where the P gain starts: ODrive's default vel_gain (0.5.x controller.hpp); the paper's K_v.
DEFAULT_GAINS = {"velocity": (1.0 / 6.0, 2.0 / 6.0), "fixed": (10.0, 100.0), "adaptive": (10.0, 100.0)}
RAISE = 1.3  # P per iteration of step 1
BACK_OFF = 0.5  # step 2
P_GRID = (0.25, 0.5, 1.0)
I_GRID = (0.25, 1.0, 4.0)
# The test steps are sized to what the drives' encoder resolves: at 8192 counts a turn the PLL's speed moves in steps
# of about 14 mm/s at the wheel, so a 1 mm/s step only dithers and never settles (the integrator came out 0 for
# every controller). A tenth of the figure-eight's speed, and a second to settle in (decision D62).
STEP_V = 0.1  # [m/s] the forward step of the step tests
STEP_W = 1.0  # [rad/s] the turning step
STEP_TIME = 1.0  # [s] of each step test
SIGN_CHANGES = 3  # sign changes of the error that make a response "vibrate"
NOISE = 1e-3  # of the step: smaller errors are not counted as sign changes
SETTLE_BAND = 0.02  # of the step
MAX_ITERATIONS = 80


@dataclass(frozen=True)
class StepResponse:
    """A step test: the error samples (reference less response, in units of the step) at the loop's rate."""

    dt: float
    error: tuple[float, ...]

    @property
    def sign_changes(self) -> int:
        """Sign changes of the error beyond the noise band (vibration)."""
        n = 0
        last = 0.0
        for e in self.error:
            if abs(e) <= NOISE:
                continue
            if last != 0.0 and (e > 0.0) != (last > 0.0):
                n += 1
            last = e
        return n

    @property
    def vibrates(self) -> bool:
        """The response rings (or diverges) instead of settling from one side."""
        return self.sign_changes >= SIGN_CHANGES or not all(math.isfinite(e) for e in self.error)

    @property
    def settling_time(self) -> float:
        """[s] after which the error stays within the settling band (inf if it never does)."""
        outside = [i for i, e in enumerate(self.error) if not abs(e) < SETTLE_BAND]
        if not outside:
            return self.dt
        last = outside[-1]
        return (last + 2) * self.dt if last + 1 < len(self.error) else math.inf

    @property
    def settling_time_to_final(self) -> float:
        """[s] after which the error stays within the settling band around its own final value (the mean of the
        last 10 % of the samples): on a plant with friction a P-only loop settles with an offset (friction / P)
        that only the integrator removes, so it never settles around zero (decision D79)."""
        n = len(self.error)
        if n == 0 or not all(math.isfinite(e) for e in self.error):
            return math.inf
        tail = self.error[n - max(1, n // 10) :]
        final = sum(tail) / len(tail)
        outside = [i for i, e in enumerate(self.error) if not abs(e - final) < SETTLE_BAND]
        if not outside:
            return self.dt
        last = outside[-1]
        return (last + 2) * self.dt if last + 1 < n else math.inf


@dataclass(frozen=True)
class Steps:
    """The step tests' reference steps and length (the procedure's defaults: :data:`STEP_V`, :data:`STEP_W`,
    :data:`STEP_TIME`; ``--step-scale`` and ``--step-time`` change them, for a sensitivity check)."""

    v: float = STEP_V  # [m/s]
    w: float = STEP_W  # [rad/s]
    time: float = STEP_TIME  # [s]

    def text(self) -> str:
        """In words."""
        return f"forward {self.v * 1e3:g} mm/s, turning {self.w * 1e3:g} mrad/s, {self.time:g} s"


DEFAULT_STEPS = Steps()


# --- step tests --------------------------------------------------------------------------------------------------


def _velocity_step(sc: Scenario, p: float, i: float, forward: bool, steps: Steps = DEFAULT_STEPS) -> StepResponse:
    """The emulated drives (firmware model, 8 kHz PI; a hardware profile's drives at their emulation rate) on the
    plant at rest: gains (p, i), then a step of the wheel speeds (forward or turning), sampled every drive cycle."""
    prof = get_profile(sc.profile)
    axis_rate = ODRIVE3_LOOP_RATE if prof.ideal else prof.drive_rate
    ctrl = replace(
        sc.controller,
        period=1.0 / axis_rate,
        kind="velocity",
        velocity=replace(sc.controller.velocity, vel_gain=p, vel_integrator_gain=i),
    )
    emu = DriveEmulator(
        replace(sc, controller=ctrl), lambda _id, _data: None, heartbeat_period=0.0, encoder_period=0.0,
        watchdog_timeout=0.0, torques_period=0.0, loop_rate=axis_rate,
    )  # fmt: skip
    robot = sc.robot
    v = steps.v if forward else 0.0
    w = 0.0 if forward else steps.w
    speeds = ((v + robot.b * w) / robot.r, (v - robot.b * w) / robot.r)  # wheel rad/s, right and left
    for axis, wheel, speed in zip(emu.axes, emu.wheels, speeds, strict=True):
        node = axis.node_id
        emu.on_frame(arbitration_id(node, Cmd.SET_VEL_GAINS), VEL_GAINS.pack(p, i))
        emu.on_frame(
            arbitration_id(node, Cmd.SET_CONTROLLER_MODE),
            SET_CONTROLLER_MODE.pack(ControlMode.VELOCITY_CONTROL, InputMode.PASSTHROUGH),
        )
        emu.on_frame(arbitration_id(node, Cmd.SET_AXIS_STATE), SET_AXIS_STATE.pack(AxisState.CLOSED_LOOP_CONTROL))
        motor = speed * wheel.direction * wheel.gear_ratio / (2.0 * math.pi)
        emu.on_frame(arbitration_id(node, Cmd.SET_INPUT_VEL), INPUT_VEL.pack(motor, 0.0))
    plant = emu.plant
    n = round(steps.time / ctrl.period)
    err = []
    for k in range(1, n + 1):
        emu.advance_to(k * ctrl.period)
        err.append((v - plant.v) / steps.v if forward else (w - plant.omega) / steps.w)
        if not math.isfinite(err[-1]) or abs(err[-1]) > 1e6:
            break
    return StepResponse(ctrl.period, tuple(err))


def _dynamic_step(sc: Scenario, p: float, i: float, forward: bool, steps: Steps = DEFAULT_STEPS) -> StepResponse:
    """The dynamic law (18)-(28) of the scenario's model bank at its control period, K_v = p, lambda = i / p, on the
    emulated drives in torque mode (the scenario's ``[emulator]``: with an encoder model the law sees the drives'
    PLL estimates) and the plant at rest, then a step of (v_d, omega_d), sampled every control period. The law reads
    the wheel speeds from the drives' Get_Encoder_Estimates frames and sends its torques as Set_Input_Torque frames,
    as the robot's session does."""
    cfg = sc.controller
    ctrl = replace(cfg, dynamic=replace(cfg.dynamic, K_v=(p, p), lam=(i / p, i / p)))
    bank = ModelBank(ctrl)
    robot = sc.robot
    estimates: dict[int, tuple[float, float]] = {}

    def emit(can_id: int, data: bytes) -> None:
        if can_id & 0x1F == Cmd.GET_ENCODER_ESTIMATES:
            estimates[can_id >> 5] = ENCODER_ESTIMATES.unpack(data)

    emu = DriveEmulator(sc, emit, heartbeat_period=0.0, watchdog_timeout=0.0, torques_period=0.0)
    for axis in emu.axes:
        node = axis.node_id
        mode = SET_CONTROLLER_MODE.pack(ControlMode.TORQUE_CONTROL, InputMode.PASSTHROUGH)
        emu.on_frame(arbitration_id(node, Cmd.SET_CONTROLLER_MODE), mode)
        emu.on_frame(arbitration_id(node, Cmd.SET_AXIS_STATE), SET_AXIS_STATE.pack(AxisState.CLOSED_LOOP_CONTROL))
    plant = emu.plant
    h = cfg.period
    emu.advance_to(0.0)  # the drives' first estimates
    t0 = 0.0
    while len(estimates) < len(emu.axes) and t0 < 0.1:  # a profile's drives send on their own clocks' phases
        t0 += h
        emu.advance_to(t0)
    v_d = steps.v if forward else 0.0
    w_d = 0.0 if forward else steps.w
    wheels = emu.wheels
    to_wheel = [w.direction * 2.0 * math.pi / w.gear_ratio for w in wheels]  # motor turns -> wheel rad (drive.py)
    to_motor = [w.direction / w.gear_ratio for w in wheels]  # wheel N m -> motor N m
    nodes = [a.node_id for a in emu.axes]
    ids = [arbitration_id(node, Cmd.SET_INPUT_TORQUE) for node in nodes]
    n = round(steps.time / h)
    err = []
    for k in range(1, n + 1):
        w_r = to_wheel[0] * estimates[nodes[0]][1]
        w_l = to_wheel[1] * estimates[nodes[1]][1]
        v = 0.5 * robot.r * (w_r + w_l)
        w = 0.5 * robot.r / robot.b * (w_r - w_l)
        bank.step(v_d, w_d, 0.0, 0.0, v, w)
        tau_v, tau_w = bank.tau_v, bank.tau_w
        bank.tau_v_applied, bank.tau_w_applied = tau_v, tau_w
        tw_b = tau_w / robot.b
        tau_r = 0.5 * robot.r * (tau_v + tw_b)
        tau_l = 0.5 * robot.r * (tau_v - tw_b)
        emu.on_frame(ids[0], INPUT_TORQUE.pack(to_motor[0] * tau_r))
        emu.on_frame(ids[1], INPUT_TORQUE.pack(to_motor[1] * tau_l))
        emu.advance_to(t0 + k * h)
        err.append((v_d - plant.v) / steps.v if forward else (w_d - plant.omega) / steps.w)
        if not math.isfinite(err[-1]) or abs(err[-1]) > 1e6:
            break
    return StepResponse(h, tuple(err))


def step_tests(
    kind: str, sc: Scenario, p: float, i: float = 0.0, steps: Steps = DEFAULT_STEPS
) -> tuple[StepResponse, StepResponse]:
    """The forward and the turning step response of ``kind`` with gains (p, i)."""
    test = _velocity_step if kind == "velocity" else _dynamic_step
    return test(sc, p, i, True, steps), test(sc, p, i, False, steps)


@dataclass(frozen=True)
class Procedure:
    """Steps 1-3 of the procedure for one kind."""

    vibrating_p: float  # the first P whose step response vibrates
    p: float  # 50 % of it
    settling_time: float  # [s] of the P-only step response at p (the slower of the two steps)
    bandwidth: float  # [Hz] 1 / settling_time
    i: float  # 0.5 * bandwidth * p
    iterations: int


def default_gains(kind: str, sc: Scenario) -> tuple[float, float]:
    """Where ``kind``'s P starts, and the grid's "default" point: :data:`DEFAULT_GAINS`; for the velocity kind on a
    hardware profile with a vendor's saved configuration, its gains (the hoverboard guide's 0.02 and 0.1 Kt cpr)."""
    saved = get_profile(sc.profile).saved
    if kind == "velocity" and saved is not None:
        return (saved.vel_gain, saved.vel_integrator_gain)
    return DEFAULT_GAINS[kind]


def procedure(kind: str, sc: Scenario, steps: Steps = DEFAULT_STEPS) -> Procedure:
    """ODrive's tuning guidance on ``kind``'s loop (steps 1-3 of the module's docstring)."""
    p = default_gains(kind, sc)[0]
    it = 1
    while not any(r.vibrates for r in step_tests(kind, sc, p, steps=steps)):
        if it >= MAX_ITERATIONS:
            raise RuntimeError(f"{kind}: no vibration up to P = {p:g}")
        p *= RAISE
        it += 1
    backed = BACK_OFF * p
    responses = step_tests(kind, sc, backed, steps=steps)
    if get_profile(sc.profile).ideal:
        settle = max(r.settling_time for r in responses)
    else:  # friction: the P-only response settles with an offset (decision D79)
        settle = max(r.settling_time_to_final for r in responses)
    bw = 1.0 / settle
    return Procedure(p, backed, settle, bw, 0.5 * bw * backed, it)


# --- the grid on the paper scenario -----------------------------------------------------------------------------


def with_gains(kind: str, sc: Scenario, p: float, i: float) -> Scenario:
    """``sc`` with ``kind``'s gains (p, i)."""
    c: ControllerConfig = sc.controller
    if kind == "velocity":
        vel: VelocityLoopConfig = replace(c.velocity, vel_gain=p, vel_integrator_gain=i)
        return replace(sc, controller=replace(c, velocity=vel))
    return replace(sc, controller=replace(c, dynamic=replace(c.dynamic, K_v=(p, p), lam=(i / p, i / p))))


@dataclass(frozen=True)
class Score:
    """One grid point's lockstep run."""

    kind: str
    p: float
    i: float
    label: str
    rms_0_5: float
    rms_20_end: float
    result: str

    @property
    def score(self) -> float:
        """RMS ||h~|| 20 s-end; infinity for a run that did not complete."""
        ok = self.result == "completed" and math.isfinite(self.rms_20_end)
        return self.rms_20_end if ok else math.inf


def load(name: str, profile: str | None = None) -> Scenario:
    """Scenario ``name`` (shipped or a path) on hardware profile ``profile`` (None: its own)."""
    return with_profile(load_scenario(name), profile)


def scenario_for(kind: str, profile: str | None = None) -> str:
    """The scenario ``kind`` is tuned on: with a hardware profile its shipped variant ``PROFILE-KIND`` (e.g.
    hil/scenarios/hoverboard-velocity.toml) if there is one, else :data:`SCENARIOS`'s."""
    if profile is not None and (scenario_dir() / f"{profile}-{kind}.toml").is_file():
        return f"{profile}-{kind}"
    return SCENARIOS[kind]


def score(
    kind: str,
    p: float,
    i: float,
    label: str,
    duration: float | None,
    scenario: str | None = None,
    profile: str | None = None,
) -> Score:
    """Run ``kind``'s scenario (``scenario``, default :data:`SCENARIOS`'s) on ``profile`` with gains (p, i) in
    lockstep and measure it."""
    sc = with_gains(kind, load(scenario or SCENARIOS[kind], profile), p, i)
    return _measure(kind, p, i, label, sc, duration)


def reference(name: str, duration: float | None, profile: str | None = None) -> Score:
    """Run scenario ``name`` as it is (on ``profile``) in lockstep and measure it (a reference row: its own
    gains)."""
    return _measure("reference", math.nan, math.nan, name, load(name, profile), duration)


def _measure(kind: str, p: float, i: float, label: str, sc: Scenario, duration: float | None) -> Score:
    try:
        # The robot speaks the profile's firmware's CAN Simple (the hoverboard's 0.5.6), as `wmr-rt demo` does.
        res = run_lockstep(sc, duration=duration, version=get_profile(sc.profile).firmware)
    except Exception as exc:  # a refused configuration or a blown-up run: this point loses
        return Score(kind, p, i, label, math.nan, math.nan, f"{type(exc).__name__}: {exc}")
    m = metrics.compute(res.sim)
    return Score(kind, p, i, label, m.rms_h_0_5, m.rms_h_20_end, res.result)


def emulator_text(sc: Scenario) -> str:
    """The scenario's emulated encoder, in words."""
    em = sc.emulator
    prof = get_profile(sc.profile)
    if prof.encoder is not None:
        e = prof.encoder
        return f"profile {prof.name}: {e.kind} encoder {e.cpr} CPR, PLL bandwidth {e.bandwidth:g} rad/s"
    if em.encoder_cpr == 0:
        return "ideal encoder (encoder_cpr = 0: the exact wheel speeds)"
    return f"encoder {em.encoder_cpr} CPR, PLL bandwidth {em.pll_bandwidth:g} rad/s"


def grid(kind: str, proc: Procedure, sc: Scenario | None = None) -> list[tuple[float, float, str]]:
    """The grid points (p, i, label): around the procedure's point, and the default gains (:func:`default_gains`
    of ``sc``)."""
    pts = [(proc.p * a, proc.i * b, f"P x{a:g}, I x{b:g}") for a in P_GRID for b in I_GRID]
    p0, i0 = DEFAULT_GAINS[kind] if sc is None else default_gains(kind, sc)
    return [*pts, (p0, i0, "default")]


def _units(kind: str) -> tuple[str, str]:
    if kind == "velocity":
        return "vel_gain [N m/(turn/s)]", "vel_integrator_gain [N m/turn]"
    return "K_v [-]", "K_v lambda [1/s]"


def _parallel(fn: Callable[..., Score], args: list[tuple[object, ...]], jobs: int) -> list[Score]:
    if jobs > 1 and len(args) > 1:
        with ProcessPoolExecutor(max_workers=jobs) as ex:
            return list(ex.map(fn, *zip(*args, strict=True)))
    return [fn(*a) for a in args]


def tune(
    kinds: Sequence[str],
    duration: float | None,
    jobs: int,
    out: Callable[[str], None] = print,
    scenarios: Mapping[str, str] | None = None,
    references: Sequence[str] = (),
    steps: Steps = DEFAULT_STEPS,
    profile: str | None = None,
) -> dict[str, Score]:
    """Run the procedure and the grid for every kind (on ``scenarios[kind]``, default :func:`scenario_for`'s), on
    hardware profile ``profile`` (None: each scenario's own), then the ``references`` as they are; print as it goes;
    return the picks."""
    picks: dict[str, Score] = {}
    names = {**{k: scenario_for(k, profile) for k in KINDS}, **(scenarios or {})}
    if steps != DEFAULT_STEPS:
        out(f"step tests: {steps.text()} (the procedure's: {DEFAULT_STEPS.text()})\n")
    for kind in kinds:
        name = names[kind]
        sc = load(name, profile)
        pu, iu = _units(kind)
        out(f"== {kind} ({name}): P = {pu}, I = {iu}; emulator: {emulator_text(sc)}")
        proc = procedure(kind, sc, steps)
        out(
            f"step 1: vibrates at P = {proc.vibrating_p:.6g} (iteration {proc.iterations}, x{RAISE:g} from "
            f"{default_gains(kind, sc)[0]:.6g}); step 2: P = {proc.p:.6g}; step 3: settling "
            f"{proc.settling_time * 1e3:.3f} ms, bandwidth {proc.bandwidth:.4g} Hz, I = {proc.i:.6g}"
        )
        points = grid(kind, proc, sc)
        scores = _parallel(score, [(kind, p, i, label, duration, name, profile) for p, i, label in points], jobs)
        out(f"{'point':>16} {'P':>12} {'I':>12} {'RMS 0-5 s [m]':>14} {'RMS 20 s-end [m]':>17}  result")
        for s in scores:
            out(f"{s.label:>16} {s.p:12.6g} {s.i:12.6g} {s.rms_0_5:14.4e} {s.rms_20_end:17.4e}  {s.result}")
        best = min(scores, key=lambda s: s.score)
        if not math.isfinite(best.score):
            raise RuntimeError(f"{kind}: no grid point completed its run")
        out(f"pick: {best.label}: P = {best.p:.6g}, I = {best.i:.6g} (RMS 20 s-end {best.rms_20_end:.4e} m)\n")
        picks[kind] = best
    out(f"picks (lockstep, {'profile ' + profile if profile else 'the paper scenario'}):")
    out(f"{'kind':>10} {'P':>12} {'I':>12} {'RMS 0-5 s [m]':>14} {'RMS 20 s-end [m]':>17}")
    for kind, s in picks.items():
        out(f"{kind:>10} {s.p:12.6g} {s.i:12.6g} {s.rms_0_5:14.4e} {s.rms_20_end:17.4e}")
    if references:
        out("\nreferences (lockstep, the scenarios as they are):")
        out(f"{'scenario':>24} {'emulator':>52} {'RMS 0-5 s [m]':>14} {'RMS 20 s-end [m]':>17}  result")
        for ref in _parallel(reference, [(r, duration, profile) for r in references], jobs):
            emulator = emulator_text(load(ref.label, profile))
            out(f"{ref.label:>24} {emulator:>52} {ref.rms_0_5:14.4e} {ref.rms_20_end:17.4e}  {ref.result}")
    return picks


def main(argv: Sequence[str] | None = None) -> int:
    """Command line."""
    ap = OneLineParser(
        prog="python -m tools.tune_baseline", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--kinds", default=",".join(KINDS), help=f"comma-separated, of {', '.join(KINDS)}")
    ap.add_argument("--duration", type=float, default=None, help="robot time [s] of each run (default: the scenario's)")
    ap.add_argument("--jobs", type=int, default=1, help="grid runs in parallel processes (default 1)")
    ap.add_argument(
        "--scenario",
        action="append",
        default=[],
        metavar="KIND=SCENARIO",
        help="tune KIND on SCENARIO (a shipped name or a path) instead of its default; repeatable",
    )
    ap.add_argument(
        "--reference",
        action="append",
        default=[],
        metavar="SCENARIO",
        help="also run SCENARIO as it is (its own gains) and list it at the end; repeatable",
    )
    ap.add_argument(
        "--step-scale",
        type=float,
        default=1.0,
        help=f"scale both test steps (default 1: {DEFAULT_STEPS.text().rsplit(', ', 1)[0]}); a sensitivity check",
    )
    ap.add_argument("--step-time", type=float, default=STEP_TIME, help=f"[s] of each step test (default {STEP_TIME:g})")
    add_profile_argument(ap)
    args = ap.parse_args(argv)
    if not (0.0 < args.step_scale <= 1e4 and 0.0 < args.step_time <= 60.0):
        ap.error("--step-scale must be in (0, 10000] and --step-time in (0, 60] s")
    steps = Steps(STEP_V * args.step_scale, STEP_W * args.step_scale, args.step_time)
    kinds = [k.strip() for k in args.kinds.split(",") if k.strip()]
    bad = [k for k in kinds if k not in KINDS]
    if bad or not kinds:
        ap.error(f"--kinds: expected some of {', '.join(KINDS)}, got {args.kinds!r}")
    if args.duration is not None and not args.duration > 20.0:
        ap.error("--duration: the score is RMS ||h~|| after 20 s: give more than 20 s")
    scenarios: dict[str, str] = {}
    for item in args.scenario:
        kind, sep, name = item.partition("=")
        if not sep or kind.strip() not in KINDS or not name.strip():
            ap.error(f"--scenario: expected KIND=SCENARIO with KIND one of {', '.join(KINDS)}, got {item!r}")
        scenarios[kind.strip()] = name.strip()
    try:
        for name in [*[scenarios.get(k) or scenario_for(k, args.profile) for k in kinds], *args.reference]:
            load(name, args.profile)  # refused before any run, in one line
    except ConfigError as exc:
        ap.error(str(exc))
    tune(
        kinds,
        args.duration,
        max(1, args.jobs),
        scenarios=scenarios,
        references=args.reference,
        steps=steps,
        profile=args.profile,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
