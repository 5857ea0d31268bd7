"""Closed-loop HIL runs with and without the friction terms in the law (issue 27 item 1, decision D83).

    python -m tools.friction_hil [--profile geared hoverboard] [--duration 40] [--gamma-f 0.5 0.5 0.5 0.5]

Each profile's single-model adaptive scenario (``PROFILE-adaptive``: the hardware profile's plant with its friction,
torque constant, encoder and drives, :class:`hil.simulator.OfflineDrives`) runs twice over the same path: as shipped
(the paper's law, theta = [m, I, m_c d]) and with ``[controller.dynamic] friction = true`` (theta of 7, the friction
estimates starting at zero, Gamma's friction entries ``--gamma-f``, the projection box's friction bounds
[0, ``--f-max``]). It prints RMS ||h~|| (the true position error of Pa) over the whole run and after ``--settle``
seconds, and the final friction estimates beside the plant's truth in the controller's torque units
(:func:`tools.identify_profiles.plant_friction`: the axle's Coulomb torque plus the tyres' and caster's rolling
drag, divided by the torque scale k).
"""

from __future__ import annotations

import argparse
import copy
import json
import math
from typing import Any

import numpy as np

from hil.metrics import position_error
from hil.profiles import get_profile
from hil.scenario import Scenario, load_scenario_data, scenario_dir, scenario_from_dict
from hil.simulator import simulate
from tools.identify_profiles import plant_friction
from wmr_rt.law.friction import COULOMB_WIDTH

#: Gamma's friction entries [f_v,R, f_v,L, f_c,R, f_c,L] by default.
GAMMA_F = (0.05, 0.05, 2.0, 2.0)
#: The projection box's upper friction bounds [N m s/rad, N m] by default.
F_MAX = (1.0, 1.0, 5.0, 5.0)


def with_friction(
    name: str, gamma_f: tuple[float, ...] = GAMMA_F, f_max: tuple[float, ...] = F_MAX, f_0: float = 0.0
) -> Scenario:
    """The scenario ``name`` with the friction terms on: every bank model gains friction estimates ``f_0``, Gamma
    the entries ``gamma_f``, the projection box [0, ``f_max``]."""
    data = copy.deepcopy(load_scenario_data(name))
    ctl = data["controller"]
    dyn = ctl["dynamic"]
    dyn["friction"] = True
    dyn["Gamma"] = [*dyn["Gamma"], *gamma_f]
    bank = ctl["bank"]
    bank["models"] = [[*m, f_0, f_0, f_0, f_0] for m in bank["models"]]
    proj = ctl.get("projection")
    if proj and proj.get("enabled"):
        proj["theta_min"] = [*proj["theta_min"], 0.0, 0.0, 0.0, 0.0]
        proj["theta_max"] = [*proj["theta_max"], *f_max]
    return scenario_from_dict(data, f"{name} (friction)", base_dir=scenario_dir())


def run(sc: Scenario, duration: float, settle: float) -> dict[str, Any]:
    """One closed-loop run: RMS ||h~|| [m] over the run and after ``settle`` s, the active model's final theta_hat."""
    final: list[list[float]] = []

    def keep(k: int, ctrl: Any, plant: Any) -> None:
        if not final:
            final.append(ctrl.bank.models[ctrl.bank.active].theta_hat)  # the live list: its last state is the end's
        else:
            final[0] = ctrl.bank.models[ctrl.bank.active].theta_hat

    res = simulate(sc, duration=duration, on_step=keep)
    t = res.col("t")
    eh = position_error(res)
    late = t >= settle
    r, b = sc.robot.r, sc.robot.b
    v, w = res.col("v")[late], res.col("omega")[late]
    return {
        "rms_h": float(np.sqrt(np.mean(eh * eh))),
        "rms_h_late": float(np.sqrt(np.mean(eh[late] ** 2))),
        "theta_hat": [float(x) for x in final[0]],
        "final_status": res.final_status,
        "q": ((v + b * w) / r, (v - b * w) / r),  # the wheel speeds after ``settle`` [rad/s]
    }


def friction_torque_error(q: tuple[Any, Any], theta_hat: list[float], truth: dict[str, float], width: float) -> float:
    """How far the friction torques the estimate predicts are from the plant's, at the wheel speeds ``q`` driven: the
    RMS of (estimate - truth) over the RMS of the truth, both wheels (1 for an estimate of zero). The truth's Coulomb
    part with the plant's tanh width ``width``."""
    err = ref = 0.0
    for i, qi in enumerate(q):
        true_t = truth["f_v"] * qi + truth["f_c"] * np.tanh(qi / width)
        est = theta_hat[3 + i] * qi + theta_hat[5 + i] * np.tanh(qi / COULOMB_WIDTH)
        err += float(np.sum((est - true_t) ** 2))
        ref += float(np.sum(true_t**2))
    return math.sqrt(err / ref)


def compare(
    profile: str, duration: float, settle: float, gamma_f: tuple[float, ...] = GAMMA_F, f_max: tuple[float, ...] = F_MAX
) -> dict[str, Any]:
    """``PROFILE-adaptive`` without and with the friction terms, and the plant's friction truth."""
    name = f"{profile}-adaptive"
    from hil.scenario import load_scenario

    base = load_scenario(name)
    off = run(base, duration, settle)
    fric = with_friction(name, gamma_f, f_max)
    on = run(fric, duration, settle)
    truth = plant_friction(base)
    width = get_profile(profile).plant["coulomb_width"]
    rel = friction_torque_error(on.pop("q"), on["theta_hat"], truth, width)
    off.pop("q")
    return {
        "profile": profile,
        "off": off,
        "on": on,
        "truth": {"f_v": truth["f_v"], "f_c": truth["f_c"]},
        "friction_torque_error": rel,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--profile", nargs="+", default=["geared", "hoverboard"])
    ap.add_argument("--duration", type=float, default=40.0)
    ap.add_argument("--settle", type=float, default=10.0)
    ap.add_argument("--gamma-f", type=float, nargs=4, default=list(GAMMA_F))
    ap.add_argument("--f-max", type=float, nargs=4, default=list(F_MAX))
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    out = []
    for p in args.profile:
        r = compare(p, args.duration, args.settle, tuple(args.gamma_f), tuple(args.f_max))
        out.append(r)
        if args.json:
            continue
        off, on, tr = r["off"], r["on"], r["truth"]
        print(f"{p}: {args.duration:g} s of {p}-adaptive, RMS ||h~|| [m] whole run / after {args.settle:g} s")
        print(f"  friction off: {off['rms_h']:.4e} / {off['rms_h_late']:.4e}  (status {off['final_status']})")
        print(
            f"  friction on:  {on['rms_h']:.4e} / {on['rms_h_late']:.4e}  (status {on['final_status']});"
            f" ratio on/off after {args.settle:g} s {on['rms_h_late'] / off['rms_h_late']:.3f}"
        )
        th = on["theta_hat"]
        print(
            f"  final f_v,R f_v,L = {th[3]:.4f} {th[4]:.4f} N m s/rad, f_c,R f_c,L = {th[5]:.4f} {th[6]:.4f} N m;"
            f" plant's truth (controller units) f_v = {tr['f_v']:.4f}, f_c = {tr['f_c']:.4f}"
        )
        off_m = [round(x, 3) for x in off["theta_hat"]]
        print(f"  final [m, I, m_c d]: off {off_m}, on {[round(x, 3) for x in th[:3]]}")
        print(
            f"  friction torque of the final estimate vs the plant's, at the wheel speeds after {args.settle:g} s:"
            f" relative RMS error {r['friction_torque_error']:.3f} (1 at the start, estimates 0)"
        )
    if args.json:
        print(json.dumps(out))


if __name__ == "__main__":
    main()
