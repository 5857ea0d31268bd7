"""Campaign specs: which scenarios, which controllers, how many seeds, in one TOML file, and the runs they plan.

A spec (``hil/campaigns/*.toml``)::

    name = "paper-comparison"      # default: the file's stem
    seed = 17                      # the campaign seed (0 .. 2**64 - 1; default 0)
    seeds = 1                      # runs per scenario x controller (a scenario may set its own)
    runner = "lockstep"            # or "offline" (the command line's --runner wins)
    duration = 160.0               # robot time of every run [s] (default: each scenario file's [sim] duration)
    base = "paper-multi"           # the scenario file of a controller that names none
    profile = "hoverboard"         # the hardware profile of every run (hil.profiles; default: each file's own)
    overrides = { controller = { odometry = { align = true } } }   # every run's (under the two below)

    [metrics]                      # the windows of the metrics (hil.campaign.metrics)
    early = 5.0                    # |h~| over 0 .. early
    late = 20.0                    # |h~| from late to the end

    [[controllers]]                # a controller: a scenario file, and/or overrides of its tables
    name = "paper-multi"
    scenario = "paper-multi"       # a shipped scenario or a TOML file (relative to this spec)
    profile = "geared"             # this controller's runs on another hardware profile (the spec's wins otherwise)
    [controllers.overrides]        # merged key by key into the scenario file's tables
    controller.switching.T_min = 0.01

    [[scenarios]]                  # what the robot meets: overrides, faults, random draws
    name = "payload-step"
    seeds = 1                      # runs per controller (default: the spec's)
    duration = 80.0
    torque_limit = 10.0            # both drives' limit [N m at the motor], the robot's and the drives' own
    step_at = 30.0                 # the "after the step" window (default: the first payload or floor fault's start)
    overrides = { trajectory = { kind = "circle", x_c = 0.0, y_c = 0.0, radius = 2.0, omega = 0.2 } }
    [[scenarios.faults]]           # hil.faults kinds; a fault without its own seed takes the run's
    kind = "payload"
    start = 30.0
    [scenarios.random]             # drawn per seed, uniform in [lo, hi]
    payload = [0.0, 0.5]           # added chassis mass, a fraction of m_c (I_c scales with it)
    start_x = [-0.5, 0.5]          # offsets of Pa's start [m]
    start_y = [-0.5, 0.5]
    start_heading_deg = [-20.0, 20.0]

``controllers`` may also be plain names (``controllers = ["paper-single", "paper-multi"]``: each a shipped
scenario or file). A run is a controller's scenario file with the spec's top-level ``overrides`` (every run's: one
line for "every controller with time-aligned odometry"), then the controller's, then the scenario's; a key the
controller and the scenario both set is refused, a key of the top-level ``overrides`` either sets wins (e.g. one
controller ``align = false`` for the unaligned baseline). A ``[trajectory]`` override of another ``kind`` replaces
the table whole. The hardware profile of a run: the command line's ``--profile``, else its controller's
``profile``, else the spec's, else the scenario file's own ``profile`` key (a profile with a file whose
``[emulator]`` has its own encoder is refused).

Seeding: every run of scenario S with seed index k draws from ``SeedSequence(seed, spawn_key=(crc32(S), k))``
whatever the controller, so controllers meet the same payloads and start offsets (a paired comparison), and the
same run draws the same numbers wherever it runs. Errors are one line naming the file and the key
(:class:`~wmr_rt.config.loader.ConfigError`: exit status 2).
"""

from __future__ import annotations

import copy
import math
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from hil.faults import SEED_MAX, FaultSpec, fault_from_table
from hil.profiles import get_profile
from hil.scenario import Scenario, load_scenario_data, resolve, scenario_dir, scenario_from_dict, with_profile
from hil.simulator import check_record_size
from wmr_rt.config.controller import EMULATED_WHEELS, MAX_MOTOR_TORQUE, VELOCITY_LOOP_KINDS
from wmr_rt.config.loader import ConfigError, build, quantity, read_toml
from wmr_rt.config.names import file_name_problem, shown

RUNNERS = ("lockstep", "offline")
#: The fault kinds the offline runner can emulate (the others act on the bus, which it does not have).
OFFLINE_FAULTS = ("payload", "saturation")
#: The tables of a scenario file that overrides may change.
OVERRIDABLE = ("robot", "plant", "controller", "trajectory", "initial", "sim", "wheels")
MAX_SEEDS = 100_000
#: The most runs one campaign may plan (scenarios x controllers x seeds): a day of lockstep runs or so.
MAX_RUNS = 100_000
_TOP = (
    "name",
    "description",
    "seed",
    "seeds",
    "runner",
    "duration",
    "base",
    "profile",
    "metrics",
    "overrides",
    "controllers",
    "scenarios",
)
_CONTROLLER_KEYS = ("name", "description", "scenario", "profile", "overrides")
_SCENARIO_KEYS = (
    "name",
    "description",
    "seeds",
    "duration",
    "torque_limit",
    "step_at",
    "overrides",
    "faults",
    "random",
)
#: The random draws, in the order they are drawn.
DRAWS = ("payload", "start_x", "start_y", "start_heading_deg")


@dataclass(frozen=True)
class _Settings:
    name: str = ""
    description: str = ""
    seed: int = field(default=0, metadata=quantity("", 0, SEED_MAX))
    seeds: int = field(default=1, metadata=quantity("runs per scenario x controller", 1, MAX_SEEDS))
    runner: str = "lockstep"
    duration: float = field(default=0.0, metadata=quantity("s (0: each scenario file's)", 0.0, 1e5))
    base: str = ""
    profile: str = ""

    def validate(self, where: str) -> None:
        if self.profile:
            get_profile(self.profile, f"{where} profile")
        bad = file_name_problem(self.name) if self.name else ""
        if bad:  # the name is the default CSV's: out/campaigns/NAME.csv
            raise ConfigError(f"{where} name: {shown(self.name)} {bad} (it names out/campaigns/NAME.csv)")
        if self.runner not in RUNNERS:
            raise ConfigError(f"{where} runner: expected one of {', '.join(RUNNERS)}, got {self.runner!r}")


@dataclass(frozen=True)
class Windows:
    """The ``[metrics]`` table: the windows of the |h~| metrics [s]."""

    early: float = field(default=5.0, metadata=quantity("s", 0.0, 1e5, lo_open=True))
    late: float = field(default=20.0, metadata=quantity("s", 0.0, 1e5))


@dataclass(frozen=True)
class RandomRanges:
    """A scenario's ``[scenarios.random]`` table: each draw's [lo, hi] (empty: not drawn)."""

    payload: tuple[float, ...] = field(default=(), metadata=quantity("fraction of m_c", -0.9, 10.0))
    start_x: tuple[float, ...] = field(default=(), metadata=quantity("m", -100.0, 100.0))
    start_y: tuple[float, ...] = field(default=(), metadata=quantity("m", -100.0, 100.0))
    start_heading_deg: tuple[float, ...] = field(default=(), metadata=quantity("deg", -180.0, 180.0))

    def validate(self, where: str) -> None:
        for name in DRAWS:
            r = getattr(self, name)
            if r and (len(r) != 2 or not r[0] <= r[1]):
                raise ConfigError(f"{where} {name}: expected [lo, hi] with lo <= hi, got {list(r)}")

    def any(self) -> bool:
        return any(getattr(self, n) for n in DRAWS)


@dataclass(frozen=True)
class _ScenarioScalars:
    name: str
    description: str = ""
    seeds: int = field(default=0, metadata=quantity("runs per controller (0: the spec's)", 0, MAX_SEEDS))
    duration: float = field(default=0.0, metadata=quantity("s (0: the spec's)", 0.0, 1e5))
    torque_limit: float = field(
        default=0.0, metadata=quantity("N m at the motor (0: the file's)", 0.0, MAX_MOTOR_TORQUE)
    )
    step_at: float = field(
        default=-1.0, metadata=quantity("s (-1: the first payload or floor fault's start)", -1.0, 1e5)
    )


@dataclass(frozen=True)
class ControllerEntry:
    """One controller of the campaign: a scenario file and overrides of its tables."""

    name: str
    path: str  # the scenario file (resolved)
    overrides: dict[str, Any] = field(default_factory=dict, hash=False)
    description: str = ""
    profile: str = ""  # the hardware profile of its runs ("": the spec's, else the scenario file's)


@dataclass(frozen=True)
class ScenarioEntry:
    """One scenario of the campaign: what every controller meets."""

    name: str
    seeds: int
    duration: float  # 0: the spec's, then the file's
    torque_limit: float  # 0: the file's
    step_at: float  # NaN: no step window
    overrides: dict[str, Any] = field(default_factory=dict, hash=False)
    faults: tuple[tuple[FaultSpec, bool], ...] = ()  # (fault, whether it names its own seed)
    random: RandomRanges = field(default_factory=RandomRanges)
    description: str = ""


@dataclass(frozen=True)
class CampaignSpec:
    """A validated campaign spec."""

    name: str
    description: str
    source: str
    seed: int
    runner: str
    duration: float  # 0: each scenario file's
    windows: Windows
    controllers: tuple[ControllerEntry, ...]
    scenarios: tuple[ScenarioEntry, ...]
    profile: str = ""  # the hardware profile of every run ("": each controller's, else its scenario file's)
    overrides: dict[str, Any] = field(default_factory=dict, hash=False)  # every run's (a controller's, scenario's win)


@dataclass(frozen=True)
class RunSpec:
    """One run, ready to execute anywhere (plain data: it pickles to a process pool or a Dask worker)."""

    index: int
    scenario: str
    controller: str
    seed_index: int
    seed: int  # the run's 64-bit seed (its faults' unless they name their own)
    runner: str
    source: str  # the scenario file (relative paths inside it resolve from there)
    data: dict[str, Any] = field(hash=False)  # the scenario's tables, merged and drawn
    faults: tuple[FaultSpec, ...]
    duration: float  # robot time [s]
    draws: dict[str, float] = field(hash=False)  # DRAWS -> the value drawn (NaN: not drawn)
    windows: Windows
    step_at: float  # [s] the step window's start (NaN: none)

    def scenario_object(self) -> Scenario:
        """The validated scenario of this run."""
        return scenario_from_dict(copy.deepcopy(self.data), self.source)


def _table(value: Any, where: str) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise ConfigError(f"{where}: expected a table, got {type(value).__name__} {value!r}")
    return value


def _unknown(table: Mapping[str, Any], allowed: Sequence[str], where: str) -> None:
    for key in table:
        if key not in allowed:
            raise ConfigError(f"{where} unknown key {key!r} (expected one of: {', '.join(allowed)})")


def _resolve_scenario(name: str, spec_dir: Path, where: str) -> str:
    shipped = scenario_dir() / f"{name}.toml"
    if shipped.is_file():
        return str(shipped)
    local = spec_dir / name
    if local.is_file():
        return str(local.absolute())
    try:
        return str(resolve(name).absolute())
    except ConfigError as exc:
        raise ConfigError(f"{where} scenario: {exc}") from None


def _overrides(value: Any, where: str) -> dict[str, Any]:
    table = _table(value, f"{where} overrides")
    for key, sub in table.items():
        if key not in OVERRIDABLE:
            raise ConfigError(f"{where} overrides: unknown table {key!r} (expected one of: {', '.join(OVERRIDABLE)})")
        _table(sub, f"{where} overrides.{key}")
    return copy.deepcopy(table)


def _leaves(table: Mapping[str, Any], prefix: str = "") -> set[str]:
    out: set[str] = set()
    for key, value in table.items():
        path = f"{prefix}{key}"
        if isinstance(value, dict) and value:
            out |= _leaves(value, path + ".")
        else:
            out.add(path)
    return out


def merge(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` with ``over`` merged into it key by key (a fresh copy); a ``trajectory`` of another ``kind``
    replaces the base's whole."""
    out = copy.deepcopy(dict(base))
    for key, value in over.items():
        old = out.get(key)
        if key == "trajectory" and isinstance(old, dict) and "kind" in value and value["kind"] != old.get("kind"):
            out[key] = copy.deepcopy(value)
        elif isinstance(value, dict) and isinstance(old, dict):
            out[key] = merge(old, value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def _controller(item: Any, i: int, settings: _Settings, spec_dir: Path, source: str) -> ControllerEntry:
    if isinstance(item, str):
        item = {"name": item, "scenario": item}
    where = f"{source}: [controllers[{i}]]"
    table = _table(item, where)
    _unknown(table, _CONTROLLER_KEYS, where)
    name = table.get("name")
    if not isinstance(name, str) or not name.strip():
        raise ConfigError(f"{where} name: expected a non-empty string, got {name!r}")
    where = f"{source}: [controllers.{name}]"
    scen = table.get("scenario", settings.base)
    if not isinstance(scen, str) or not scen:
        raise ConfigError(f"{where} scenario: expected a scenario name or file (or a top-level base), got {scen!r}")
    desc = table.get("description", "")
    if not isinstance(desc, str):
        raise ConfigError(f"{where} description: expected a string, got {desc!r}")
    over = _overrides(table.get("overrides", {}), where)
    profile = table.get("profile", "")
    if not isinstance(profile, str):
        raise ConfigError(f"{where} profile: expected a hardware profile's name, got {profile!r}")
    if profile:
        get_profile(profile, f"{where} profile")
    return ControllerEntry(name, _resolve_scenario(scen, spec_dir, where), over, desc, profile)


def _scenario(item: Any, i: int, settings: _Settings, source: str) -> ScenarioEntry:
    where = f"{source}: [scenarios[{i}]]"
    table = _table(item, where)
    _unknown(table, _SCENARIO_KEYS, where)
    name = table.get("name")
    if not isinstance(name, str) or not name.strip():
        raise ConfigError(f"{where} name: expected a non-empty string, got {name!r}")
    label = f"scenarios.{name}"
    where = f"{source}: [{label}]"
    scalars = build(
        _ScenarioScalars, {k: v for k, v in table.items() if k in _ScenarioScalars.__dataclass_fields__}, source, label
    )
    over = _overrides(table.get("overrides", {}), where)
    items = table.get("faults", [])
    if not isinstance(items, list):
        raise ConfigError(f"{where} faults: expected an array of tables ([[scenarios.faults]])")
    faults = []
    for k, f in enumerate(items):
        spec = fault_from_table(f, f"{source}: [{label}]", k)
        faults.append((spec, "seed" in f))
    _check_overlaps([f for f, _ in faults], where)
    rnd = build(RandomRanges, _table(table.get("random", {}), f"{where} random"), source, f"{label}.random")
    step = scalars.step_at
    if step < 0.0:
        starts = [f.start for f, _ in faults if f.kind in ("payload", "floor") and f.start > 0.0]
        step = min(starts) if starts else math.nan
    return ScenarioEntry(
        name=name,
        seeds=scalars.seeds or settings.seeds,
        duration=scalars.duration,
        torque_limit=scalars.torque_limit,
        step_at=step,
        overrides=over,
        faults=tuple(faults),
        random=rnd,
        description=scalars.description,
    )


def _check_overlaps(faults: Sequence[FaultSpec], where: str) -> None:
    """Refuse two payload (or two floor, or two saturation) faults on the same drives at once: the emulator
    restores the original value when the first ends, which is not what such a spec means (and not what the
    offline runner would do)."""
    for i, a in enumerate(faults):
        for j in range(i):
            b = faults[j]
            if a.kind != b.kind or a.kind not in (*OFFLINE_FAULTS, "floor"):
                continue
            nodes_meet = a.kind in ("payload", "floor") or -1 in (a.node, b.node) or a.node == b.node
            if nodes_meet and a.start < b.end and b.start < a.end:
                raise ConfigError(f"{where} faults[{i}]: overlaps faults[{j}] of the same kind ({a.kind}) in time")


def spec_from_dict(data: Mapping[str, Any], source: str) -> CampaignSpec:
    """Validate a parsed spec (``source``: its file, for messages and relative scenario paths)."""
    _unknown(data, _TOP, f"{source}:")
    settings = build(_Settings, {k: v for k, v in data.items() if k in _Settings.__dataclass_fields__}, source, "")
    windows = build(Windows, _table(data.get("metrics", {}), f"{source}: [metrics]"), source, "metrics")
    spec_dir = Path(source).parent
    over = _overrides(data.get("overrides", {}), f"{source}:")
    ctrl_items = data.get("controllers")
    if not isinstance(ctrl_items, list) or not ctrl_items:
        raise ConfigError(f"{source}: controllers: expected a non-empty array ([[controllers]] or a list of names)")
    scen_items = data.get("scenarios")
    if not isinstance(scen_items, list) or not scen_items:
        raise ConfigError(f"{source}: scenarios: expected a non-empty array of tables ([[scenarios]])")
    controllers = tuple(_controller(c, i, settings, spec_dir, source) for i, c in enumerate(ctrl_items))
    scenarios = tuple(_scenario(s, i, settings, source) for i, s in enumerate(scen_items))
    for what, names in (("controllers", [c.name for c in controllers]), ("scenarios", [s.name for s in scenarios])):
        dup = next((n for k, n in enumerate(names) if n in names[:k]), None)
        if dup is not None:
            raise ConfigError(f"{source}: [{what}.{dup}] name: given twice")
    total = sum(s.seeds for s in scenarios) * len(controllers)
    if total > MAX_RUNS:
        raise ConfigError(
            f"{source}: seeds: {len(scenarios)} scenarios x {len(controllers)} controllers with their seeds make"
            f" {total} runs, at most {MAX_RUNS} (fewer seeds, or split the campaign)"
        )
    keys = [_scenario_key(s.name) for s in scenarios]
    if len(set(keys)) != len(keys):  # pragma: no cover - a crc32 collision between two names
        raise ConfigError(f"{source}: scenarios: two names share a seed key (crc32): rename one")
    for s in scenarios:
        for c in controllers:
            both = _leaves(s.overrides) & _leaves(c.overrides)
            if both:
                key = sorted(both)[0]
                raise ConfigError(
                    f"{source}: [scenarios.{s.name}] overrides.{key}: also set by controllers.{c.name} "
                    "(a run takes one)"
                )
    return CampaignSpec(
        name=settings.name or Path(source).stem,
        description=settings.description,
        source=source,
        seed=settings.seed,
        runner=settings.runner,
        duration=settings.duration,
        windows=windows,
        controllers=controllers,
        scenarios=scenarios,
        profile=settings.profile,
        overrides=over,
    )


def load_spec(path: str | Path) -> CampaignSpec:
    """Read and validate a spec file."""
    return spec_from_dict(read_toml(path), str(path))


def _scenario_key(name: str) -> int:
    return zlib.crc32(name.encode("utf-8"))


def seed_sequence(campaign_seed: int, scenario: str, seed_index: int) -> np.random.SeedSequence:
    """The SeedSequence of seed index ``seed_index`` of ``scenario``: spawned from the campaign seed by the
    scenario's name and the index (the same for every controller)."""
    return np.random.SeedSequence(campaign_seed, spawn_key=(_scenario_key(scenario), seed_index))


def draw(ranges: RandomRanges, ss: np.random.SeedSequence) -> tuple[dict[str, float], int]:
    """The random draws of one seed (NaN where the range is not given) and the run's 64-bit seed."""
    world, run = ss.spawn(2)
    rng = np.random.default_rng(world)
    out: dict[str, float] = {}
    for name in DRAWS:
        r = getattr(ranges, name)
        out[name] = float(rng.uniform(r[0], r[1])) if r else math.nan
    return out, int(run.generate_state(1, np.uint64)[0])


def apply_draws(data: dict[str, Any], draws: Mapping[str, float]) -> None:
    """Apply the draws to a scenario's tables in place: the payload scales the chassis' mass and inertia
    (``m_c``, ``I_c``) by 1 + payload; the offsets move the start pose of Pa."""
    p = draws.get("payload", math.nan)
    if not math.isnan(p):
        plant = data["plant"]
        for key in ("m_c", "I_c"):
            if isinstance(plant.get(key), int | float) and not isinstance(plant.get(key), bool):
                plant[key] = plant[key] * (1.0 + p)
    init = data["initial"]
    for name, key in (("start_x", "x"), ("start_y", "y")):
        d = draws.get(name, math.nan)
        if not math.isnan(d) and isinstance(init.get(key), int | float):
            init[key] = init[key] + d
    dh = draws.get("start_heading_deg", math.nan)
    if not math.isnan(dh):
        if isinstance(init.get("phi"), int | float):
            init["phi"] = init["phi"] + math.radians(dh)
        elif isinstance(init.get("phi_deg"), int | float):
            init["phi_deg"] = init["phi_deg"] + dh


def _with_torque_limit(data: dict[str, Any], limit: float) -> None:
    wheels = data.get("wheels")
    base = copy.deepcopy(wheels) if isinstance(wheels, dict) else asdict(EMULATED_WHEELS)
    for side in ("right", "left"):
        if isinstance(base.get(side), dict):
            base[side]["torque_limit"] = limit
    data["wheels"] = base


def plan(
    spec: CampaignSpec, runner: str | None = None, duration: float | None = None, profile: str | None = None
) -> list[RunSpec]:
    """Every run of the campaign, in order (scenario, then controller, then seed index), each validated: a spec
    whose run would not load is refused before any runs (one line naming the run and the key). ``profile``: the
    hardware profile of every run (``--profile``; None: the controller's, the spec's or the file's own)."""
    if profile is not None:
        get_profile(profile, "--profile")
    runner = runner or spec.runner
    if runner not in RUNNERS:
        raise ConfigError(f"runner: expected one of {', '.join(RUNNERS)}, got {runner!r}")
    runs: list[RunSpec] = []
    files: dict[str, dict[str, Any]] = {}
    for s in spec.scenarios:
        if runner == "offline":
            for k, (f, _) in enumerate(s.faults):
                if f.kind not in OFFLINE_FAULTS:
                    acts = "changes the emulator's realistic plant" if f.kind == "floor" else "acts on the bus"
                    raise ConfigError(
                        f"{spec.source}: [scenarios.{s.name}] faults[{k}] kind: {f.kind!r} {acts}: the "
                        f"offline runner emulates only {', '.join(OFFLINE_FAULTS)} (use the lockstep runner)"
                    )
        seeds = [draw(s.random, seed_sequence(spec.seed, s.name, k)) for k in range(s.seeds)]
        for c in spec.controllers:
            if c.path not in files:
                files[c.path] = load_scenario_data(c.path)  # with its robot_config's tables
            where = f"{spec.source}: run {s.name} x {c.name}"
            merged = merge(merge(merge(files[c.path], spec.overrides), c.overrides), s.overrides)
            if s.torque_limit > 0.0:
                _with_torque_limit(merged, s.torque_limit)
            for k, (draws, run_seed) in enumerate(seeds):
                data = copy.deepcopy(merged)
                try:
                    apply_draws(data, draws)
                except (KeyError, TypeError) as exc:
                    raise ConfigError(f"{where}: the scenario file has no table for a random draw ({exc})") from None
                prof = profile or c.profile or spec.profile or None
                try:
                    sc = with_profile(scenario_from_dict(copy.deepcopy(data), c.path), prof)
                except ConfigError as exc:
                    raise ConfigError(f"{where} (seed {k}): {exc}") from None
                data["profile"] = sc.profile
                T = duration or s.duration or spec.duration or sc.sim.duration
                if k == 0:
                    check_record_size(sc, T, where)
                    kind = getattr(sc.controller, "kind", "adaptive")
                    if runner == "offline" and kind in VELOCITY_LOOP_KINDS:
                        raise ConfigError(
                            f'{where}: [controller] kind = "{kind}" commands the drives\' velocity loops, which '
                            "the offline simulator does not have: use the lockstep runner"
                        )
                faults = tuple(f if own else replace(f, seed=run_seed) for f, own in s.faults)
                runs.append(
                    RunSpec(
                        index=len(runs),
                        scenario=s.name,
                        controller=c.name,
                        seed_index=k,
                        seed=run_seed,
                        runner=runner,
                        source=c.path,
                        data=data,
                        faults=faults,
                        duration=T,
                        draws=draws,
                        windows=spec.windows,
                        step_at=s.step_at,
                    )
                )
    return runs
