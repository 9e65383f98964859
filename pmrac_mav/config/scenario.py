"""Scenario files (INTERFACES §3): everything needed to reproduce one run.

A scenario TOML file holds the vehicle (a path relative to the scenario file,
or an inline table), an optional controller-gains file, the initial state, the
reference trajectory, the duration, physics and controller rates, sensor
settings, the RNG seed, crash limits and a timeline of events (rotor
efficiency, motor off/on, wind, gusts, payload). The same timeline is the
"fault/wind test profile" that ``pmrac-mav profile play`` sends live.

Layout (every key is validated; unknown keys are errors)::

    name = "..."                 # default: the file name without .toml
    description = "..."
    duration_s = 60.0
    seed = 1
    physics_rate_hz = 1000.0
    vehicle = "../vehicles/px4_sih_quadx.toml"   # or [vehicle] with VehicleConfig keys
    controller = "../controllers/default.toml"   # optional
    [controller_rates]  inner_hz = 500.0, outer_hz = 100.0
    [initial]           position_ned_m, velocity_ned_m_s, yaw_deg, on_ground
    [reference]         kind = "hover" | "step" | "waypoints" | "figure8" | "circle", ...
    [sensors]           SensorsConfig
    [crash]             max_tilt_deg, max_pos_err_m, max_touchdown_speed_m_s
    [[events]]          t_s, type = "rotor" | "motor_off" | "motor_on" | "wind" | "gust" | "payload", ...

Timing: event times are absolute scenario times. Reference times (waypoint
``time_s``, ``step_t_s``) count from the start of the reference proper, which
is t = 0 unless the vehicle starts on the ground, in which case a take-off
climb of ``reference.takeoff_s`` comes first.

Events are sorted stably by ``t_s`` (events at the same time keep their file
order); error messages use the index in the file, 0-based like every TOML
array in error keys (``events[0]`` is the first ``[[events]]`` table).

Semantics of the timeline (implemented by :mod:`pmrac_mav.model.timeline`,
which the simulator and the profile player share):

- ``rotor``: the motor's efficiency lambda_i goes to ``efficiency``, linearly
  over ``ramp_s`` (0 = at once) from the value it has at ``t_s``.
- ``motor_off`` / ``motor_on``: lambda_i = 0 while off; ``motor_on`` restores
  the efficiency the rotor events define (off is a mask, not a value).
- ``wind``: replaces the current wind: mean vector (ramped linearly over
  ``ramp_s`` from the current mean), turbulence intensity and time constant
  (switched at ``t_s``). ``speed_m_s`` + ``from_deg`` follow the
  meteorological convention (and ArduPilot's ``SIM_WIND_DIR``): the direction
  the wind blows FROM, so ``from_deg = 270`` blows towards East (+E).
- ``gust``: a discrete (1 - cos) gust added on top of the wind:
  ``w = A/2 (1 - cos(2 pi (t - t_s) / duration_s))`` for ``t_s <= t <= t_s + duration_s``.
- ``payload``: a payload of ``mass_kg`` (and extra principal inertia) is
  attached from ``t_s`` on, replacing any earlier payload (``mass_kg = 0``
  releases it). Vehicle mass = vehicle.mass_kg + payload.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from ..model.wind import wind_from_speed_dir
from .schema import ConfigError, build, describe, load_toml, param
from .sensors import SensorsConfig
from .vehicle import VehicleConfig, load_vehicle

GROUND_D_M = 0.0
"""Down coordinate of the ground plane (DESIGN §3: the vehicle rests on z = 0)."""

_POS_LIM_M = 10000.0
_RATE_TOL = 1e-6


def _position(doc: str):
    """A position NED (m) within ±10 km."""
    return param(unit="m", lo=-_POS_LIM_M, hi=_POS_LIM_M, shape=3, doc=doc)


def _angle(doc: str):
    """An angle in degrees, default 0, within ±360."""
    return param(0.0, unit="deg", lo=-360.0, hi=360.0, doc=doc)


def _smooth_start():
    """The ramp of a periodic reference's phase rate."""
    return param(4.0, unit="s", lo=0.0, hi=600.0, doc="smooth start: phase rate blends from 0 to 2 pi/period_s")


def _k(prefix: str, name: str) -> str:
    return f"{prefix}.{name}" if prefix else name


def _check_above_ground(file, key: str, pos_ned) -> None:
    if pos_ned[2] > GROUND_D_M:
        raise ConfigError(file, key, f"Down component {pos_ned[2]:g} m is below the ground plane "
                                     f"(allowed <= {GROUND_D_M:g} m; NED, altitude 2 m is -2)")


# --------------------------------------------------------------------------- plain sections
@dataclass(frozen=True, kw_only=True)
class ControllerRatesConfig:
    """Loop rates of the companion controller (checked against the physics rate)."""

    inner_hz: float = param(500.0, unit="Hz", lo=50.0, hi=10000.0,
                            doc="attitude + rate loop; must be physics_rate_hz / n, n integer")
    outer_hz: float = param(100.0, unit="Hz", lo=1.0, hi=10000.0,
                            doc="position loop; <= inner_hz and physics_rate_hz / n, n integer")


@dataclass(frozen=True, kw_only=True)
class InitialConfig:
    """Initial state: resting on the ground, or flying (hover) at the position."""

    position_ned_m: tuple[float, ...] = _position("initial position NED (Down = 0 on the ground)")
    velocity_ned_m_s: tuple[float, ...] = param((0.0, 0.0, 0.0), unit="m/s", lo=-50.0, hi=50.0,
                                                shape=3, doc="initial velocity NED (0 on the ground)")
    yaw_deg: float = _angle("initial heading")
    on_ground: bool = param(False, doc="true: start landed, motors idle; false: start in hover "
                                       "(thrust = weight) at position_ned_m")

    def validate(self, file=None, prefix=""):
        key = _k(prefix, "position_ned_m")
        if self.on_ground:
            if abs(self.position_ned_m[2] - GROUND_D_M) > 1e-9:
                raise ConfigError(file, key, f"on_ground = true needs Down = {GROUND_D_M:g} m "
                                             f"(the ground plane), got {self.position_ned_m[2]:g}")
            if any(v != 0.0 for v in self.velocity_ned_m_s):
                raise ConfigError(file, _k(prefix, "velocity_ned_m_s"),
                                  "on_ground = true needs zero initial velocity")
        else:
            _check_above_ground(file, key, self.position_ned_m)


@dataclass(frozen=True, kw_only=True)
class CrashConfig:
    """When a run counts as crashed (DESIGN §3); reported, never raised."""

    max_tilt_deg: float = param(80.0, unit="deg", lo=5.0, hi=180.0, doc="tilt limit")
    max_pos_err_m: float = param(5.0, unit="m", lo=0.1, hi=1000.0,
                                 doc="limit on |position - reference|")
    max_touchdown_speed_m_s: float = param(2.0, unit="m/s", lo=0.1, hi=50.0,
                                           doc="downward speed at ground contact above which it is a crash")


# --------------------------------------------------------------------------- references
@dataclass(frozen=True, kw_only=True)
class ReferenceBase:
    kind: ClassVar[str] = ""
    above_ground: ClassVar[tuple[str, ...]] = ()
    """The position fields (NED) that must not be below the ground."""
    takeoff_s: float = param(4.0, unit="s", lo=0.5, hi=120.0,
                             doc="only if initial.on_ground: minimum-jerk climb to the reference "
                                 "start; reference times then count from its end")

    def validate(self, file=None, prefix=""):
        for name in self.above_ground:
            _check_above_ground(file, _k(prefix, name), getattr(self, name))


@dataclass(frozen=True, kw_only=True)
class HoverReference(ReferenceBase):
    """Hold a point."""

    kind: ClassVar[str] = "hover"
    above_ground: ClassVar[tuple[str, ...]] = ("position_ned_m",)
    position_ned_m: tuple[float, ...] = _position("hover point NED")
    yaw_deg: float = _angle("heading")


@dataclass(frozen=True, kw_only=True)
class StepReference(ReferenceBase):
    """Hold a point, then jump by ``step_ned_m`` at ``step_t_s`` (no feed-forward)."""

    kind: ClassVar[str] = "step"
    position_ned_m: tuple[float, ...] = _position("point before the step, NED")
    step_ned_m: tuple[float, ...] = param(unit="m", lo=-100.0, hi=100.0, shape=3,
                                          doc="step added at step_t_s, NED")
    step_t_s: float = param(unit="s", lo=0.0, hi=3600.0, doc="time of the step")
    yaw_deg: float = _angle("heading")

    def validate(self, file=None, prefix=""):
        _check_above_ground(file, _k(prefix, "position_ned_m"), self.position_ned_m)
        after = [p + d for p, d in zip(self.position_ned_m, self.step_ned_m)]
        _check_above_ground(file, _k(prefix, "step_ned_m"), after)


@dataclass(frozen=True, kw_only=True)
class WaypointConfig:
    position_ned_m: tuple[float, ...] = _position("waypoint NED")
    yaw_deg: float = _angle("heading at the waypoint")
    time_s: float = param(unit="s", lo=0.0, hi=3600.0, doc="arrival time (strictly increasing)")

    def validate(self, file=None, prefix=""):
        _check_above_ground(file, _k(prefix, "position_ned_m"), self.position_ned_m)


@dataclass(frozen=True, kw_only=True)
class WaypointsReference(ReferenceBase):
    """Minimum-jerk (quintic) segments, at rest at each waypoint."""

    kind: ClassVar[str] = "waypoints"
    waypoints: tuple[WaypointConfig, ...] = param(doc="[[reference.waypoints]] tables")

    def validate(self, file=None, prefix=""):
        if not 1 <= len(self.waypoints) <= 10000:
            raise ConfigError(file, _k(prefix, "waypoints"),
                              f"expected 1 to 10000 waypoints, got {len(self.waypoints)}")
        for i in range(1, len(self.waypoints)):
            a, b = self.waypoints[i - 1].time_s, self.waypoints[i].time_s
            if not b > a:
                raise ConfigError(file, f"{_k(prefix, 'waypoints')}[{i}].time_s",
                                  f"waypoint times must be strictly increasing: {b:g} s "
                                  f"after {a:g} s (allowed > {a:g} s)")


@dataclass(frozen=True, kw_only=True)
class Figure8Reference(ReferenceBase):
    """Lemniscate of Gerono: x = A sin(phi), y = (A/2) sin(2 phi), with a smooth start."""

    kind: ClassVar[str] = "figure8"
    above_ground: ClassVar[tuple[str, ...]] = ("center_ned_m",)
    center_ned_m: tuple[float, ...] = _position("centre (crossing point) NED; Down = -altitude")
    amplitude_m: float = param(unit="m", lo=0.05, hi=100.0,
                               doc="half length of the long axis (the width is half of it)")
    period_s: float = param(unit="s", lo=1.0, hi=3600.0, doc="time for one full figure eight")
    ramp_s: float = _smooth_start()
    heading_deg: float = _angle("direction of the long axis (0 = North, 90 = East)")
    yaw_deg: float = _angle("constant heading")


@dataclass(frozen=True, kw_only=True)
class CircleReference(ReferenceBase):
    """Horizontal circle at constant Down, with a smooth start."""

    kind: ClassVar[str] = "circle"
    above_ground: ClassVar[tuple[str, ...]] = ("center_ned_m",)
    center_ned_m: tuple[float, ...] = _position("centre NED; Down = -altitude")
    radius_m: float = param(unit="m", lo=0.05, hi=1000.0, doc="radius")
    period_s: float = param(unit="s", lo=1.0, hi=3600.0, doc="time for one lap")
    ramp_s: float = _smooth_start()
    start_angle_deg: float = _angle("bearing of the start point from the centre (0 = North)")
    clockwise: bool = param(True, doc="seen from above (North towards East)")
    yaw_deg: float = _angle("constant heading")


REFERENCE_KINDS: dict[str, type] = {
    c.kind: c for c in (HoverReference, StepReference, WaypointsReference,
                        Figure8Reference, CircleReference)
}
ReferenceConfig = HoverReference | StepReference | WaypointsReference | Figure8Reference | CircleReference


# --------------------------------------------------------------------------- events
_MAX_T_S = 3600.0


@dataclass(frozen=True, kw_only=True)
class Event:
    """One timeline entry; ``type`` names the subclass."""

    type: ClassVar[str] = ""
    t_s: float = param(unit="s", lo=0.0, hi=_MAX_T_S, doc="time of the event, in [0, duration_s]")


@dataclass(frozen=True, kw_only=True)
class _MotorEvent(Event):
    """An event about one rotor, numbered as PX4 numbers the quad-X motors."""

    motor: int = param(unit="", lo=1, hi=4, doc="rotor number, PX4 quad-X, 1-based")

    @property
    def index(self) -> int:
        """0-based rotor index."""
        return self.motor - 1


@dataclass(frozen=True, kw_only=True)
class RotorEvent(_MotorEvent):
    """Set (or ramp) the true efficiency lambda of one rotor."""

    type: ClassVar[str] = "rotor"
    efficiency: float = param(lo=0.0, hi=1.0, doc="lambda: 1 nominal, 0.8 = 20 % loss, 0 = off")
    ramp_s: float = param(0.0, unit="s", lo=0.0, hi=600.0, doc="linear ramp from the current value")


@dataclass(frozen=True, kw_only=True)
class MotorOffEvent(_MotorEvent):
    """Stop one motor (lambda = 0) until a motor_on event."""

    type: ClassVar[str] = "motor_off"


@dataclass(frozen=True, kw_only=True)
class MotorOnEvent(_MotorEvent):
    """Restart one motor (back to the efficiency the rotor events define)."""

    type: ClassVar[str] = "motor_on"


@dataclass(frozen=True, kw_only=True)
class WindEvent(Event):
    """Replace the wind: either mean_ned_m_s, or speed_m_s + from_deg."""

    type: ClassVar[str] = "wind"
    mean_ned_m_s: tuple[float, ...] | None = param(None, unit="m/s", lo=-50.0, hi=50.0, shape=3,
                                                   doc="mean wind vector NED (where the air moves to)")
    speed_m_s: float | None = param(None, unit="m/s", lo=0.0, hi=50.0, doc="horizontal mean wind speed")
    from_deg: float | None = param(None, unit="deg", lo=0.0, hi=360.0,
                                   doc="direction the wind comes FROM (270 = blowing towards East)")
    turbulence_m_s: float = param(0.0, unit="m/s", lo=0.0, hi=20.0,
                                  doc="turbulence intensity (1-sigma per axis)")
    turbulence_tau_s: float = param(2.0, unit="s", lo=0.01, hi=600.0,
                                    doc="turbulence correlation time (Gauss-Markov)")
    ramp_s: float = param(0.0, unit="s", lo=0.0, hi=600.0, doc="linear ramp of the mean from the current one")

    def validate(self, file=None, prefix=""):
        vec = self.mean_ned_m_s is not None
        polar = (self.speed_m_s is not None, self.from_deg is not None)
        if vec and any(polar):
            raise ConfigError(file, _k(prefix, "mean_ned_m_s"),
                              "give either mean_ned_m_s or speed_m_s + from_deg, not both")
        if not vec and polar != (True, True):
            missing = "from_deg" if polar[0] else "speed_m_s"
            if not any(polar):
                missing = "mean_ned_m_s"
            raise ConfigError(file, _k(prefix, missing),
                              "a wind event needs mean_ned_m_s [3] (m/s) or speed_m_s "
                              "([0, 50] m/s) together with from_deg ([0, 360] deg)")

    @property
    def mean_ned(self) -> np.ndarray:
        return wind_mean_ned(self)


@dataclass(frozen=True, kw_only=True)
class GustEvent(Event):
    """A discrete (1 - cos) gust on top of the wind."""

    type: ClassVar[str] = "gust"
    amplitude_ned_m_s: tuple[float, ...] = param(unit="m/s", lo=-50.0, hi=50.0, shape=3,
                                                 doc="peak gust velocity NED")
    duration_s: float = param(unit="s", lo=0.01, hi=600.0, doc="gust length (peak at half of it)")


@dataclass(frozen=True, kw_only=True)
class PayloadEvent(Event):
    """Attach a payload (replacing the previous one; mass_kg = 0 releases it)."""

    type: ClassVar[str] = "payload"
    mass_kg: float = param(unit="kg", lo=0.0, hi=100.0, doc="payload mass added to the vehicle")
    inertia_kg_m2: tuple[float, ...] = param((0.0, 0.0, 0.0), unit="kg m^2", lo=0.0, hi=100.0,
                                             shape=3, doc="payload principal inertia added (FRD)")


EVENT_TYPES: dict[str, type] = {
    c.type: c for c in (RotorEvent, MotorOffEvent, MotorOnEvent, WindEvent, GustEvent, PayloadEvent)
}


def wind_mean_ned(event: WindEvent) -> np.ndarray:
    """Mean wind vector NED (m/s) of a wind event (where the air moves TO; see
    :func:`pmrac_mav.model.wind.wind_from_speed_dir` for ``speed + from_deg``)."""
    if event.mean_ned_m_s is not None:
        return np.array(event.mean_ned_m_s, dtype=float)
    return wind_from_speed_dir(event.speed_m_s, event.from_deg)


# --------------------------------------------------------------------------- the scenario
@dataclass(frozen=True, kw_only=True)
class _ScenarioPlain:
    """The top-level keys that the schema framework builds directly."""

    name: str = param("", doc="scenario name (default: file name without .toml)")
    description: str = param("", doc="what the scenario tests")
    duration_s: float = param(unit="s", lo=0.1, hi=_MAX_T_S, doc="simulated time")
    seed: int = param(0, lo=0, doc="RNG seed (sensor noise, turbulence)")
    physics_rate_hz: float = param(1000.0, unit="Hz", lo=100.0, hi=10000.0, doc="RK4 integration rate")
    controller_rates: ControllerRatesConfig = param(default_factory=ControllerRatesConfig,
                                                    doc="controller loop rates")
    initial: InitialConfig = param(doc="initial state")
    sensors: SensorsConfig = param(default_factory=SensorsConfig, doc="sensor noise, bias, rates, delays")
    crash: CrashConfig = param(default_factory=CrashConfig, doc="crash detection limits")


_SPECIAL_KEYS = ("vehicle", "controller", "reference", "events")


@dataclass(frozen=True, kw_only=True)
class ScenarioConfig(_ScenarioPlain):
    """A loaded, validated scenario. Build with :func:`load_scenario`."""

    vehicle: VehicleConfig = param(doc="path (relative to the scenario file) or inline table")
    vehicle_path: Path | None = param(None, doc="resolved vehicle file (None if inline)")
    controller_path: Path | None = param(None, doc="resolved controller-gains file (None = defaults)")
    reference: ReferenceConfig = param(doc="reference trajectory")
    events: tuple[Event, ...] = param((), doc="timeline, sorted stably by t_s")
    file: Path | None = param(None, doc="the scenario file")

    # --- derived --------------------------------------------------------------
    @property
    def physics_dt_s(self) -> float:
        return 1.0 / self.physics_rate_hz

    @property
    def n_steps(self) -> int:
        """Number of physics steps in the run."""
        return int(round(self.duration_s * self.physics_rate_hz))

    @property
    def inner_decimation(self) -> int:
        """Physics steps per inner-loop step."""
        return int(round(self.physics_rate_hz / self.controller_rates.inner_hz))

    @property
    def outer_decimation(self) -> int:
        """Physics steps per outer-loop step."""
        return int(round(self.physics_rate_hz / self.controller_rates.outer_hz))

    @property
    def reference_start_s(self) -> float:
        """Scenario time at which the reference proper starts (after a take-off climb)."""
        return self.reference.takeoff_s if self.initial.on_ground else 0.0

    def events_of(self, *types: str) -> tuple[Event, ...]:
        return tuple(e for e in self.events if e.type in types)

    def trajectory(self):
        """The reference as a :class:`pmrac_mav.model.trajectory.Trajectory`."""
        from ..model.trajectory import Trajectory

        return Trajectory.from_scenario(self)

    def trajectory_params(self):
        """``(kind_code, prm)`` for the compiled :func:`reference_at`."""
        from ..model.trajectory import trajectory_params

        return trajectory_params(self.reference, self.initial)


def _build_reference(data: Any, file) -> ReferenceConfig:
    if not isinstance(data, dict):
        raise ConfigError(file, "reference", f"expected a table, got {data!r}")
    kinds = ", ".join(REFERENCE_KINDS)
    if "kind" not in data:
        raise ConfigError(file, "reference.kind", f"required key is missing (one of {kinds})")
    kind = data["kind"]
    if not isinstance(kind, str) or kind not in REFERENCE_KINDS:
        raise ConfigError(file, "reference.kind", f"{kind!r} is not one of {kinds}")
    cls = REFERENCE_KINDS[kind]
    rest = {k: v for k, v in data.items() if k != "kind"}
    _reject_foreign_keys(cls, rest, file, "reference", f"a {kind!r} reference")
    return build(cls, rest, file=file, prefix="reference")


def _reject_foreign_keys(cls, data: dict, file, prefix: str, what: str) -> None:
    allowed = sorted(f.name for f in dataclasses.fields(cls) if f.init)
    for k in data:
        if k not in allowed:
            raise ConfigError(file, _k(prefix, k),
                              f"unknown key for {what} (allowed: {', '.join(allowed)})")


def _build_events(data: Any, file, duration_s: float, n_rotors: int) -> tuple[Event, ...]:
    if not isinstance(data, list):
        raise ConfigError(file, "events", f"expected an array of tables [[events]], got {data!r}")
    types = ", ".join(EVENT_TYPES)
    events = []
    for i, item in enumerate(data):
        key = f"events[{i}]"
        if not isinstance(item, dict):
            raise ConfigError(file, key, f"expected a table, got {item!r}")
        if "type" not in item:
            raise ConfigError(file, f"{key}.type", f"required key is missing (one of {types})")
        typ = item["type"]
        if not isinstance(typ, str) or typ not in EVENT_TYPES:
            raise ConfigError(file, f"{key}.type", f"{typ!r} is not one of {types}")
        cls = EVENT_TYPES[typ]
        rest = {k: v for k, v in item.items() if k != "type"}
        _reject_foreign_keys(cls, rest, file, key, f"a {typ!r} event")
        ev = build(cls, rest, file=file, prefix=key)
        if ev.t_s > duration_s:
            raise ConfigError(file, f"{key}.t_s", f"{ev.t_s:g} s is after the end of the scenario "
                                                  f"(allowed [0, duration_s = {duration_s:g}] s)")
        motor = getattr(ev, "motor", None)
        if motor is not None and motor > n_rotors:
            raise ConfigError(file, f"{key}.motor", f"value {motor} out of range [1, {n_rotors}] "
                                                    f"(the vehicle has {n_rotors} rotors)")
        events.append(ev)
    return tuple(sorted(events, key=lambda e: e.t_s))  # stable: same-time events keep file order


def _load_vehicle_entry(value: Any, file, base_dir: Path) -> tuple[VehicleConfig, Path | None]:
    if isinstance(value, str):
        path = Path(value)
        if not path.is_absolute():
            path = base_dir / path
        path = path.resolve()
        if not path.is_file() and len(Path(value).parts) == 1:  # a bare name: the config search path
            from ..resources import find_vehicle

            try:
                path = find_vehicle(value)
            except ConfigError:
                pass
        try:
            return load_vehicle(path), path
        except ConfigError as exc:
            raise ConfigError(file, "vehicle",
                              f"cannot load vehicle file {value!r} ({path}): {exc.key}: {exc.message}") from None
    if isinstance(value, dict):
        try:
            return build(VehicleConfig, value, file=file, prefix="vehicle"), None
        except ConfigError as exc:
            if exc.key == "vehicle" or exc.key.startswith("vehicle."):
                raise
            raise ConfigError(file, _k("vehicle", exc.key), exc.message) from None
    raise ConfigError(file, "vehicle", f"expected a vehicle file path (string) or an inline "
                                       f"[vehicle] table, got {value!r}")


def _resolve_file(value: Any, file, base_dir: Path, key: str) -> Path:
    if not isinstance(value, str):
        raise ConfigError(file, key, f"expected a file path (string), got {value!r}")
    path = Path(value)
    if not path.is_absolute():
        path = base_dir / path
    path = path.resolve()
    if not path.is_file() and len(Path(value).parts) == 1:  # a bare name: the config search path
        from ..resources import find_controller

        try:
            return find_controller(value)
        except ConfigError:
            pass
    if not path.is_file():
        raise ConfigError(file, key, f"no such file {value!r} ({path})")
    return path


def _check_rate(file, key: str, rate: float, physics: float) -> None:
    n = physics / rate
    if rate > physics * (1.0 + _RATE_TOL) or abs(n - round(n)) > _RATE_TOL * n:
        raise ConfigError(file, key, f"{rate:g} Hz must be the physics rate divided by a whole "
                                     f"number (physics_rate_hz / n, e.g. {physics:g}, {physics / 2:g}, "
                                     f"{physics / 5:g}, {physics / 10:g} Hz) and <= physics_rate_hz "
                                     f"= {physics:g} Hz")


def scenario_from_dict(data: dict, *, file: str | Path | None = None,
                       base_dir: str | Path | None = None) -> ScenarioConfig:
    """Validate a scenario table (as read from TOML); relative paths resolve against ``base_dir``
    (default: the directory of ``file``, else the current directory)."""
    if not isinstance(data, dict):
        raise ConfigError(file, "<root>", f"expected a table, got {data!r}")
    if base_dir is None:
        base_dir = Path(file).parent if file is not None else Path.cwd()
    base_dir = Path(base_dir)
    plain_fields = [f.name for f in dataclasses.fields(_ScenarioPlain)]
    allowed = sorted(plain_fields + list(_SPECIAL_KEYS))
    for k in data:
        if k not in allowed:
            raise ConfigError(file, k, f"unknown key (allowed: {', '.join(allowed)})")
    for k in ("vehicle", "reference"):
        if k not in data:
            raise ConfigError(file, k, "required key is missing")
    plain = build(_ScenarioPlain, {k: v for k, v in data.items() if k in plain_fields}, file=file)

    rates = plain.controller_rates
    _check_rate(file, "controller_rates.inner_hz", rates.inner_hz, plain.physics_rate_hz)
    _check_rate(file, "controller_rates.outer_hz", rates.outer_hz, plain.physics_rate_hz)
    if rates.outer_hz > rates.inner_hz:
        raise ConfigError(file, "controller_rates.outer_hz",
                          f"{rates.outer_hz:g} Hz is faster than inner_hz = {rates.inner_hz:g} Hz "
                          f"(allowed <= inner_hz)")

    vehicle, vehicle_path = _load_vehicle_entry(data["vehicle"], file, base_dir)
    controller_path = None
    if "controller" in data:
        controller_path = _resolve_file(data["controller"], file, base_dir, "controller")
    reference = _build_reference(data["reference"], file)
    if isinstance(reference, StepReference) and reference.step_t_s >= plain.duration_s:
        raise ConfigError(file, "reference.step_t_s",
                          f"{reference.step_t_s:g} s is not before the end of the scenario "
                          f"(allowed [0, duration_s = {plain.duration_s:g}) s)")
    events = _build_events(data.get("events", []), file, plain.duration_s, vehicle.n_rotors)

    fields = {name: getattr(plain, name) for name in plain_fields}
    if not fields["name"] and file is not None:
        fields["name"] = Path(file).stem
    return ScenarioConfig(**fields, vehicle=vehicle, vehicle_path=vehicle_path,
                          controller_path=controller_path, reference=reference, events=events,
                          file=Path(file).resolve() if file is not None else None)


def load_scenario(path: str | Path) -> ScenarioConfig:
    """Load and validate a scenario TOML file (a path or a name, :func:`pmrac_mav.resources.find`);
    every problem is a :class:`ConfigError`."""
    from ..resources import find_scenario

    path = find_scenario(path)
    return scenario_from_dict(load_toml(path), file=path, base_dir=path.parent)


def describe_scenario_schema() -> list[tuple[str, str, str, str]]:
    """Rows (key, default, range, doc) documenting every scenario key."""
    rows = [r for r in describe(_ScenarioPlain)]
    rows.append(("vehicle", "(required)", "path or table",
                 "vehicle file relative to the scenario file, or an inline [vehicle] table:"))
    rows.extend(describe(VehicleConfig, "vehicle"))
    rows.append(("controller", "(defaults)", "path", "controller gains file, relative to the scenario file"))
    rows.append(("reference.kind", "(required)", ", ".join(REFERENCE_KINDS), "reference trajectory kind"))
    for kind, cls in REFERENCE_KINDS.items():
        rows.extend(describe(cls, f"reference[kind={kind}]"))
        if cls is WaypointsReference:
            rows.extend(describe(WaypointConfig, "reference.waypoints[]"))
    rows.append(("events[].type", "(required)", ", ".join(EVENT_TYPES), "event type"))
    for typ, cls in EVENT_TYPES.items():
        rows.extend(describe(cls, f"events[type={typ}]"))
    return rows
