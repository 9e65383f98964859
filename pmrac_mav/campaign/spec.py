"""Campaign specification: a base scenario, the controllers, and the distributions of a draw.

A campaign spec is a TOML file (every key validated; errors read
``file: dotted.key: message, allowed range`` like the scenario files)::

    name = "thesis_envelope"
    description = "..."
    scenario = "../scenarios/thesis_rotor3_wind.toml"  # base: vehicle, reference, duration, sensors, crash
    controllers = ["baseline", "unified", "hierarchical"]
    draws = 1000             # draws per grid cell (one cell when no parameter is a grid)
    seed = 2026              # campaign seed
    # optional: controller = "...toml", parametrisation = "symmetric", duration_s = 30.0,
    #           base_events = "replace" | "keep", chunk_flights = 0 (auto)
    [success]                # a flight succeeds if it did not crash and its peak error <= max_peak_m
    max_peak_m = 1.0
    metric = "pos_err_peak_m"   # or "post_event_peak_m", "rotor_loss_severity" (dimensionless, <= 1 survives)
    [params]                 # each one a fixed value or a table {dist = ..., ...}
    fault_rotor = { dist = "choice", values = [1, 2, 3, 4] }
    efficiency = { dist = "uniform", lo = 0.5, hi = 0.95 }
    fault_time_s = { dist = "uniform", lo = 15.0, hi = 40.0 }
    wind_speed_m_s = { dist = "normal", mean = 3.0, std = 1.5, lo = 0.0, hi = 6.0 }
    wind_from_deg = { dist = "grid", lo = 0.0, hi = 315.0, n = 8 }

Distributions: ``uniform`` (lo, hi; integers inclusive for an integer
parameter), ``choice`` (values, optional weights), ``normal`` (mean, std,
truncated to [lo, hi], which default to the parameter's range; redrawn until
inside), ``grid`` (values, or lo, hi, n evenly spaced).  Grid parameters form
a Cartesian product of cells; the campaign flies ``draws`` draws in each cell,
draw ``n`` in cell ``n mod (number of cells)`` (the first grid parameter
varies fastest), so a campaign stopped half-way covers every cell.

Reproducibility: the value of parameter ``p`` in draw ``n`` comes from
``numpy.random.SeedSequence(seed, spawn_key=(n, index of p))`` alone — the
same as ``SeedSequence(seed).spawn(...)`` children, keyed by the draw index
and the parameter's fixed index in :data:`PARAMS`.  It does not depend on how
many draws there are, on the other parameters, or on which worker flies it;
every controller flies the same draws.

Timeline of a draw (the base scenario's events are replaced, or kept with
``base_events = "keep"``): a ``wind`` event at ``wind_time_s`` (speed, from,
turbulence; only if the speed or the turbulence is > 0), a ``rotor`` event at
``fault_time_s`` taking rotor ``fault_rotor`` (0 = all rotors) to
``efficiency`` over ``fault_ramp_s``, and a ``payload`` event at
``payload_time_s`` when ``payload_kg`` > 0; ``altitude_m`` moves the initial
position and the hover reference of a hover base to that height.  ``seed`` (the flight's sensor-noise
and turbulence seed) is an integer drawn from the draw's own stream unless the
spec sets it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..config.controller import ARCHITECTURES, PARAMETRISATIONS, ControllerConfig, load_controller_config
from ..config.scenario import PayloadEvent, RotorEvent, ScenarioConfig, WindEvent, load_scenario
from ..config.schema import ConfigError, load_toml
from ..config.vehicle import VehicleConfig, load_vehicle

SEED_MAX = 2**31 - 1
DISTS = ("uniform", "choice", "normal", "grid")
MAX_DRAWS = 1_000_000
MAX_GRID_CELLS = 1_000_000
NORMAL_MIN_MASS = 1e-3   # truncated normal: the bounds must keep >= 0.1 % of the mass
NORMAL_MAX_TRIES = 100_000


@dataclass(frozen=True)
class ParamDef:
    name: str
    kind: str            # "int", "float", "str"
    lo: float | None
    hi: float | None
    unit: str
    doc: str
    default: Any         # None: not applied unless given (or drawn, for the seed)


# Order is part of the reproducibility contract (the index keys the RNG stream):
# append new parameters at the end, never reorder.
PARAMS: tuple[ParamDef, ...] = (
    ParamDef("fault_rotor", "int", 0, 4, "", "rotor that degrades, 1-based PX4 quad-X; 0 = all rotors", None),
    ParamDef("efficiency", "float", 0.0, 1.0, "", "efficiency lambda after the fault", None),
    ParamDef("fault_time_s", "float", 0.0, None, "s", "time of the fault, in [0, duration_s]", None),
    ParamDef("fault_ramp_s", "float", 0.0, 600.0, "s", "linear ramp of the efficiency", 0.0),
    ParamDef("wind_speed_m_s", "float", 0.0, 50.0, "m/s", "horizontal mean wind speed", 0.0),
    ParamDef("wind_from_deg", "float", 0.0, 360.0, "deg", "direction the wind comes FROM", 270.0),
    ParamDef("wind_turbulence_m_s", "float", 0.0, 20.0, "m/s", "turbulence intensity, 1-sigma per axis", 0.0),
    ParamDef("wind_turbulence_tau_s", "float", 0.01, 600.0, "s", "turbulence correlation time", 2.0),
    ParamDef("wind_time_s", "float", 0.0, None, "s", "time the wind starts, in [0, duration_s]", 0.0),
    ParamDef("payload_kg", "float", 0.0, 100.0, "kg", "payload attached at payload_time_s", 0.0),
    ParamDef("payload_time_s", "float", 0.0, None, "s", "time the payload is attached", 0.0),
    ParamDef("vehicle", "str", None, None, "", "vehicle file (relative to the spec); default: the base's", None),
    ParamDef("seed", "int", 0, SEED_MAX, "", "flight RNG seed (sensor noise, turbulence); default: drawn", None),
    ParamDef("altitude_m", "float", 0.5, 1000.0, "m", "hover height: initial position and hover reference "
             "(hover base scenario); default: the base's", None),
)
PARAM_INDEX = {p.name: i for i, p in enumerate(PARAMS)}
#: Metrics a spec's [success] may bound (``metric <= max_peak_m``); ``rotor_loss_severity`` is
#: dimensionless (≤ 1: the vehicle survived a complete rotor loss, :func:`pmrac_mav.sim.metrics.rotor_loss_metrics`).
SUCCESS_METRICS = ("pos_err_peak_m", "post_event_peak_m", "rotor_loss_severity")
_TIME_PARAMS = ("fault_time_s", "wind_time_s", "payload_time_s")
_TOP_KEYS = ("name", "description", "scenario", "controllers", "controller", "parametrisation", "draws",
             "seed", "duration_s", "base_events", "chunk_flights", "success", "params")
# keys that do not change what any flight (draw, controller) gives: a campaign can be
# extended (more draws, another controller) and resumed into the same directory
_NON_IDENTITY_KEYS = ("name", "description", "controllers", "draws", "chunk_flights", "success")


@dataclass(frozen=True)
class Dist:
    """One parameter's distribution (``fixed`` for a constant)."""

    kind: str                       # fixed, uniform, choice, normal, grid
    values: tuple = ()              # fixed: (v,); choice/grid: the values
    weights: tuple[float, ...] = ()  # choice: normalised probabilities (empty: equal)
    lo: float = 0.0
    hi: float = 0.0
    mean: float = 0.0
    std: float = 0.0

    def support(self) -> tuple[float, float] | None:
        """(min, max) of the values this can produce (numbers only)."""
        if self.kind in ("uniform", "normal"):
            return self.lo, self.hi
        vals = [v for v in self.values if not isinstance(v, str)]
        return (min(vals), max(vals)) if vals else None


@dataclass(frozen=True)
class SuccessCriterion:
    max_peak_m: float = 1.0
    metric: str = "pos_err_peak_m"


@dataclass(frozen=True)
class CampaignSpec:
    """A loaded, validated campaign (picklable: it travels to the workers)."""

    name: str
    description: str
    file: Path | None
    base: ScenarioConfig
    controller_config: ControllerConfig
    controllers: tuple[str, ...]
    draws: int
    seed: int
    duration_s: float
    base_events: str
    chunk_flights: int
    success: SuccessCriterion
    params: dict                     # name -> Dist (only the parameters the spec sets)
    vehicles: dict                   # vehicle param value (as written) -> (VehicleConfig, Path)
    grid: tuple[str, ...]            # names of the grid parameters, first varies fastest
    identity: str                    # hash of everything that decides a flight's outcome
    controller_path: Path | None = None   # gains file (None: built-in defaults)
    parametrisation: str | None = None    # set by the spec (else the gains file's)
    text: str = ""

    @property
    def n_cells(self) -> int:
        n = 1
        for g in self.grid:
            n *= len(self.params[g].values)
        return n

    @property
    def n_draws(self) -> int:
        """Total number of draws (each flown by every controller)."""
        return self.draws * self.n_cells

    @property
    def n_flights(self) -> int:
        return self.n_draws * len(self.controllers)

    @property
    def varied(self) -> tuple[str, ...]:
        """Parameters that are not constant over the campaign."""
        return tuple(n for n, d in self.params.items() if d.kind != "fixed"
                     and not (d.kind in ("choice", "grid") and len(set(d.values)) == 1))


# --------------------------------------------------------------------------- loading
def _num(x, key, file, lo=None, hi=None, integer=False, unit=""):
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        raise ConfigError(file, key, f"expected {'an integer' if integer else 'a number'}"
                                     f"{_range(lo, hi, unit, ' in ')}, got {x!r}")
    if integer and not isinstance(x, int):
        raise ConfigError(file, key, f"expected an integer{_range(lo, hi, unit, ' in ')}, got {x!r}")
    if not math.isfinite(x):
        raise ConfigError(file, key, f"must be finite{_range(lo, hi, unit, ', allowed ')}, got {x!r}")
    if (lo is not None and x < lo) or (hi is not None and x > hi):
        raise ConfigError(file, key, f"value {x!r} out of range{_range(lo, hi, unit, ' ')}")
    return int(x) if integer else float(x)


def _range(lo, hi, unit, lead):
    u = f" {unit}" if unit else ""
    if lo is not None and hi is not None:
        return f"{lead}[{lo:g}, {hi:g}]{u}"
    if lo is not None:
        return f"{lead}>= {lo:g}{u}"
    if hi is not None:
        return f"{lead}<= {hi:g}{u}"
    return ""


def _keys(table: dict, allowed, key, file):
    for k in table:
        if k not in allowed:
            raise ConfigError(file, f"{key}.{k}" if key else k, f"unknown key (allowed: {', '.join(allowed)})")


def _param_value(p: ParamDef, v, key, file, hi_time: float):
    hi = hi_time if p.name in _TIME_PARAMS else p.hi
    if p.kind == "str":
        if not isinstance(v, str) or not v:
            raise ConfigError(file, key, f"expected a file path (string), got {v!r}")
        return v
    return _num(v, key, file, p.lo, hi, integer=(p.kind == "int"), unit=p.unit)


def _parse_dist(p: ParamDef, raw, file, duration_s: float) -> Dist:
    key = f"params.{p.name}"
    hi_time = duration_s
    if not isinstance(raw, dict):
        return Dist("fixed", (_param_value(p, raw, key, file, hi_time),))
    if "dist" not in raw:
        raise ConfigError(file, f"{key}.dist", f"required key is missing (one of {', '.join(DISTS)})")
    kind = raw["dist"]
    if not isinstance(kind, str) or kind not in DISTS:
        raise ConfigError(file, f"{key}.dist", f"{kind!r} is not one of {', '.join(DISTS)}")
    lo_p = p.lo
    hi_p = hi_time if p.name in _TIME_PARAMS else p.hi
    integer = p.kind == "int"
    if p.kind == "str" and kind not in ("choice", "grid"):
        raise ConfigError(file, f"{key}.dist", f"{kind!r} is not allowed for {p.name} (one of choice, grid)")

    def vals_list(name="values"):
        vs = raw.get(name)
        if not isinstance(vs, list) or not vs:
            raise ConfigError(file, f"{key}.{name}", f"expected a non-empty list, got {vs!r}")
        if len(vs) > MAX_GRID_CELLS:
            raise ConfigError(file, f"{key}.{name}", f"at most {MAX_GRID_CELLS} values, got {len(vs)}")
        return tuple(_param_value(p, v, f"{key}.{name}[{i}]", file, hi_time) for i, v in enumerate(vs))

    if kind == "uniform":
        _keys(raw, ("dist", "lo", "hi"), key, file)
        for k in ("lo", "hi"):
            if k not in raw:
                raise ConfigError(file, f"{key}.{k}", f"required key is missing{_range(lo_p, hi_p, p.unit, ', allowed ')}")
        lo = _num(raw["lo"], f"{key}.lo", file, lo_p, hi_p, integer, p.unit)
        hi = _num(raw["hi"], f"{key}.hi", file, lo_p, hi_p, integer, p.unit)
        if not hi > lo:
            raise ConfigError(file, f"{key}.hi", f"{hi:g} must be > lo = {lo:g} (allowed ({lo:g}, {hi_p:g}])"
                              if hi_p is not None else f"{hi:g} must be > lo = {lo:g}")
        return Dist("uniform", lo=lo, hi=hi)
    if kind == "normal":
        _keys(raw, ("dist", "mean", "std", "lo", "hi"), key, file)
        for k in ("mean", "std"):
            if k not in raw:
                raise ConfigError(file, f"{key}.{k}", "required key is missing")
        if integer:
            raise ConfigError(file, f"{key}.dist", f"'normal' is not allowed for the integer parameter "
                                                   f"{p.name} (one of uniform, choice, grid)")
        lo = _num(raw.get("lo", lo_p), f"{key}.lo", file, lo_p, hi_p, unit=p.unit) if (
            "lo" in raw or lo_p is not None) else None
        if "hi" not in raw and hi_p is None:
            raise ConfigError(file, f"{key}.hi", "required key is missing (the parameter has no upper bound)")
        hi = _num(raw.get("hi", hi_p), f"{key}.hi", file, lo_p, hi_p, unit=p.unit)
        mean = _num(raw["mean"], f"{key}.mean", file, unit=p.unit)
        std = _num(raw["std"], f"{key}.std", file, 0.0, None, unit=p.unit)
        if not std > 0.0:
            raise ConfigError(file, f"{key}.std", f"value {std!r} out of range > 0{' ' + p.unit if p.unit else ''}")
        if not hi > lo:
            raise ConfigError(file, f"{key}.hi", f"{hi:g} must be > lo = {lo:g}")
        mass = 0.5 * (math.erf((hi - mean) / (std * math.sqrt(2))) - math.erf((lo - mean) / (std * math.sqrt(2))))
        if mass < NORMAL_MIN_MASS:
            raise ConfigError(file, key, f"[lo, hi] = [{lo:g}, {hi:g}] holds only {mass:.2g} of the normal's "
                                         f"probability (allowed >= {NORMAL_MIN_MASS:g}): move mean or widen the bounds")
        return Dist("normal", lo=lo, hi=hi, mean=mean, std=std)
    if kind == "choice":
        _keys(raw, ("dist", "values", "weights"), key, file)
        values = vals_list()
        weights = ()
        if "weights" in raw:
            ws = raw["weights"]
            if not isinstance(ws, list) or len(ws) != len(values):
                raise ConfigError(file, f"{key}.weights", f"expected {len(values)} weights (one per value), got {ws!r}")
            w = [_num(x, f"{key}.weights[{i}]", file, 0.0, None) for i, x in enumerate(ws)]
            if not sum(w) > 0.0:
                raise ConfigError(file, f"{key}.weights", "the weights must not all be 0 (allowed >= 0, sum > 0)")
            weights = tuple(x / sum(w) for x in w)
        return Dist("choice", values=values, weights=weights)
    # grid
    _keys(raw, ("dist", "values", "lo", "hi", "n"), key, file)
    if "values" in raw:
        if any(k in raw for k in ("lo", "hi", "n")):
            raise ConfigError(file, f"{key}.values", "give either values or lo, hi, n, not both")
        values = vals_list()
    else:
        if p.kind == "str":
            raise ConfigError(file, f"{key}.values", "required key is missing (a list of files)")
        for k in ("lo", "hi", "n"):
            if k not in raw:
                raise ConfigError(file, f"{key}.{k}", "required key is missing (a grid needs values, or lo, hi and n)")
        lo = _num(raw["lo"], f"{key}.lo", file, lo_p, hi_p, integer, p.unit)
        hi = _num(raw["hi"], f"{key}.hi", file, lo_p, hi_p, integer, p.unit)
        n = _num(raw["n"], f"{key}.n", file, 1, MAX_GRID_CELLS, integer=True)
        if hi < lo or (n > 1 and hi == lo):
            raise ConfigError(file, f"{key}.hi", f"{hi:g} must be > lo = {lo:g} for n = {n}")
        vs = np.linspace(lo, hi, n) if n > 1 else np.array([lo])
        if integer:
            ints = np.round(vs).astype(int)
            if len(set(ints.tolist())) != n:
                raise ConfigError(file, f"{key}.n", f"{n} integer grid points do not fit in [{lo}, {hi}]")
            values = tuple(int(v) for v in ints)
        else:
            values = tuple(float(v) for v in vs)
    return Dist("grid", values=values)


def _identity(data: dict, files: list[Path]) -> str:
    h = hashlib.sha256()
    core = {k: v for k, v in data.items() if k not in _NON_IDENTITY_KEYS}
    h.update(json.dumps(core, sort_keys=True, default=str).encode())
    for f in files:
        h.update(f.name.encode())
        h.update(f.read_bytes())
    return h.hexdigest()[:16]


def spec_from_dict(data: dict, *, file: str | Path | None = None, base_dir: str | Path | None = None,
                   text: str = "") -> CampaignSpec:
    """Validate a campaign table; relative paths resolve against ``base_dir`` (default: the file's)."""
    if not isinstance(data, dict):
        raise ConfigError(file, "<root>", f"expected a table, got {data!r}")
    if base_dir is None:
        base_dir = Path(file).parent if file is not None else Path.cwd()
    base_dir = Path(base_dir)
    _keys(data, _TOP_KEYS, "", file)

    def path_of(key, value, kind):
        """A file relative to the spec's directory, else a bundled/user name (pmrac_mav.resources)."""
        if not isinstance(value, str) or not value:
            raise ConfigError(file, key, f"expected a file path or name (string), got {value!r}")
        p = Path(value)
        p = (p if p.is_absolute() else base_dir / p).resolve()
        if p.is_file():
            return p
        from ..resources import find

        try:
            return find(kind, value)
        except ConfigError:
            raise ConfigError(file, key, f"no such file {value!r} ({p}) and no {kind[:-1]} of that name") from None

    if "scenario" not in data:
        raise ConfigError(file, "scenario", "required key is missing (the base scenario file)")
    base_path = path_of("scenario", data["scenario"], "scenarios")
    try:
        base = load_scenario(base_path)
    except ConfigError as exc:
        raise ConfigError(file, "scenario", f"cannot load {data['scenario']!r}: {exc}") from None
    files = [base_path] + [p for p in (base.vehicle_path, base.controller_path) if p is not None]

    name = data.get("name", Path(file).stem if file is not None else "campaign")
    desc = data.get("description", "")
    for k, v in (("name", name), ("description", desc)):
        if not isinstance(v, str):
            raise ConfigError(file, k, f"expected a string, got {v!r}")
    ctrls = data.get("controllers", list(ARCHITECTURES))
    if not isinstance(ctrls, list) or not ctrls:
        raise ConfigError(file, "controllers", f"expected a non-empty list of {', '.join(ARCHITECTURES)}, got {ctrls!r}")
    for i, c in enumerate(ctrls):
        if c not in ARCHITECTURES:
            raise ConfigError(file, f"controllers[{i}]", f"{c!r} is not one of {', '.join(ARCHITECTURES)}")
    if len(set(ctrls)) != len(ctrls):
        raise ConfigError(file, "controllers", f"each controller at most once, got {ctrls!r}")

    cpath = base.controller_path
    if "controller" in data:
        cpath = path_of("controller", data["controller"], "controllers")
        try:
            ccfg = load_controller_config(cpath)
        except ConfigError as exc:
            raise ConfigError(file, "controller", f"cannot load {data['controller']!r}: {exc}") from None
        files.append(cpath)
    else:
        ccfg = load_controller_config(base.controller_path)
    if "parametrisation" in data:
        pz = data["parametrisation"]
        if pz not in PARAMETRISATIONS:
            raise ConfigError(file, "parametrisation", f"{pz!r} is not one of {', '.join(PARAMETRISATIONS)}")
        ccfg = dataclasses.replace(ccfg, adaptive=dataclasses.replace(ccfg.adaptive, parametrisation=pz))

    if "draws" not in data:
        raise ConfigError(file, "draws", f"required key is missing (draws per grid cell, [1, {MAX_DRAWS}])")
    draws = _num(data["draws"], "draws", file, 1, MAX_DRAWS, integer=True)
    if "seed" not in data:
        raise ConfigError(file, "seed", f"required key is missing (campaign seed, [0, {SEED_MAX}])")
    seed = _num(data["seed"], "seed", file, 0, SEED_MAX, integer=True)
    duration = _num(data.get("duration_s", base.duration_s), "duration_s", file, 0.1, 3600.0, unit="s")
    base_events = data.get("base_events", "replace")
    if base_events not in ("replace", "keep"):
        raise ConfigError(file, "base_events", f"{base_events!r} is not one of replace, keep")
    if base_events == "keep":
        for i, e in enumerate(base.events):
            if e.t_s > duration:
                raise ConfigError(file, "duration_s", f"{duration:g} s ends before event {i} of the base "
                                                      f"scenario at {e.t_s:g} s (allowed >= {e.t_s:g} s "
                                                      f"with base_events = 'keep')")
    chunk = _num(data.get("chunk_flights", 0), "chunk_flights", file, 0, 100000, integer=True)

    succ_raw = data.get("success", {})
    if not isinstance(succ_raw, dict):
        raise ConfigError(file, "success", f"expected a table, got {succ_raw!r}")
    _keys(succ_raw, ("max_peak_m", "metric"), "success", file)
    metric = succ_raw.get("metric", "pos_err_peak_m")
    if metric not in SUCCESS_METRICS:
        raise ConfigError(file, "success.metric", f"{metric!r} is not one of {', '.join(SUCCESS_METRICS)}")
    success = SuccessCriterion(_num(succ_raw.get("max_peak_m", 1.0), "success.max_peak_m", file, 0.001,
                                    1000.0, unit="m"), metric)

    praw = data.get("params", {})
    if not isinstance(praw, dict):
        raise ConfigError(file, "params", f"expected a table, got {praw!r}")
    _keys(praw, tuple(PARAM_INDEX), "params", file)
    params = {name: _parse_dist(PARAMS[PARAM_INDEX[name]], praw[name], file, duration)
              for name in (p.name for p in PARAMS) if name in praw}
    if "fault_rotor" in params:
        for need in ("efficiency", "fault_time_s"):
            if need not in params:
                raise ConfigError(file, f"params.{need}", "required key is missing (params.fault_rotor is set)")
    else:
        for k in ("efficiency", "fault_time_s", "fault_ramp_s"):
            if k in params:
                raise ConfigError(file, f"params.{k}", "has no effect without params.fault_rotor "
                                                       "(the rotor that degrades, 0 = all)")
    vehicles = {}
    if "vehicle" in params:
        for i, v in enumerate(params["vehicle"].values):
            key = "params.vehicle" + ("" if params["vehicle"].kind == "fixed" else f".values[{i}]")
            vp = path_of(key, v, "vehicles")
            try:
                vehicles[v] = (load_vehicle(vp), vp)
            except ConfigError as exc:
                raise ConfigError(file, key, f"cannot load vehicle {v!r}: {exc.key}: {exc.message}") from None
            files.append(vp)
    n_rot = {base.vehicle.n_rotors} | {vc.n_rotors for vc, _ in vehicles.values()}
    if "fault_rotor" in params:
        sup = params["fault_rotor"].support()
        if sup[1] > min(n_rot):
            raise ConfigError(file, "params.fault_rotor", f"rotor {sup[1]:g} out of range [0, {min(n_rot)}] "
                                                          f"(the vehicle has {min(n_rot)} rotors)")
    if "altitude_m" in params and base.reference.kind != "hover":
        raise ConfigError(file, "params.altitude_m", f"needs a hover base scenario, got a {base.reference.kind!r} "
                                                     f"reference")
    grid = tuple(n for n, d in params.items() if d.kind == "grid")
    spec = CampaignSpec(
        name=name, description=desc, file=Path(file).resolve() if file is not None else None, base=base,
        controller_config=ccfg, controllers=tuple(ctrls), draws=draws, seed=seed, duration_s=duration,
        base_events=base_events, chunk_flights=chunk, success=success, params=params, vehicles=vehicles,
        grid=grid, identity=_identity(data, files), controller_path=cpath,
        parametrisation=data.get("parametrisation"), text=text)
    if spec.n_cells > MAX_GRID_CELLS:
        raise ConfigError(file, "params", f"{spec.n_cells} grid cells (allowed <= {MAX_GRID_CELLS})")
    if spec.n_draws > MAX_DRAWS:
        raise ConfigError(file, "draws", f"{draws} draws x {spec.n_cells} grid cells = {spec.n_draws} "
                                         f"draws (allowed <= {MAX_DRAWS})")
    return spec


def load_spec(path: str | Path) -> CampaignSpec:
    """Load and validate a campaign spec (a path or a bundled name); every problem is a :class:`ConfigError`."""
    from ..resources import find

    path = find("campaigns", path)
    data = load_toml(path)
    return spec_from_dict(data, file=path, base_dir=path.parent, text=path.read_text(encoding="utf-8"))


# --------------------------------------------------------------------------- draws
def _rng(seed: int, draw: int, name: str) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(draw, PARAM_INDEX[name])))


def _sample(d: Dist, p: ParamDef, rng: np.random.Generator):
    if d.kind == "fixed":
        return d.values[0]
    if d.kind == "uniform":
        if p.kind == "int":
            return int(rng.integers(int(d.lo), int(d.hi), endpoint=True))
        return float(rng.uniform(d.lo, d.hi))
    if d.kind == "choice":
        i = int(rng.choice(len(d.values), p=list(d.weights) if d.weights else None))
        return d.values[i]
    if d.kind == "normal":
        for _ in range(NORMAL_MAX_TRIES):
            x = float(rng.normal(d.mean, d.std))
            if d.lo <= x <= d.hi:
                return x
        raise RuntimeError("truncated normal: no sample inside the bounds")  # excluded by the mass check
    raise AssertionError(d.kind)


def draw(spec: CampaignSpec, n: int) -> dict:
    """The parameter values of draw ``n`` (0-based), reproducible from (spec.seed, n) alone."""
    if not 0 <= n < spec.n_draws:
        raise ValueError(f"draw {n} out of range [0, {spec.n_draws - 1}]")
    out: dict[str, Any] = {}
    cell = n % spec.n_cells
    stride = 1
    for g in spec.grid:
        vals = spec.params[g].values
        out[g] = vals[(cell // stride) % len(vals)]
        stride *= len(vals)
    for p in PARAMS:
        if p.name in out:
            continue
        d = spec.params.get(p.name)
        if d is not None:
            out[p.name] = _sample(d, p, _rng(spec.seed, n, p.name))
        elif p.name == "seed":
            out["seed"] = int(_rng(spec.seed, n, "seed").integers(0, SEED_MAX, endpoint=True))
        else:
            out[p.name] = p.default
    out["cell"] = cell
    return out


def flight_scenario(spec: CampaignSpec, values: dict) -> ScenarioConfig:
    """The scenario of one draw: the base with the draw's timeline, vehicle and seed."""
    events = list(spec.base.events) if spec.base_events == "keep" else []
    if values["wind_speed_m_s"] > 0.0 or values["wind_turbulence_m_s"] > 0.0:
        events.append(WindEvent(t_s=values["wind_time_s"], speed_m_s=values["wind_speed_m_s"],
                                from_deg=values["wind_from_deg"], turbulence_m_s=values["wind_turbulence_m_s"],
                                turbulence_tau_s=values["wind_turbulence_tau_s"]))
    vehicle, vpath = spec.base.vehicle, spec.base.vehicle_path
    if values.get("vehicle") is not None:
        vehicle, vpath = spec.vehicles[values["vehicle"]]
    rotor = values.get("fault_rotor")
    if rotor is not None:
        motors = range(1, vehicle.n_rotors + 1) if rotor == 0 else (rotor,)
        for m in motors:
            events.append(RotorEvent(t_s=values["fault_time_s"], motor=m, efficiency=values["efficiency"],
                                     ramp_s=values["fault_ramp_s"]))
    if values["payload_kg"] > 0.0:
        events.append(PayloadEvent(t_s=values["payload_time_s"], mass_kg=values["payload_kg"]))
    events.sort(key=lambda e: e.t_s)
    extra = {}
    if values.get("altitude_m") is not None:
        h = -float(values["altitude_m"])
        ini, ref = spec.base.initial, spec.base.reference
        extra = {"initial": dataclasses.replace(ini, position_ned_m=(*ini.position_ned_m[:2], h)),
                 "reference": dataclasses.replace(ref, position_ned_m=(*ref.position_ned_m[:2], h))}
    return dataclasses.replace(spec.base, name=spec.base.name, duration_s=spec.duration_s, seed=values["seed"],
                               vehicle=vehicle, vehicle_path=vpath, events=tuple(events), **extra)


# --------------------------------------------------------------------------- scenario TOML of a draw
def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} to TOML")


def _toml_table(d: dict, prefix: str, lines: list) -> None:
    for k, v in d.items():
        if not isinstance(v, dict) and not (isinstance(v, list) and v and isinstance(v[0], dict)):
            lines.append(f"{k} = {_toml_value(v)}")
    for k, v in d.items():
        name = f"{prefix}.{k}" if prefix else k
        if isinstance(v, dict):
            lines.append(f"\n[{name}]")
            _toml_table(v, name, lines)
        elif isinstance(v, list) and v and isinstance(v[0], dict):
            for item in v:
                lines.append(f"\n[[{name}]]")
                _toml_table(item, name, lines)


def _event_table(e) -> dict:
    d = {"t_s": e.t_s, "type": e.type}
    for f in dataclasses.fields(e):
        val = getattr(e, f.name)
        if f.name != "t_s" and val is not None:
            d[f.name] = list(val) if isinstance(val, tuple) else val
    return d


def scenario_toml(spec: CampaignSpec, n: int) -> str:
    """A scenario file that ``pmrac-mav sim`` flies exactly as the campaign flies draw ``n``."""
    if spec.base.file is None:
        raise ValueError("the base scenario has no file")
    values = draw(spec, n)
    sc = flight_scenario(spec, values)
    raw = load_toml(spec.base.file)
    raw["name"] = f"{spec.name}_draw{n}"
    raw["description"] = (f"campaign {spec.name}, draw {n}: " +
                          ", ".join(f"{k} = {v}" for k, v in values.items() if k != "cell" and v is not None))
    raw["duration_s"] = float(sc.duration_s)
    raw["seed"] = int(sc.seed)
    if sc.vehicle_path is not None:
        raw["vehicle"] = str(sc.vehicle_path)
    if spec.controller_path is not None:
        raw["controller"] = str(spec.controller_path)
    if values.get("altitude_m") is not None:
        raw["initial"]["position_ned_m"] = list(sc.initial.position_ned_m)
        raw["reference"]["position_ned_m"] = list(sc.reference.position_ned_m)
    raw["events"] = [_event_table(e) for e in sc.events]
    if not raw["events"]:
        del raw["events"]
    lines = [f"# flown by: pmrac-mav campaign fly {spec.file} --draw {n}", ""]
    _toml_table(raw, "", lines)
    return "\n".join(lines) + "\n"
