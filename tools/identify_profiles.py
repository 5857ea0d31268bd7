"""Identification error per hardware profile and parameter: each profile's scenario in lockstep with a flight log,
then ``wmr-rt identify`` on the log against the true theta (the effective theta where the wheels spin: m_eff, I_eff).

    python -m tools.identify_profiles [--duration 30] [--out out/identify]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from hil.hil_run import run_lockstep
from hil.plant_real import PlantRealism, effective_theta
from hil.profiles import get_profile
from hil.scenario import Scenario, load_scenario
from wmr_rt.ident.identify import PARAMS, identify_log

#: Each profile's scenario (its own robot, its own truth).
SCENARIOS = {"ideal": "paper-multi", "hoverboard": "hoverboard", "geared": "geared"}
#: Each profile's identification run: the same robot on the excitation path.
EXCITE = {"ideal": "excite", "hoverboard": "hoverboard-excite", "geared": "geared-excite"}


def true_theta(sc: Scenario) -> tuple[float, float, float]:
    """The theta the reduced model (10) sees on this scenario's hardware: with wheel spin inertia, the effective one."""
    prof = get_profile(sc.profile)
    return effective_theta(sc.theta_true, sc.robot.r, sc.robot.b, PlantRealism(**prof.plant))


def run_profile(profile: str, duration: float, out: Path, scenario: str | None = None) -> dict[str, object]:
    """One profile: run, identify, compare."""
    sc = load_scenario(scenario or SCENARIOS[profile])
    out.mkdir(parents=True, exist_ok=True)
    log = out / f"{profile}.mcap"
    run_lockstep(sc, duration=duration, log_path=log)
    r = identify_log(log)
    truth = true_theta(sc)
    err = [(th - tr) / tr for th, tr in zip(r.theta, truth, strict=True)]
    return {"profile": profile, "scenario": sc.name, "truth": truth, "identified": r.to_json(), "rel_error": err}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--out", default="out/identify")
    ap.add_argument("--profiles", default="ideal,hoverboard,geared")
    ap.add_argument("--excite", action="store_true", help="each profile's identification run (*-excite scenarios)")
    args = ap.parse_args()
    names = EXCITE if args.excite else SCENARIOS
    results = [run_profile(p, args.duration, Path(args.out), names[p]) for p in args.profiles.split(",")]
    print(f"{'profile':<11}{'param':<7}{'true':>10}{'identified':>12}{'stderr':>10}{'error %':>9}{'err/se':>8}")
    for res in results:
        ident = res["identified"]
        assert isinstance(ident, dict)
        for i, p in enumerate(PARAMS):
            tr = res["truth"][i]  # type: ignore[index]
            th, se = ident["theta"][i], ident["stderr"][i]
            e = res["rel_error"][i]  # type: ignore[index]
            print(f"{res['profile']:<11}{p:<7}{tr:>10.4g}{th:>12.4g}{se:>10.2g}{100 * e:>9.2f}{(th - tr) / se:>8.1f}")
        print(
            f"{'':<11}usable {100 * ident['usable_fraction']:.1f} %, excluded {ident['excluded']}, "
            f"cond {ident['condition']:.3g}, poor {ident['poor']}"
        )
    Path(args.out, "results.json").write_text(json.dumps(results, indent=1, default=str))


if __name__ == "__main__":
    main()
