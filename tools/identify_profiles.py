"""Identification error per hardware profile and parameter: each profile's identification run (``*-excite``) in
lockstep with a flight log, then ``wmr-rt identify`` on the log against the truth the log can reveal
(:func:`controller_theta`, :func:`plant_friction`).

    python -m tools.identify_profiles [--duration 40] [--plain] [--jobs 2] [--out out/identify]
    python -m tools.identify_profiles --ablate --profiles hoverboard [--duration 40] [--jobs 2]

Each profile is fitted with :func:`identify_options` (the hardware profiles: ``--friction --scrub --delay`` and,
on hall sensors, ``--iv --smooth 0.05``); ``--plain``: the paper's model alone.

``--ablate``: the profile's run again with one effect of the plant or the drive turned off at a time
(:func:`ablations`, a :func:`hil.profiles.variant` each), and the fit's error per effect: what biases it.
"""

from __future__ import annotations

import argparse
import json
import math
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path
from typing import Any

from hil.hil_run import run_lockstep
from hil.plant_real import GRAVITY, PlantRealism, effective_theta
from hil.profiles import EncoderConfig, HardwareProfile, get_profile, variant
from hil.scenario import Scenario, load_scenario
from wmr_rt.ident.identify import identify_log

#: Each profile's scenario (its own robot, its own truth).
SCENARIOS = {"ideal": "paper-multi", "hoverboard": "hoverboard", "geared": "geared"}
#: Each profile's identification run: the same robot on the excitation path.
EXCITE = {"ideal": "excite", "hoverboard": "hoverboard-excite", "geared": "geared-excite"}


def true_theta(sc: Scenario) -> tuple[float, float, float]:
    """The theta the reduced model (10) sees on this scenario's hardware: with wheel spin inertia, the effective one."""
    prof = get_profile(sc.profile)
    return effective_theta(sc.theta_true, sc.robot.r, sc.robot.b, PlantRealism(**prof.plant))


def torque_scale(prof: HardwareProfile) -> float:
    """k: the wheel torque the plant receives per unit of wheel torque the controller commands (and logs).

    The drive converts the commanded motor torque to current with the *configured* torque constant Kt_cfg
    (iq = tau / Kt_cfg, motor.py) and the motor answers with its true one, so the rotor torque is
    (Kt_true / Kt_cfg) tau; the gearbox passes ``gear_efficiency`` of it to the wheel (the emulator's
    ratio * efficiency, in either direction). Below the limits, applied = k * commanded, and no log can tell k from
    a scale of theta: k M theta_dot = ... has the same solutions as M (theta / k) ... So the identifiable truth is
    theta / k (:func:`controller_theta`), in the controller's own torque units: exactly what its law needs."""
    if prof.motor is None:
        return 1.0
    return prof.motor.torque_constant_true / prof.motor.torque_constant * prof.gear_efficiency


def controller_theta(sc: Scenario) -> tuple[float, float, float]:
    """The theta a flight log can reveal: :func:`true_theta` (wheel spin included) in the controller's torque units,
    divided by :func:`torque_scale`."""
    k = torque_scale(get_profile(sc.profile))
    m, inertia, mcd = true_theta(sc)
    return (m / k, inertia / k, mcd / k)


def plant_friction(sc: Scenario) -> dict[str, float]:
    """The plant's friction as the identification model's terms, in the controller's torque units (/ k).

    Per wheel, f_v = c (the axle's viscous) and the Coulomb-like sum of what opposes a wheel rolling forward at a
    steady speed: the axle's T_C, the tyre's rolling resistance r C_rr N_w (N_w = (1 - zeta) m g / 2) and half the
    caster's rolling drag r C_rr,c N_c / 2 (the caster rolls along the body's velocity: on a path driven forward
    its drag is a force ~ C_rr,c N_c against v, which the two wheels' Coulomb terms carry in the tau_v row; its
    lateral part is in ``caster`` below). ``scrub``: T_s, the caster's scrub torque against turning (the identify
    model's ``scrub`` column). Masses from the rigid body (the loads do not depend on the wheels' spin)."""
    prof = get_profile(sc.profile)
    re = PlantRealism(**prof.plant)
    k = torque_scale(prof)
    theta = sc.theta_true
    zeta = re.caster_load_share(theta)
    weight = theta[0] * GRAVITY
    n_c = zeta * weight
    n_w = 0.5 * (weight - n_c)
    r = sc.robot.r
    coulomb = re.coulomb_torque + r * re.rolling_resistance * n_w + 0.5 * r * re.caster_rolling_resistance * n_c
    return {
        "f_v": re.viscous / k,
        "f_c": coulomb / k,
        "scrub": re.scrub_torque / k,
        "caster_drag": re.caster_rolling_resistance * n_c / k,  # [N]
        "caster_x": re.caster_x,
    }


def feedback_delay(prof: HardwareProfile) -> float:
    """The lag [s] of the measured velocities behind the torque the log holds, from the drive's settings the owner
    knows: the encoder PLL's velocity estimate about 2 / bandwidth late (a critically damped second-order loop, its
    ramp lag 2 / bandwidth), the current loop's torque 1 / bandwidth late (its first-order closed loop)."""
    if prof.motor is None or prof.encoder is None:
        return 0.0
    return 2.0 / prof.encoder.bandwidth + 1.0 / prof.motor.current_control_bandwidth


def identify_options(prof: HardwareProfile) -> dict[str, Any]:
    """How each profile's identification run is fitted (``wmr-rt identify`` options): the hardware profiles with the
    friction and scrub terms and the feedback's delay (:func:`feedback_delay`); hall sensors (quantised to 90 counts
    a turn: 0.09 rad/s of noise on omega, 0.016 m/s on v) also with instrumental variables (``--iv``: the kinematic
    law's v_d, omega_d as instruments, against the noise in the regressor) and the friction and scrub columns from
    averages of v, omega over +-50 ms centred on each step (``--smooth 0.05``: their tanh terms are not linear in
    the noise, which no instrument removes). Decision D87."""
    if prof.motor is None:
        return {}
    opts: dict[str, Any] = {"friction": True, "scrub": True, "delay": feedback_delay(prof)}
    if prof.encoder is not None and prof.encoder.kind == "hall":
        opts["iv"] = True
        opts["smooth"] = 0.05
        opts["slip_speed"] = 0.6  # their noise and tracking error reach 0.5 m/s: no slip (D87)
    return opts


def truth_vector(sc: Scenario, params: list[str]) -> list[float]:
    """The truth of each identified parameter by name (:data:`wmr_rt.ident.identify.PARAMS` and the friction ones)."""
    th = controller_theta(sc)
    fr = plant_friction(sc)
    named = {
        "m": th[0],
        "I": th[1],
        "m_c d": th[2],
        "f_v,R": fr["f_v"],
        "f_v,L": fr["f_v"],
        "f_c,R": fr["f_c"],
        "f_c,L": fr["f_c"],
        "T_s": fr["scrub"],
    }
    return [named.get(p, math.nan) for p in params]


def ablations(profile: str) -> dict[str, dict[str, Any]]:
    """One effect off at a time: label -> :func:`hil.profiles.variant`'s arguments (``plant``, ``motor``, profile
    fields). ``all off`` removes every one of them at once (the plant and drive as ideal as the profile allows)."""
    prof = get_profile(profile)
    if prof.motor is None:
        return {}
    plant = prof.plant
    out: dict[str, dict[str, Any]] = {"baseline": {}}
    for key in ("coulomb_torque", "viscous", "rolling_resistance", "caster_rolling_resistance", "scrub_torque"):
        if plant.get(key):
            out[key] = {"plant": {key: None}}
    if plant.get("mu"):
        out["slip (mu)"] = {"plant": {"mu": None}}
    if plant.get("backlash"):
        out["backlash"] = {"plant": {"backlash": None, "J_motor": None}}
    m = prof.motor
    out["Kt_true = Kt_cfg"] = {"motor": {"torque_constant_true": m.torque_constant}}
    if prof.gear_efficiency != 1.0:
        out["gear efficiency 1"] = {"gear_efficiency": 1.0}
    out["current lag (bandwidth 1e6)"] = {"motor": {"current_control_bandwidth": 1e6}}
    out["voltage limit (vbus 1e4)"] = {"motor": {"vbus_voltage": 1e4}}
    if m.cogging_torque:
        out["cogging"] = {"motor": {"cogging_torque": 0.0}}
    out["torque-mode vel limit"] = {"motor": {"enable_torque_mode_vel_limit": False}}
    if prof.encoder is not None:
        # The PLL's kp dt = 2 bandwidth / drive_rate must stay < 1: an exact-ish optical encoder at a quarter of it.
        out["encoder: optical 65536, PLL rate/4"] = {
            "encoder": EncoderConfig(kind="optical", cpr=65536, bandwidth=prof.drive_rate / 4.0)
        }
    off_plant: dict[str, float | None] = {k: None for k in plant if k not in ("J_w",)}
    out["all off (J_w kept)"] = {
        "plant": off_plant,
        "motor": {
            "torque_constant_true": m.torque_constant,
            "current_control_bandwidth": 1e6,
            "vbus_voltage": 1e4,
            "cogging_torque": 0.0,
            "enable_torque_mode_vel_limit": False,
        },
        "gear_efficiency": 1.0,
        **(
            {"encoder": EncoderConfig(kind="optical", cpr=65536, bandwidth=prof.drive_rate / 4.0)}
            if prof.encoder is not None
            else {}
        ),
    }
    return out


def identify_against_truth(log: Path, sc: Scenario, options: dict[str, Any]) -> dict[str, Any]:
    """``identify_log`` on ``log`` with ``options`` (from 2 s on: the start from rest), with its error against the
    truth."""
    r = identify_log(log, t_start=2.0, **options)
    truth = truth_vector(sc, r.params)
    err = [(th - tr) / tr if tr else math.nan for th, tr in zip(r.theta, truth, strict=True)]
    return {"scenario": sc.name, "profile": sc.profile, "truth": truth, "identified": r.to_json(), "rel_error": err}


def run_one(
    profile: str, duration: float, out: Path, scenario: str, label: str = "", changes: dict[str, Any] | None = None,
    options: dict[str, Any] | None = None,
) -> dict[str, Any]:  # fmt: skip
    """One run: ``scenario`` on ``profile`` (or on a variant of it with ``changes``), identified against its truth
    with ``options`` (default: :func:`identify_options` of ``profile``)."""
    sc = load_scenario(scenario)
    name = profile
    if changes is not None:
        name = f"{profile}~{label}"
        variant(profile, name, **changes)
        sc = replace(sc, profile=name)
    out.mkdir(parents=True, exist_ok=True)
    log = out / f"{''.join(c if c.isalnum() else '_' for c in name)}.mcap"
    run_lockstep(sc, duration=duration, log_path=log)
    opts = identify_options(get_profile(profile)) if options is None else options
    res = identify_against_truth(log, sc, opts)
    res["options"] = opts
    res["label"] = label or profile
    return res


def print_table(results: list[dict[str, Any]]) -> None:
    """profile x parameter: true, identified, stderr, error %, error / stderr."""
    print(f"{'run':<34}{'param':<7}{'true':>10}{'identified':>12}{'stderr':>10}{'error %':>9}{'err/se':>8}")
    for res in results:
        ident = res["identified"]
        for i, p in enumerate(ident["params"]):
            tr = res["truth"][i]
            th, se = ident["theta"][i], ident["stderr"][i]
            e = res["rel_error"][i]
            z = (th - tr) / se if se > 0 else math.inf
            print(f"{res['label']:<34}{p:<7}{tr:>10.4g}{th:>12.4g}{se:>10.2g}{100 * e:>9.1f}{z:>8.1f}")
        print(f"{'':<34}options {res.get('options')}")
        print(
            f"{'':<34}usable {100 * ident['usable_fraction']:.1f} %, excluded "
            f"{ {k: v for k, v in ident['excluded'].items() if v} }, cond {ident['condition']:.3g}, "
            f"poor {ident['poor']}, unphysical {ident['unphysical']}"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=40.0)
    ap.add_argument("--out", default="out/identify")
    ap.add_argument("--profiles", default="ideal,hoverboard,geared")
    ap.add_argument("--nominal", action="store_true", help="each profile's nominal scenario, not its *-excite run")
    ap.add_argument(
        "--plain", action="store_true", help="the paper's model alone (no --friction, --scrub, --delay, --iv, --smooth)"
    )
    ap.add_argument("--ablate", action="store_true", help="one effect off at a time (tools only: hil.profiles.variant)")
    ap.add_argument("--only", default="", help="with --ablate: the labels to run (comma-separated substrings)")
    ap.add_argument("--jobs", type=int, default=1, help="runs at once (processes)")
    args = ap.parse_args()
    names = SCENARIOS if args.nominal else EXCITE
    jobs: list[tuple[Any, ...]] = []
    for p in args.profiles.split(","):
        opts = {} if args.plain else identify_options(get_profile(p))
        if args.ablate:
            for label, changes in ablations(p).items():
                if args.only and not any(s in label for s in args.only.split(",")):
                    continue
                jobs.append((p, args.duration, Path(args.out), names[p], label, changes, opts))
        else:
            jobs.append((p, args.duration, Path(args.out), names[p], "", None, opts))
    if args.jobs > 1:
        with ProcessPoolExecutor(args.jobs) as pool:
            results = list(pool.map(run_one, *zip(*jobs, strict=True)))
    else:
        results = [run_one(*j) for j in jobs]
    print_table(results)
    Path(args.out).mkdir(parents=True, exist_ok=True)
    Path(args.out, "results.json").write_text(json.dumps(results, indent=1, default=str))


if __name__ == "__main__":
    main()
