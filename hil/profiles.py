"""Hardware profiles: what the emulated robot is made of, chosen by name (``--profile``, or ``profile = "..."`` in a
scenario).

A profile is the *truth* of a robot's hardware that its controller does not know: the plant's friction, rolling
resistance, caster, traction and wheel inertia (:class:`hil.plant_real.PlantRealism`), the drives' motors and
current loops (:class:`firmware_model.motor.MotorConfig`), their encoders (hall or optical, through the firmware's
PLL), the gearbox's efficiency and backlash, the drives' firmware and saved configuration, and the bus (bit rate,
the drives' own clocks). ``ideal`` is none of it: today's emulator, bit for bit.

Every profile also names its *matching* scenario (``hil/scenarios/<name>.toml``: the robot's true rigid-body
parameters under ``[plant]``, and the controller, wheels and bank the user would configure from nominal values)
and its robot config (``configs/<name>.toml``), so that the controller knows what a user would know, not the truth.

Every number has its source beside it, or says *assumption*; ``docs/hardware-profiles.md`` is the same table for
readers (``tests/test_profiles.py`` checks the two agree).
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from types import MappingProxyType

from firmware_model.motor import MotorConfig
from wmr_rt.config.loader import ConfigError
from wmr_rt.drive.odrive_can import Version


@dataclass(frozen=True)
class EncoderConfig:
    """The drive's position sensor as the firmware sees it: counts per motor turn into its PLL."""

    kind: str  # "hall" (6 states per electrical revolution) or "optical" (incremental, quadrature)
    cpr: int  # encoder.config.cpr [counts/turn]
    bandwidth: float  # encoder.config.bandwidth [rad/s] (the PLL's)


@dataclass(frozen=True)
class BusTiming:
    """The CAN bus as a wire: its bit rate and the drives' own clocks."""

    bitrate: float  # [bit/s]
    drift_ppm: float  # the largest deviation of a drive's oscillator from nominal [ppm]; each drive draws its own
    seed: int = 0  # the drives' phases and drifts are drawn from this seed (deterministic runs)


@dataclass(frozen=True)
class SavedConfig:
    """What odrivetool saved on the drive: its power-up settings and the gains the vendor's guide gives."""

    vel_limit: float  # [turns/s] controller.config.vel_limit (also bounds torque mode: enable_torque_mode_vel_limit)
    vel_gain: float  # [N m/(turn/s)] controller.config.vel_gain
    vel_integrator_gain: float  # [N m/turn] controller.config.vel_integrator_gain
    encoder_period: float  # [s] the cyclic Get_Encoder_Estimates period (0.5: can.config.encoder_rate_ms)
    heartbeat_period: float = 0.1  # [s] heartbeat_rate_ms (firmware default 100 ms)


@dataclass(frozen=True)
class HardwareProfile:
    """One named hardware profile (see the module docstring). ``motor is None``: the ideal drive (today's
    emulator: the torque asked is the torque applied, the plant's exact encoder)."""

    name: str
    description: str
    motor: MotorConfig | None = None
    encoder: EncoderConfig | None = None
    plant: Mapping[str, float] = field(default_factory=lambda: MappingProxyType({}))  # PlantRealism's fields
    gear_efficiency: float = 1.0  # the gearbox's torque efficiency (wheel torque = ratio * efficiency * motor's)
    firmware: Version = Version.V0_6
    firmware_version: tuple[int, int, int] = (0, 6, 10)
    saved: SavedConfig | None = None
    bus: BusTiming | None = None
    loop_rate: float = 8000.0  # [Hz] the drive's control cycle (ODrive 3.x: 8 kHz, board v3 main.h)
    # [Hz] the rate the emulator runs that cycle at (0: loop_rate). Lower only where the profile's bandwidths allow
    # it (PLL and current loop at most a tenth of it): the same firmware arithmetic at a coarser step, for speed;
    # tests/test_profiles.py measures the difference against loop_rate (decision D77).
    emulation_rate: float = 0.0
    scenario: str = "paper-multi"  # the matching scenario (hil/scenarios)
    robot_config: str = "configs/robot.toml"  # the matching robot config (the repository's)
    #: where each number comes from, by its dotted name in :func:`parameters` (a datasheet, ODrive's documentation
    #: or firmware, a table), or "assumption: ..." (tests/test_profiles.py checks that every number has one)
    sources: Mapping[str, str] = field(default_factory=lambda: MappingProxyType({}))

    @property
    def drive_rate(self) -> float:
        """The rate [Hz] the emulated drives' cycle runs at: :attr:`emulation_rate`, else :attr:`loop_rate`."""
        return self.emulation_rate or self.loop_rate

    @property
    def ideal(self) -> bool:
        """Nothing modelled beyond today's emulator."""
        return self.motor is None and not self.plant and self.bus is None and self.encoder is None


IDEAL = HardwareProfile(
    name="ideal",
    description="the emulator as before: no friction, exact torque, exact encoder, frames in step with the loop",
)

# --- hoverboard: two 6.5-inch hub motors on an ODrive 3.6 with firmware 0.5.6 ---------------------------------
# Sources: ODrive's hoverboard guide (docs/hoverboard.rst of the ODrive repository, fw-v0.5.x): pole_pairs = 15,
# hall cpr = 6 * 15 = 90, encoder bandwidth 100 rad/s, current_control_bandwidth 100 rad/s, torque_constant =
# 8.27 / Kv, vel_gain = 0.02 * Kt * cpr, vel_integrator_gain = 0.1 * Kt * cpr, vel_limit = 10, and the calibrated
# phase_resistance 0.179 ohm and phase_inductance 0.336 mH the guide reports. Firmware defaults (fw-v0.5.6,
# MotorControl/motor.hpp, controller.hpp): current_lim 10 A, enable_torque_mode_vel_limit true.
_HOVER_KV = 16.0  # [rpm/V] assumption: a typical 6.5-inch hoverboard hub motor (the guide says to measure it)
_HOVER_KT = 8.27 / _HOVER_KV  # [N m/A] what the user configures (the guide's formula)
HOVERBOARD = HardwareProfile(
    name="hoverboard",
    description="two 6.5-inch hoverboard hub motors (15 pole pairs, hall sensors) on an ODrive 3.6, firmware 0.5.6",
    motor=MotorConfig(
        torque_constant=_HOVER_KT,
        torque_constant_true=1.10 * _HOVER_KT,  # assumption: 8.27/Kv underestimates by 10 %
        current_lim=10.0,  # firmware default (motor.hpp); the guide leaves it
        phase_resistance=0.179,  # the guide's calibration
        phase_inductance=0.336e-3,  # the guide's calibration
        pole_pairs=15,  # the guide
        current_control_bandwidth=100.0,  # the guide
        vbus_voltage=36.0,  # assumption: a 10S Li-ion hoverboard pack, nominal (ODrive 3.6 56 V board)
        cogging_torque=0.08,  # [N m] assumption: about 1.5 % of the 5.7 N m peak
        cogging_periods=270,  # lcm(27 slots, 30 magnets): assumption on the slot count (27 is common)
    ),
    encoder=EncoderConfig(kind="hall", cpr=90, bandwidth=100.0),  # the guide
    plant=MappingProxyType(
        {
            "coulomb_torque": 0.15,  # [N m] assumption: hub bearings, seals and tyre hysteresis at the axle
            "coulomb_width": 0.2,  # [rad/s] the smoothing (tanh) width: a modelling choice
            "viscous": 0.01,  # [N m s/rad] assumption
            "rolling_resistance": 0.015,  # C_rr, solid rubber on concrete (engineering tables: 0.01-0.02)
            "caster_x": 0.35,  # [m] the caster ahead of the axle: assumption; its load from statics
            "caster_rolling_resistance": 0.03,  # small hard caster wheel: assumption
            "scrub_torque": 0.8,  # [N m] the caster's swivel and the tyres' contact patches against turning: assumption
            "mu": 0.7,  # rubber on dry concrete (0.6-0.85): assumption within the usual range
            "J_w": 0.012,  # [kg m^2] the hub motor's outer rotor with its tyre (~2.5 kg at r): assumption
        }
    ),
    firmware=Version.V0_5,
    firmware_version=(0, 5, 6),
    saved=SavedConfig(
        vel_limit=10.0,  # the guide
        vel_gain=0.02 * _HOVER_KT * 90,  # the guide
        vel_integrator_gain=0.1 * _HOVER_KT * 90,  # the guide
        encoder_period=0.001,  # the user sets can.config.encoder_rate_ms = 1 for a 1 kHz loop (default 10)
    ),
    # 1 Mbit/s: the user raises can.config.baud_rate from 0.5's 250 kbit/s default, on which a 1 kHz loop's four
    # frames a period (about 0.5 Mbit/s) do not fit. Drift: an 8 MHz crystal, +-50 ppm (assumption: common grade).
    bus=BusTiming(bitrate=1_000_000.0, drift_ppm=50.0),
    emulation_rate=2000.0,  # the halls' PLL (100 rad/s) and the current loop (100 rad/s) are slow: 20x margin
    scenario="hoverboard",
    robot_config="configs/hoverboard.toml",
    sources=MappingProxyType(
        {
            "motor.torque_constant": (
                "the guide: torque_constant = 8.27 / Kv, with Kv = 16 rpm/V (assumption: a typical 6.5-inch hub "
                "motor; the guide says to measure it)"
            ),
            "motor.torque_constant_true": (
                "assumption: the motor's real constant 10 % above 8.27/Kv (ODrive's docs call the formula approximate)"
            ),
            "motor.current_lim": "firmware default 10 A (fw-v0.5.6 MotorControl/motor.hpp); the guide leaves it",
            "motor.phase_resistance": (
                "ODrive hoverboard guide (docs/hoverboard.rst, fw-v0.5.x): its calibration, 0.179 ohm"
            ),
            "motor.phase_inductance": (
                "ODrive hoverboard guide (docs/hoverboard.rst, fw-v0.5.x): its calibration, 0.336 mH"
            ),
            "motor.pole_pairs": "ODrive hoverboard guide (docs/hoverboard.rst, fw-v0.5.x): 30 magnets, 15 pole pairs",
            "motor.current_control_bandwidth": (
                "ODrive hoverboard guide (docs/hoverboard.rst, fw-v0.5.x): 100 rad/s (high inductance)"
            ),
            "motor.vbus_voltage": "assumption: a 10S Li-ion hoverboard pack, nominal 36 V (on the 56 V ODrive 3.6)",
            "motor.torque_lim": "firmware default: none (motor.hpp)",
            "motor.enable_torque_mode_vel_limit": "firmware default (fw-v0.5.6 MotorControl/controller.hpp)",
            "motor.cogging_torque": "assumption: about 1.5 % of the 5.7 N m peak torque",
            "motor.cogging_periods": (
                "lcm(27 slots, 30 magnets); the slot count 27 is an assumption (common for these hubs)"
            ),
            "encoder.kind": "ODrive hoverboard guide (docs/hoverboard.rst, fw-v0.5.x): ENCODER_MODE_HALL",
            "encoder.cpr": "ODrive hoverboard guide (docs/hoverboard.rst, fw-v0.5.x): 6 states x 15 pole pairs = 90",
            "encoder.bandwidth": (
                "ODrive hoverboard guide (docs/hoverboard.rst, fw-v0.5.x): encoder.config.bandwidth = 100"
            ),
            "saved.vel_limit": (
                "ODrive hoverboard guide (docs/hoverboard.rst, fw-v0.5.x): controller.config.vel_limit = 10"
            ),
            "saved.vel_gain": "ODrive hoverboard guide (docs/hoverboard.rst, fw-v0.5.x): 0.02 * torque_constant * cpr",
            "saved.vel_integrator_gain": (
                "ODrive hoverboard guide (docs/hoverboard.rst, fw-v0.5.x): 0.1 * torque_constant * cpr"
            ),
            "saved.encoder_period": (
                "the user sets can.config.encoder_rate_ms = 1 for a 1 kHz loop (fw-v0.5.6 default 10 ms)"
            ),
            "saved.heartbeat_period": "firmware default heartbeat_rate_ms = 100 (fw-v0.5.6 interface_can.hpp)",
            "bus.bitrate": (
                "the user sets can.config.baud_rate = 1000000: the 0.5 default 250 kbit/s cannot carry a 1 kHz loop's"
                " four frames a period (about 0.5 Mbit/s)"
            ),
            "bus.drift_ppm": "assumption: an 8 MHz crystal of common grade, +-50 ppm",
            "bus.seed": "the drives' phases and drifts are drawn from it (a modelling choice)",
            "plant.coulomb_torque": "assumption: hub bearings, seals and tyre hysteresis at the axle",
            "plant.coulomb_width": "modelling choice: the tanh smoothing width of Coulomb friction",
            "plant.viscous": "assumption",
            "plant.rolling_resistance": "engineering tables: solid rubber on concrete, C_rr 0.01-0.02",
            "plant.caster_x": (
                "assumption: a caster 0.35 m ahead of the axle; its share of the weight from statics (the centre of "
                "mass m_c d / m ahead of the axle)"
            ),
            "plant.caster_rolling_resistance": "assumption: a small hard caster wheel",
            "plant.scrub_torque": "assumption: the caster's swivel and the tyres' contact patches against turning",
            "plant.mu": "assumption within the usual range for rubber on dry concrete (0.6-0.85)",
            "plant.J_w": "assumption: the hub motor's outer rotor and tyre, about 2.5 kg at 0.07 m",
            "gear_efficiency": "direct drive: no gearbox",
            "firmware_version": "the guide's firmware line, fw-v0.5.6",
            "loop_rate": "ODrive 3.x: 8 kHz (168 MHz / (2 * 3500 * 3), board v3 main.h)",
            "emulation_rate": "decision D77: the PLL and current loop at 100 rad/s leave a 20x margin at 2 kHz",
        }
    ),
)

# --- geared: a D5065-class outrunner, 8192-count encoder, a planetary gearbox, on an ODrive S1 with firmware 0.6 --
_D5065_KT = 8.27 / 270.0  # [N m/A] D5065 270 KV (ODrive's shop listing names the Kv); 8.27/Kv as odrivetool
GEARED = HardwareProfile(
    name="geared",
    description="D5065-class outrunners (270 KV, 7 pole pairs) with 8192-count encoders and 10:1 gearboxes on "
    "ODrive S1s, firmware 0.6",
    motor=MotorConfig(
        torque_constant=_D5065_KT,
        torque_constant_true=1.05 * _D5065_KT,  # assumption: a 5 % error
        current_lim=30.0,  # assumption: within the S1's rating
        phase_resistance=0.039,  # typical calibration of a D5065 (assumption: user reports, ~39 mohm)
        phase_inductance=20e-6,  # typical calibration (assumption: ~20 uH)
        pole_pairs=7,  # D5065: 14 magnets
        current_control_bandwidth=1000.0,  # firmware default (motor.hpp)
        vbus_voltage=24.0,  # assumption: a 24 V battery
        cogging_torque=0.01,  # [N m] assumption: ~1 % of the motor's 0.9 N m
        cogging_periods=84,  # lcm(12 slots, 14 magnets)
    ),
    encoder=EncoderConfig(kind="optical", cpr=8192, bandwidth=1000.0),  # CUI AMT102 at 2048 PPR; firmware default
    plant=MappingProxyType(
        {
            "coulomb_torque": 0.3,  # [N m] at the wheel: the gearbox's no-load loss and bearings (assumption)
            "coulomb_width": 0.2,  # [rad/s] smoothing width: a modelling choice
            "viscous": 0.02,  # [N m s/rad] assumption
            "rolling_resistance": 0.012,  # C_rr, polyurethane on concrete: assumption
            "caster_x": 0.35,  # [m] the caster ahead of the axle: assumption; its load from statics
            "caster_rolling_resistance": 0.02,  # assumption
            "scrub_torque": 1.0,  # [N m] assumption
            "mu": 0.8,  # polyurethane on concrete: assumption
            # the rotor (~1.1e-4 kg m^2, assumption for a 50 mm outrunner) through 10:1 -> 0.011, plus the wheel
            "J_w": 0.016,
            "J_motor": 0.011,  # [kg m^2] the motor side of J_w, apart from the wheel across the gap
            "backlash": math.radians(0.5),  # [rad at the wheel] an economy planetary's ~30 arcmin: assumption
        }
    ),
    gear_efficiency=0.9,  # assumption: a two-stage planetary (0.95 per stage)
    firmware=Version.V0_6,
    firmware_version=(0, 6, 10),
    saved=SavedConfig(
        vel_limit=40.0,  # [turns/s] assumption: what the user set (the default 2 turns/s would bind at 0.1 m/s)
        vel_gain=0.16,  # firmware 0.6 default (odrivetool's documentation)
        vel_integrator_gain=0.32,  # firmware 0.6 default
        encoder_period=0.001,  # the user sets encoder_msg_rate_ms = 1
    ),
    bus=BusTiming(bitrate=1_000_000.0, drift_ppm=30.0),  # assumption: the S1's crystal class
    loop_rate=8000.0,  # assumption: the S1's control loop at 8 kHz as ODrive 3.x
    emulation_rate=4000.0,  # the PLL's 1000 rad/s at 4 kHz: pll_kp dt = 0.5 (the firmware refuses >= 1)
    scenario="geared",
    robot_config="configs/geared.toml",
    sources=MappingProxyType(
        {
            "motor.torque_constant": "8.27 / 270 KV (the D5065 270 KV's rating; odrivetool's formula)",
            "motor.torque_constant_true": "assumption: a 5 % error",
            "motor.current_lim": "assumption: 30 A, within the ODrive S1's rating",
            "motor.phase_resistance": "assumption: a D5065's typical calibration (~39 mohm, user reports)",
            "motor.phase_inductance": "assumption: a D5065's typical calibration (~20 uH)",
            "motor.pole_pairs": "D5065: 14 magnets, 7 pole pairs",
            "motor.current_control_bandwidth": "firmware default 1000 rad/s (motor.hpp)",
            "motor.vbus_voltage": "assumption: a 24 V battery",
            "motor.torque_lim": "firmware default: none",
            "motor.enable_torque_mode_vel_limit": "firmware default (controller.hpp)",
            "motor.cogging_torque": "assumption: about 1 % of the motor's 0.9 N m",
            "motor.cogging_periods": "lcm(12 slots, 14 magnets) of a 12N14P outrunner",
            "encoder.kind": "an incremental optical encoder (CUI AMT102 class)",
            "encoder.cpr": "2048 PPR x 4 = 8192, ODrive's default encoder.config.cpr",
            "encoder.bandwidth": "firmware default encoder.config.bandwidth = 1000 rad/s (encoder.hpp)",
            "saved.vel_limit": "assumption: what the user set (the default 2 turns/s would bind at 0.1 m/s)",
            "saved.vel_gain": "firmware 0.6 default 0.16 N m/(turn/s) (ODrive's 0.6 documentation)",
            "saved.vel_integrator_gain": "firmware 0.6 default 0.32 N m/turn (ODrive's 0.6 documentation)",
            "saved.encoder_period": "the user sets axis0.config.can.encoder_msg_rate_ms = 1 (default 10 ms)",
            "saved.heartbeat_period": "firmware default heartbeat_msg_rate_ms = 100",
            "bus.bitrate": "1 Mbit/s, the classical CAN maximum the S1 supports",
            "bus.drift_ppm": "assumption: the S1's crystal class, +-30 ppm",
            "bus.seed": "the drives' phases and drifts are drawn from it (a modelling choice)",
            "plant.coulomb_torque": "assumption: the gearbox's no-load loss and bearings, at the wheel",
            "plant.coulomb_width": "modelling choice: the tanh smoothing width of Coulomb friction",
            "plant.viscous": "assumption",
            "plant.rolling_resistance": "assumption: polyurethane on concrete",
            "plant.caster_x": "assumption: a caster 0.35 m ahead of the axle; its share of the weight from statics",
            "plant.caster_rolling_resistance": "assumption",
            "plant.scrub_torque": "assumption",
            "plant.mu": "assumption: polyurethane on concrete",
            "plant.J_w": "assumption: the rotor (~1.1e-4 kg m^2) through 10:1 (0.011) plus the wheel",
            "plant.J_motor": "assumption: the rotor (~1.1e-4 kg m^2) reflected through 10:1",
            "plant.backlash": "assumption: an economy planetary's ~30 arcmin at the output",
            "gear_efficiency": "assumption: a two-stage planetary, 0.95 per stage",
            "firmware_version": "ODrive S1 firmware 0.6.10",
            "loop_rate": "assumption: the S1's control loop at 8 kHz, as ODrive 3.x",
            "emulation_rate": (
                "decision D77: the PLL's 1000 rad/s at 4 kHz gives pll_kp dt = 0.5 (the firmware refuses >= 1)"
            ),
        }
    ),
)


def parameters(profile: HardwareProfile) -> dict[str, object]:
    """Every number of a profile by dotted name (``motor.current_lim``, ``plant.mu``, ``bus.bitrate``, ...): what
    the documentation's table lists with its source."""
    out: dict[str, object] = {}
    for group in ("motor", "encoder", "saved", "bus"):
        value = getattr(profile, group)
        if value is not None:
            for f in fields(value):
                out[f"{group}.{f.name}"] = getattr(value, f.name)
    for key, v in profile.plant.items():
        out[f"plant.{key}"] = v
    if not profile.ideal:
        for key in ("gear_efficiency", "firmware_version", "loop_rate", "emulation_rate"):
            out[key] = getattr(profile, key)
    return out


def markdown_table() -> str:
    """The table of docs/hardware-profiles.md: every parameter of every profile with its source."""
    rows = ["| profile | parameter | value | source |", "| --- | --- | --- | --- |"]
    for prof in PROFILES.values():
        for key, value in parameters(prof).items():
            shown = f"{value:.6g}" if isinstance(value, float) else str(value)
            rows.append(f"| {prof.name} | `{key}` | {shown} | {prof.sources.get(key, '')} |")
    return "\n".join(rows) + "\n"


#: Every profile by name.
PROFILES: Mapping[str, HardwareProfile] = MappingProxyType({p.name: p for p in (IDEAL, HOVERBOARD, GEARED)})


def add_profile_argument(parser: argparse.ArgumentParser) -> None:
    """``--profile NAME``, the one definition for every command that runs the emulated hardware."""
    parser.add_argument(
        "--profile",
        choices=tuple(PROFILES),
        default=None,
        help="the emulated robot's hardware (hil/profiles.py, docs/hardware-profiles.md): "
        + "; ".join(f"{p.name}: {p.description}" for p in PROFILES.values())
        + " (default: the scenario's profile key, else ideal)",
    )


#: Variants registered by :func:`variant` (tests and tools only: a profile with some of its truth changed).
_VARIANTS: dict[str, HardwareProfile] = {}


def variant(
    base: str,
    name: str,
    plant: Mapping[str, float | None] | None = None,
    motor: Mapping[str, object] | None = None,
    **changes: object,
) -> HardwareProfile:
    """Register and return the profile ``base`` with some of its truth changed, under ``name`` (which
    :func:`get_profile` then finds: a scenario runs it with ``dataclasses.replace(sc, profile=name)``).

    ``plant``: PlantRealism fields to set (None removes one: its default, i.e. off); ``motor``: MotorConfig fields;
    ``changes``: HardwareProfile fields (``gear_efficiency``, ``encoder``, ``saved``, ``bus``, ...). For ablation
    studies (tools/identify_profiles.py --ablate): the variant is nobody's hardware, and is not in :data:`PROFILES`
    (nor in the documentation's table). Registering a name again replaces the variant; a built-in name is refused.
    """
    if name in PROFILES:
        raise ConfigError(f"variant {name!r}: a built-in profile's name")
    prof = get_profile(base, "variant base")
    new_plant = dict(prof.plant)
    for key, value in (plant or {}).items():
        if value is None:
            new_plant.pop(key, None)
        else:
            new_plant[key] = value
    fields_changed: dict[str, object] = dict(changes)
    if motor:
        if prof.motor is None:
            raise ConfigError(f"variant {name!r}: profile {base!r} has no motor model to change")
        fields_changed["motor"] = replace(prof.motor, **motor)  # type: ignore[arg-type]
    out = replace(prof, name=name, plant=MappingProxyType(new_plant), **fields_changed)  # type: ignore[arg-type]
    _VARIANTS[name] = out
    return out


def get_profile(name: str, where: str = "profile") -> HardwareProfile:
    """The profile called ``name`` (or a registered :func:`variant`); a :class:`~wmr_rt.config.loader.ConfigError`
    naming ``where`` and the choices."""
    try:
        return PROFILES[name]
    except (KeyError, TypeError):
        pass
    if isinstance(name, str) and name in _VARIANTS:
        return _VARIANTS[name]
    raise ConfigError(f"{where}: no such hardware profile {name!r} (one of: {', '.join(PROFILES)})") from None


if __name__ == "__main__":  # python -m hil.profiles: the table of docs/hardware-profiles.md
    print(markdown_table(), end="")
