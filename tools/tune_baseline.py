"""Tune every controller that has gains by one procedure; print the step tests, the grid and the pick.

    python -m tools.tune_baseline [--kinds velocity,fixed,adaptive] [--duration 160] [--jobs 1] [--profile NAME]
                                  [--second] [--tie 0.01]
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

**The kinds of issue 27** (``--profile``'s variants only: hil/scenarios/NAME-KIND.toml): ``multi`` (ten models),
``hybrid`` (law (17), the drives' velocity PI and the bank's torque feed-forward, D84), ``adaptive-friction``,
``multi-friction`` and ``hybrid-friction`` (the friction terms in the law, D83). Their (P, I) are their loop's
(:data:`LOOPS`): the drives' velocity PI for the hybrids (the step test of the ``velocity`` kind: the PI alone, the
feed-forward is the model's, not a gain of the loop), K_v and K_v lambda of the dynamic law for the others.

``--second``: every kind gets a second grid after its (P, I) pick, of one more gain (:func:`second_gain`), five
scales around the value of its scenario file (:data:`SECOND_GRIDS`; x1 is the (P, I) pick's run, not run again),
so every kind costs the same 10 + 4 lockstep runs:

- the kinds that adapt: Gamma (all its entries) x1/16, x1/4, x1, x4, x16; with the friction terms Gamma_f (the four
  friction entries of Gamma; the rigid-body entries stay) instead (hil/campaigns/tuning/friction-gains.toml's grid);
- the kinds that do not (``velocity``, ``fixed``): law (17)'s k_x = k_y x1/4, x1/2, x1, x2, x4
  (hil/campaigns/tuning/kinematic-gains.toml's grid).

The pick of every grid: the lowest RMS ||h~|| 20 s-end; of the points within ``--tie`` (1 %) of it, the one with
the lowest torque energy int (tau_R^2 + tau_L^2) dt at the drives' motors (NaN on ``ideal``: there the lowest
RMS alone, as before). On the nominal scenario only.

Prints each kind's emulator, step tests, its grid (RMS ||h~|| 0-5 s and 20 s-end, the energy, the run's result) and
its pick (and with ``--second`` the second grid and its pick), then the picks side by side, and the references.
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
from hil.campaign.runner import _DriveTorques
from hil.emulator import DriveEmulator
from hil.hil_run import run_lockstep
from hil.profiles import add_profile_argument, get_profile
from hil.scenario import Scenario, load_scenario, scenario_dir, with_profile
from wmr_rt.cli.args import OneLineParser
from wmr_rt.config.controller import N_THETA, ControllerConfig, VelocityLoopConfig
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
from wmr_rt.law.adaptive import make_bank

KINDS = ("velocity", "fixed", "adaptive")
#: Every kind the tool tunes, and the loop its (P, I) are of: the drives' velocity PI or the dynamic law's K_v,
#: K_v lambda. The kinds after KINDS are issue 27's, tuned on a hardware profile's variants (PROFILE-KIND.toml).
LOOPS = {
    "velocity": "velocity",
    "fixed": "dynamic",
    "adaptive": "dynamic",
    "multi": "dynamic",
    "hybrid": "velocity",
    "adaptive-friction": "dynamic",
    "multi-friction": "dynamic",
    "hybrid-friction": "velocity",
}
ALL_KINDS = tuple(LOOPS)
#: The second grid's scales (``--second``): of Gamma (or Gamma_f) for the kinds that adapt, of law (17)'s k_x = k_y
#: for the others. Five points each; x1 is the first grid's pick.
SECOND_GRIDS = {"gamma": (0.0625, 0.25, 1.0, 4.0, 16.0), "kinematic": (0.25, 0.5, 1.0, 2.0, 4.0)}
TIE = 0.01  # of the lowest RMS: points within it are a tie, broken by the lower torque energy
#: The scenario each kind is tuned on: the paper's figure-eight with one model (hil/scenarios/paper-*.toml).
SCENARIOS = {"velocity": "paper-velocity", "fixed": "paper-fixed", "adaptive": "paper-adaptive"}
#: Where the P gain starts: ODrive's default vel_gain (0.5.x controller.hpp); the paper's K_v.
DEFAULT_GAINS = {"velocity": (1.0 / 6.0, 2.0 / 6.0), "fixed": (10.0, 100.0), "adaptive": (10.0, 100.0)}
DEFAULT_GAINS.update({k: DEFAULT_GAINS["velocity" if loop == "velocity" else "adaptive"] for k, loop in LOOPS.items()})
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
    as the robot's session does. With the friction terms (D83) the friction entries of Gamma are 0 in the step tests
    (the model's initial friction estimate, held): with them adapting, the P-only response drifts while the estimate
    integrates the friction, and never settles within 2 % in a 1 s step (I would come out 0); the second grid
    (``--second``) tunes Gamma_f."""
    cfg = sc.controller
    dyn = replace(cfg.dynamic, K_v=(p, p), lam=(i / p, i / p))
    if dyn.friction:  # Gamma_f = 0: a friction estimate that adapts integrates the offset, and never settles in 1 s
        dyn = replace(dyn, Gamma=(*dyn.Gamma[:N_THETA], *(0.0 for _ in dyn.Gamma[N_THETA:])))
    ctrl = replace(cfg, dynamic=dyn)
    bank = make_bank(ctrl, sc.robot.r, sc.robot.b)  # with [controller.dynamic] friction its friction columns (D83)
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
    """The forward and the turning step response of ``kind`` with gains (p, i) (of its loop, :data:`LOOPS`)."""
    test = _velocity_step if LOOPS[kind] == "velocity" else _dynamic_step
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
    if LOOPS[kind] == "velocity" and saved is not None:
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
    if LOOPS[kind] == "velocity":
        vel: VelocityLoopConfig = replace(c.velocity, vel_gain=p, vel_integrator_gain=i)
        return replace(sc, controller=replace(c, velocity=vel))
    return replace(sc, controller=replace(c, dynamic=replace(c.dynamic, K_v=(p, p), lam=(i / p, i / p))))


def second_gain(kind: str) -> str:
    """What ``--second`` scales for ``kind``: ``"gamma_f"`` (Gamma's friction entries) for the kinds with friction
    terms, ``"gamma"`` (all of Gamma) for the other kinds that adapt, ``"kinematic"`` (law (17)'s k_x = k_y) for the
    two that do not (``velocity``, ``fixed``)."""
    if kind in ("velocity", "fixed"):
        return "kinematic"
    return "gamma_f" if kind.endswith("-friction") else "gamma"


def with_second(kind: str, sc: Scenario, scale: float) -> Scenario:
    """``sc`` with :func:`second_gain` of ``kind`` scaled by ``scale`` (1: ``sc`` itself)."""
    if scale == 1.0:
        return sc
    c: ControllerConfig = sc.controller
    what = second_gain(kind)
    if what == "kinematic":
        kin = replace(c.kinematic, k_x=c.kinematic.k_x * scale, k_y=c.kinematic.k_y * scale)
        return replace(sc, controller=replace(c, kinematic=kin))
    g = c.dynamic.Gamma
    n = 0 if what == "gamma" else N_THETA  # the friction entries follow theta's rigid-body three (D83)
    if what == "gamma_f" and len(g) <= N_THETA:
        raise ValueError(
            f"{kind}: Gamma has no friction entries ({len(g)} entries): is [controller.dynamic] friction on?"
        )
    gamma = (*g[:n], *(x * scale for x in g[n:]))
    return replace(sc, controller=replace(c, dynamic=replace(c.dynamic, Gamma=gamma)))


def second_value(kind: str, sc: Scenario) -> str:
    """The scenario's value of :func:`second_gain`, in words."""
    c = sc.controller
    what = second_gain(kind)
    if what == "kinematic":
        return f"k_x = {c.kinematic.k_x:g}, k_y = {c.kinematic.k_y:g} 1/s"
    g = c.dynamic.Gamma
    shown = g if what == "gamma" else g[N_THETA:]
    return f"{'Gamma' if what == 'gamma' else 'Gamma_f'} = [{', '.join(f'{x:g}' for x in shown)}]"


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
    energy: float = math.nan  # [N^2 m^2 s] int (tau_R^2 + tau_L^2) dt at the drives' motors (NaN on ideal)
    second: float = 1.0  # the scale of :func:`second_gain` (1: the scenario's)

    @property
    def score(self) -> float:
        """RMS ||h~|| 20 s-end; infinity for a run that did not complete."""
        ok = self.result == "completed" and math.isfinite(self.rms_20_end)
        return self.rms_20_end if ok else math.inf


def pick(scores: Sequence[Score], tie: float = TIE) -> Score:
    """The grid's pick: the lowest :attr:`Score.score`; of the points within ``tie`` (a fraction) of it, the one with
    the lowest finite energy (none finite, as on ``ideal``: the lowest score). The first in ``scores`` wins an exact
    tie. A ValueError if no point completed its run."""
    best = min(scores, key=lambda s: s.score)
    if not math.isfinite(best.score):
        raise ValueError("no grid point completed its run")
    close = [s for s in scores if s.score <= best.score * (1.0 + tie) and math.isfinite(s.energy)]
    return min(close, key=lambda s: s.energy) if close else best


def load(name: str, profile: str | None = None) -> Scenario:
    """Scenario ``name`` (shipped or a path) on hardware profile ``profile`` (None: its own)."""
    return with_profile(load_scenario(name), profile)


def scenario_for(kind: str, profile: str | None = None) -> str:
    """The scenario ``kind`` is tuned on: with a hardware profile its shipped variant ``PROFILE-KIND`` (e.g.
    hil/scenarios/hoverboard-velocity.toml) if there is one, else :data:`SCENARIOS`'s."""
    if profile is not None and (scenario_dir() / f"{profile}-{kind}.toml").is_file():
        return f"{profile}-{kind}"
    if kind not in SCENARIOS:
        where = f"profile {profile}" if profile else "no --profile"
        raise ConfigError(
            f"kind {kind!r}: no scenario to tune it on ({where}): give --profile or --scenario {kind}=..."
        )
    return SCENARIOS[kind]


def score(
    kind: str,
    p: float,
    i: float,
    label: str,
    duration: float | None,
    scenario: str | None = None,
    profile: str | None = None,
    second: float = 1.0,
) -> Score:
    """Run ``kind``'s scenario (``scenario``, default :data:`SCENARIOS`'s) on ``profile`` with gains (p, i) and
    :func:`second_gain` scaled by ``second`` in lockstep and measure it."""
    sc = with_second(kind, with_gains(kind, load(scenario or SCENARIOS[kind], profile), p, i), second)
    return replace(_measure(kind, p, i, label, sc, duration), second=second)


def reference(name: str, duration: float | None, profile: str | None = None) -> Score:
    """Run scenario ``name`` as it is (on ``profile``) in lockstep and measure it (a reference row: its own
    gains)."""
    return _measure("reference", math.nan, math.nan, name, load(name, profile), duration)


def _measure(kind: str, p: float, i: float, label: str, sc: Scenario, duration: float | None) -> Score:
    prof = get_profile(sc.profile)
    meter = None if prof.ideal else _DriveTorques(sc, prof.gear_efficiency)  # the campaign's energy_drive
    try:
        # The robot speaks the profile's firmware's CAN Simple (the hoverboard's 0.5.6), as `wmr-rt demo` does.
        res = run_lockstep(sc, duration=duration, version=prof.firmware, on_tick=meter)
    except Exception as exc:  # a refused configuration or a blown-up run: this point loses
        return Score(kind, p, i, label, math.nan, math.nan, f"{type(exc).__name__}: {exc}")
    m = metrics.compute(res.sim)
    energy = meter.energy if meter is not None else math.nan
    return Score(kind, p, i, label, m.rms_h_0_5, m.rms_h_20_end, res.result, energy)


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
    if LOOPS[kind] == "velocity":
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
    second: bool = False,
    tie: float = TIE,
    record: dict[str, list[Score]] | None = None,
) -> dict[str, Score]:
    """Run the procedure and the grid for every kind (on ``scenarios[kind]``, default :func:`scenario_for`'s), on
    hardware profile ``profile`` (None: each scenario's own), with ``second`` the second grid (:func:`second_gain`)
    around the first's pick, then the ``references`` as they are; print as it goes; return the picks (each grid's
    points, in order, into ``record[kind]`` if given)."""
    picks: dict[str, Score] = {}
    names = dict(scenarios or {})
    if steps != DEFAULT_STEPS:
        out(f"step tests: {steps.text()} (the procedure's: {DEFAULT_STEPS.text()})\n")
    for kind in kinds:
        name = names.get(kind) or scenario_for(kind, profile)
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
        _print_grid(out, scores)
        try:
            best = pick(scores, tie)
        except ValueError:
            raise RuntimeError(f"{kind}: no grid point completed its run") from None
        out(f"pick: {best.label}: P = {best.p:.6g}, I = {best.i:.6g} (RMS 20 s-end {best.rms_20_end:.4e} m)\n")
        if record is not None:
            record[kind] = list(scores)
        if second:
            what = second_gain(kind)
            grid2 = SECOND_GRIDS["kinematic" if what == "kinematic" else "gamma"]
            out(f"second grid: {what} around {second_value(kind, sc)}, at the pick's P and I")
            args: list[tuple[object, ...]] = [
                (kind, best.p, best.i, f"{what} x{a:g}", duration, name, profile, a) for a in grid2 if a != 1.0
            ]
            runs = iter(_parallel(score, args, jobs))
            scores2 = [replace(best, label=f"{what} x1") if a == 1.0 else next(runs) for a in grid2]
            _print_grid(out, scores2)
            best = pick(scores2, tie)
            out(f"pick: {best.label} (RMS 20 s-end {best.rms_20_end:.4e} m, energy {best.energy:.4g} N^2 m^2 s)\n")
            if record is not None:
                record[kind] += scores2
        picks[kind] = best
    out(f"picks (lockstep, {'profile ' + profile if profile else 'the paper scenario'}):")
    out(f"{'kind':>17} {'P':>12} {'I':>12} {'second':>7} {'RMS 0-5 s [m]':>14} {'RMS 20 s-end [m]':>17} {'energy':>10}")
    for kind, s in picks.items():
        out(
            f"{kind:>17} {s.p:12.6g} {s.i:12.6g} {'x' + format(s.second, 'g'):>7} {s.rms_0_5:14.4e} "
            f"{s.rms_20_end:17.4e} {s.energy:10.4g}"
        )
    if references:
        out("\nreferences (lockstep, the scenarios as they are):")
        out(f"{'scenario':>24} {'emulator':>52} {'RMS 0-5 s [m]':>14} {'RMS 20 s-end [m]':>17}  result")
        for ref in _parallel(reference, [(r, duration, profile) for r in references], jobs):
            emulator = emulator_text(load(ref.label, profile))
            out(f"{ref.label:>24} {emulator:>52} {ref.rms_0_5:14.4e} {ref.rms_20_end:17.4e}  {ref.result}")
    return picks


def _print_grid(out: Callable[[str], None], scores: Sequence[Score]) -> None:
    out(f"{'point':>16} {'P':>12} {'I':>12} {'RMS 0-5 s [m]':>14} {'RMS 20 s-end [m]':>17} {'energy':>10}  result")
    for s in scores:
        out(
            f"{s.label:>16} {s.p:12.6g} {s.i:12.6g} {s.rms_0_5:14.4e} {s.rms_20_end:17.4e} {s.energy:10.4g}  {s.result}"
        )


def main(argv: Sequence[str] | None = None) -> int:
    """Command line."""
    ap = OneLineParser(
        prog="python -m tools.tune_baseline", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--kinds", default=",".join(KINDS), help=f"comma-separated, of {', '.join(ALL_KINDS)}")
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
    ap.add_argument("--second", action="store_true", help="after the (P, I) pick, the grid of Gamma (Gamma_f) or k")
    ap.add_argument("--tie", type=float, default=TIE, help=f"picks within this fraction are a tie (default {TIE:g})")
    add_profile_argument(ap)
    args = ap.parse_args(argv)
    if not (0.0 < args.step_scale <= 1e4 and 0.0 < args.step_time <= 60.0):
        ap.error("--step-scale must be in (0, 10000] and --step-time in (0, 60] s")
    steps = Steps(STEP_V * args.step_scale, STEP_W * args.step_scale, args.step_time)
    kinds = [k.strip() for k in args.kinds.split(",") if k.strip()]
    bad = [k for k in kinds if k not in ALL_KINDS]
    if bad or not kinds:
        ap.error(f"--kinds: expected some of {', '.join(ALL_KINDS)}, got {args.kinds!r}")
    if not 0.0 <= args.tie < 1.0:
        ap.error(f"--tie: expected a fraction in [0, 1), got {args.tie:g}")
    if args.duration is not None and not args.duration > 20.0:
        ap.error("--duration: the score is RMS ||h~|| after 20 s: give more than 20 s")
    scenarios: dict[str, str] = {}
    for item in args.scenario:
        kind, sep, name = item.partition("=")
        if not sep or kind.strip() not in ALL_KINDS or not name.strip():
            ap.error(f"--scenario: expected KIND=SCENARIO with KIND one of {', '.join(ALL_KINDS)}, got {item!r}")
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
        second=args.second,
        tie=args.tie,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
