"""The Foxglove layout shipped with the project (``docs/foxglove-layout.json``): the paper's figures on a flight log
or on a live view (``--live``) alike, since both carry the same topics and schemas.

    python -m wmr_rt.flightlog.layout > docs/foxglove-layout.json     (a test keeps the file equal to this)

Panels, after the paper's section 4: the path of P_a against the reference (Fig. 3), the tracking error ‖h̃‖
(Fig. 4; from odometry on the robot, from the plant's true pose in a simulation: a user script computes both), the
velocities v, ω against v_d, ω_d (Fig. 5), θ̂ of the active model and of every model (Fig. 6-8), the active model
and each model's cost J (Figs. 9-10), the wheel torques (with kind "hybrid"'s feed-forward), and the loop's
timing. Built with ``foxglove.layouts`` (part of the foxglove-sdk package, the ``live`` extra).
"""

from __future__ import annotations

import json
from typing import Any

from wmr_rt.config.controller import N_THETA, N_THETA_FRICTION
from wmr_rt.flightlog.recorder import TOPIC_TELEMETRY, TOPIC_TRUTH, theta_label

ERROR_TOPIC = "/wmr_rt/tracking_error"  # the user script's output (seen in Foxglove only)

# The tracking error |h~| = |h_d - h| of (17): from odometry (what the robot knows), and from the plant's true pose
# when the log has one (simulations). Foxglove compiles it in the viewer; nothing reaches the robot.
ERROR_SCRIPT = f"""\
import {{ Input }} from "./types.ts";

type Output = {{ t: number; odometry: number; truth: number }};

export const inputs = ["{TOPIC_TELEMETRY}", "{TOPIC_TRUTH}"];
export const output = "{ERROR_TOPIC}";

let last = {{ x_d: NaN, y_d: NaN }};
let truth = NaN;

export default function script(
  event: Input<"{TOPIC_TELEMETRY}"> | Input<"{TOPIC_TRUTH}">,
): Output | undefined {{
  if (event.topic === "{TOPIC_TRUTH}") {{
    const m = event.message as {{ x: number; y: number }};
    truth = Math.hypot(last.x_d - m.x, last.y_d - m.y);
    return undefined;
  }}
  const m = event.message as {{ t: number; x_d: number; y_d: number; x_odo: number; y_odo: number }};
  last = {{ x_d: m.x_d, y_d: m.y_d }};
  return {{ t: m.t, odometry: Math.hypot(m.x_d - m.x_odo, m.y_d - m.y_odo), truth }};
}}
"""

# (panel title, series as (message path, label), x path for an XY plot or None)
PLOTS: tuple[tuple[str, tuple[tuple[str, str], ...], str | None], ...] = (
    (
        "path of P_a (Fig. 3)",
        ((f"{TOPIC_TELEMETRY}.y_d", "reference h_d"), (f"{TOPIC_TELEMETRY}.y_odo", "odometry")),
        "x",
    ),
    (
        "tracking error |h~| [m] (Fig. 4)",
        ((f"{ERROR_TOPIC}.odometry", "from odometry"), (f"{ERROR_TOPIC}.truth", "true (simulation)")),
        None,
    ),
    (
        "linear velocity [m/s] (Fig. 5)",
        ((f"{TOPIC_TELEMETRY}.v_d", "v_d (17)"), (f"{TOPIC_TELEMETRY}.v", "v")),
        None,
    ),
    (
        "angular velocity [rad/s] (Fig. 5)",
        ((f"{TOPIC_TELEMETRY}.omega_d", "omega_d (17)"), (f"{TOPIC_TELEMETRY}.omega", "omega")),
        None,
    ),
    (
        "active model's theta_hat (Figs. 6-8)",
        (
            (f"{TOPIC_TELEMETRY}.theta_hat_1", "m [kg]"),
            (f"{TOPIC_TELEMETRY}.theta_hat_2", "I [kg m^2]"),
            (f"{TOPIC_TELEMETRY}.theta_hat_3", "m_c d [kg m]"),
        ),
        None,
    ),
    (
        "active model and its cost J (55) (Figs. 9-10)",
        ((f"{TOPIC_TELEMETRY}.active_model", "active model"), (f"{TOPIC_TELEMETRY}.j_active", "J of the active")),
        None,
    ),
    (
        "wheel torques [N m]",
        (
            (f"{TOPIC_TELEMETRY}.tau_right", "right"),
            (f"{TOPIC_TELEMETRY}.tau_left", "left"),
            (f"{TOPIC_TELEMETRY}.tau_ff_right", "right feed-forward (hybrid)"),
            (f"{TOPIC_TELEMETRY}.tau_ff_left", "left feed-forward (hybrid)"),
        ),
        None,
    ),
    (
        "loop timing [s]",
        (
            (f"{TOPIC_TELEMETRY}.wake_lateness", "wake lateness"),
            (f"{TOPIC_TELEMETRY}.step_duration", "step duration"),
        ),
        None,
    ),
)

# Every model's cost and theta_hat: arrays, one series per element.
ARRAYS: tuple[tuple[str, str], ...] = (
    ("cost J of every model (55)", f"{TOPIC_TELEMETRY}.cost"),
    (
        f"theta_hat of every model, {theta_label(N_THETA)} per model (friction, D83: {theta_label(N_THETA_FRICTION)})",
        f"{TOPIC_TELEMETRY}.theta_hat",
    ),
)


def build() -> Any:
    """The layout, as ``foxglove.layouts.Layout``."""
    import foxglove.layouts as fl

    def plot(title: str, series: tuple[tuple[str, str], ...], x: str | None) -> Any:
        if x is None:
            paths = [fl.PlotSeries(value=v, label=label, timestamp_method="receiveTime") for v, label in series]
            return fl.PlotPanel(title=title, config=fl.PlotConfig(paths=paths, show_legend=True))
        paths = [  # an XY plot: x of the same message as y (x_d with y_d, x_odo with y_odo)
            fl.PlotSeries(value=v, label=label, x_value_path=v.replace(".y_", ".x_")) for v, label in series
        ]
        return fl.PlotPanel(title=title, config=fl.PlotConfig(paths=paths, x_axis_val="custom", show_legend=True))

    def array(title: str, path: str) -> Any:
        series = [fl.PlotSeries(value=f"{path}", label=title, array_expansion="byIndex")]
        return fl.PlotPanel(title=title, config=fl.PlotConfig(paths=series, show_legend=True))

    panels = [plot(*p) for p in PLOTS] + [array(*a) for a in ARRAYS]
    rows = [panels[i : i + 2] for i in range(0, len(panels), 2)]
    content = fl.SplitContainer(
        direction="column",
        items=[
            fl.SplitItem(content=fl.SplitContainer(direction="row", items=[fl.SplitItem(content=p) for p in row]))
            for row in rows
        ],
    )
    return fl.Layout(
        content=content,
        user_scripts={"tracking-error": fl.UserScript(name="tracking error |h~|", source_code=ERROR_SCRIPT)},
    )


def render() -> str:
    """The layout file's text: indented JSON, keys in a stable order."""
    return json.dumps(json.loads(build().to_json()), indent=2, sort_keys=True) + "\n"


def message_paths(layout: Any) -> list[str]:
    """Every ``value`` and ``xValuePath`` message path in a layout file's JSON (for checks against the schemas)."""
    found: list[str] = []

    def walk(node: Any) -> None:
        if isinstance(node, dict):
            for key, value in node.items():
                if key in ("value", "xValuePath") and isinstance(value, str) and value.startswith("/"):
                    found.append(value)
                else:
                    walk(value)
        elif isinstance(node, list):
            for item in node:
                walk(item)

    walk(layout)
    return found


if __name__ == "__main__":  # pragma: no cover
    import sys

    sys.stdout.write(render())
