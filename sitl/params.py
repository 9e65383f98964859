"""SITL parameters: the table (:data:`PARAM_SPECS`, :class:`Params`) and the MAVLink
parameter protocol (:class:`ParamProtocol`), as PX4 speaks it.

Integers travel bytewise in the float field (``MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE``);
a refused ``PARAM_SET`` is answered with the unchanged value, an unknown name
gets no answer (both as PX4). Every parameter takes effect immediately.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pmrac_mav.link.transport import decode_param_int, encode_param_int, mavlink, param_id_str

M = mavlink

@dataclass(frozen=True)
class ParamSpec:
    """One parameter: name (<= 16 chars), type, default, bounds, unit, description."""

    name: str
    type: str        # "INT32" or "REAL32"
    default: float
    lo: float
    hi: float
    unit: str
    doc: str

    @property
    def mav_type(self) -> int:
        return M.MAV_PARAM_TYPE_INT32 if self.type == "INT32" else M.MAV_PARAM_TYPE_REAL32


PARAM_SPECS: tuple[ParamSpec, ...] = (
    ParamSpec("COM_OF_LOSS_T", "REAL32", 1.0, 0.0, 60.0, "s",
              "PX4: offboard setpoints older than this trigger the offboard-loss failsafe"),
    ParamSpec("COM_OBL_ACT", "INT32", 1, 0, 2, "",
              "PX4: offboard-loss action: 0 land, 1 hold (then land after SIM_OBL_HOLD_T), 2 return (here: land)"),
    ParamSpec("COM_DISARM_LAND", "REAL32", 2.0, -1.0, 20.0, "s",
              "PX4: disarm this long after landing (-1: never)"),
    ParamSpec("MIS_TAKEOFF_ALT", "REAL32", 2.5, 0.5, 100.0, "m", "PX4: NAV_TAKEOFF altitude above home"),
    ParamSpec("SYS_FAILURE_EN", "INT32", 1, 0, 1, "",
              "PX4: allow MAV_CMD_INJECT_FAILURE (PX4 default 0; this simulator defaults to 1)"),
    ParamSpec("MAV_SYS_ID", "INT32", 1, 1, 250, "", "PX4: MAVLink system id (read only here)"),
    ParamSpec("SIM_ACT_LOSS_T", "REAL32", 0.1, 0.0, 60.0, "s",
              "SITL: in OFFBOARD, motor setpoints older than this are replaced by the built-in controller "
              "(holding position) until they resume or COM_OF_LOSS_T switches to HOLD (0: hold the last one)"),
    ParamSpec("SIM_OBL_HOLD_T", "REAL32", 5.0, 0.0, 3600.0, "s",
              "SITL: after an offboard loss, hold this long before landing (0: hold until disarmed)"),
    ParamSpec("SIM_ENGINE_FAIL", "INT32", 0, 0, 15, "",
              "ArduPilot SITL: bitmask of motors scaled by SIM_ENGINE_MUL (bit 0 = motor 1)"),
    ParamSpec("SIM_ENGINE_MUL", "REAL32", 1.0, 0.0, 1.0, "", "ArduPilot SITL: thrust multiplier of the masked motors"),
    ParamSpec("SIM_WIND_SPD", "REAL32", 0.0, 0.0, 50.0, "m/s", "ArduPilot SITL: horizontal mean wind speed"),
    ParamSpec("SIM_WIND_DIR", "REAL32", 0.0, 0.0, 360.0, "deg",
              "ArduPilot SITL: direction the wind comes FROM (270 = blowing East)"),
    ParamSpec("SIM_WIND_TURB", "REAL32", 0.0, 0.0, 20.0, "m/s", "ArduPilot SITL: turbulence intensity (1-sigma)"),
    ParamSpec("SIM_WIND_TC", "REAL32", 2.0, 0.01, 600.0, "s", "ArduPilot SITL: turbulence time constant"),
    ParamSpec("SIM_MOT1_EFF", "REAL32", 1.0, 0.0, 1.0, "", "SITL: efficiency lambda of motor 1 (1 nominal, 0 off)"),
    ParamSpec("SIM_MOT2_EFF", "REAL32", 1.0, 0.0, 1.0, "", "SITL: efficiency lambda of motor 2"),
    ParamSpec("SIM_MOT3_EFF", "REAL32", 1.0, 0.0, 1.0, "", "SITL: efficiency lambda of motor 3"),
    ParamSpec("SIM_MOT4_EFF", "REAL32", 1.0, 0.0, 1.0, "", "SITL: efficiency lambda of motor 4"),
    *(spec for axis, short, p_max, p_default, i_default, d_default in (
        ("ROLLRATE", "RR", 0.5, 0.15, 0.2, 0.003), ("PITCHRATE", "PR", 0.6, 0.15, 0.2, 0.003),
        ("YAWRATE", "YR", 0.6, 0.2, 0.1, 0.0))
      for spec in (
        ParamSpec(f"MC_{axis}_P", "REAL32", p_default, 0.0 if short == "YR" else 0.01, p_max, "",
                  f"PX4: {axis.lower()} P gain (rate loop of SET_ATTITUDE_TARGET body rates)"),
        ParamSpec(f"MC_{axis}_I", "REAL32", i_default, 0.0, 10.0, "", f"PX4: {axis.lower()} I gain"),
        ParamSpec(f"MC_{axis}_D", "REAL32", d_default, 0.0, 0.1, "", f"PX4: {axis.lower()} D gain"),
        ParamSpec(f"MC_{axis}_K", "REAL32", 1.0, 0.01, 5.0, "", f"PX4: {axis.lower()} controller gain K"),
        ParamSpec(f"MC_{short}_INT_LIM", "REAL32", 0.3, 0.0, 1.0, "", f"PX4: {axis.lower()} integrator limit"),
    )),
)
"""PX4's MC_* rate-loop gains: defaults and lower bounds from PX4's mc_rate_control_params.c (also the
upper bounds of P and K); the upper bounds of I, D and the integrator limits are this simulator's."""


class Params:
    """The parameter table: typed values, bounds, PX4 wire encoding."""

    def __init__(self, specs=PARAM_SPECS, overrides: dict | None = None):
        self.specs = {s.name: s for s in specs}
        self.names = [s.name for s in specs]
        self.values: dict[str, float | int] = {}
        for s in specs:
            self.values[s.name] = int(s.default) if s.type == "INT32" else float(s.default)
        for k, v in (overrides or {}).items():
            if k not in self.specs:
                raise ValueError(f"unknown parameter {k} (known: {', '.join(self.names)})")
            if not self.set(k, v):
                raise ValueError(f"parameter {k}: value {v!r} out of range {self.range_text(k)}")

    def range_text(self, name: str) -> str:
        s = self.specs.get(name)
        return f"[{s.lo:g}, {s.hi:g}] {s.unit}".strip() if s else "?"

    def __getitem__(self, name: str):
        return self.values[name]

    def set(self, name: str, value) -> bool:
        """Set a known parameter to an in-range value; False (unchanged) otherwise."""
        s = self.specs.get(name)
        if s is None:
            return False
        try:
            v = float(value)
        except (TypeError, ValueError):
            return False
        if not math.isfinite(v) or not s.lo <= v <= s.hi:
            return False
        if s.type == "INT32":
            if v != int(v):
                return False
            self.values[name] = int(v)
        else:
            self.values[name] = v
        return True

    def wire_value(self, name: str) -> float:
        s = self.specs[name]
        v = self.values[name]
        return encode_param_int(int(v)) if s.type == "INT32" else float(v)

    def decode(self, name: str, param_value: float, param_type: int):
        """The value a PARAM_SET carries for ``name`` (bytewise INT32 as PX4; a float for an
        integer parameter is rounded when it is integral, so tools that send 1.0 work too)."""
        s = self.specs[name]
        if param_type in (M.MAV_PARAM_TYPE_INT32, M.MAV_PARAM_TYPE_UINT32, M.MAV_PARAM_TYPE_INT16,
                          M.MAV_PARAM_TYPE_UINT16, M.MAV_PARAM_TYPE_INT8, M.MAV_PARAM_TYPE_UINT8):
            return decode_param_int(param_value)
        if s.type == "INT32":
            return param_value if math.isfinite(param_value) else float("nan")
        return float(param_value)


READ_ONLY = frozenset({"MAV_SYS_ID"})
"""Parameters a PARAM_SET cannot change here."""


class ParamProtocol:
    """PARAM_REQUEST_LIST / PARAM_REQUEST_READ / PARAM_SET on a set of links.

    ``for_me(msg)`` tells whether a message is addressed to this vehicle,
    ``send_all(msg)`` goes to every link, ``on_change(name)`` applies a changed
    value (the core's efficiency/wind), ``stats`` is the vehicle's counter.
    :meth:`broadcast_changes` tells ground stations about values changed
    without a PARAM_SET (the scenario timeline).
    """

    def __init__(self, params: Params, *, for_me, send_all, on_change, stats):
        self.params = params
        self.for_me = for_me
        self.send_all = send_all
        self.on_change = on_change
        self.stats = stats
        self._sent_values = dict(params.values)
        self._broadcast_t = -math.inf

    def value_message(self, name: str):
        p = self.params
        return M.MAVLink_param_value_message(name.encode("ascii"), p.wire_value(name), p.specs[name].mav_type,
                                             len(p.names), p.names.index(name))

    def on_request_list(self, msg, link) -> None:
        if self.for_me(msg):
            for n in self.params.names:
                link.send(self.value_message(n))

    def on_request_read(self, msg, link) -> None:
        if not self.for_me(msg):
            return
        names = self.params.names
        if msg.param_index >= 0:
            if msg.param_index < len(names):
                link.send(self.value_message(names[msg.param_index]))
            return
        name = param_id_str(msg.param_id)
        if name in self.params.specs:
            link.send(self.value_message(name))
        else:
            self.stats["param_unknown"] += 1  # PX4 stays silent on unknown names

    def on_set(self, msg, link) -> None:
        if not self.for_me(msg):
            return
        p = self.params
        name = param_id_str(msg.param_id)
        if name not in p.specs:
            self.stats["param_unknown"] += 1
            return
        if name in READ_ONLY or not p.set(name, p.decode(name, msg.param_value, msg.param_type)):
            self.stats["param_rejected"] += 1
            link.send(self.value_message(name))  # the unchanged value tells the sender it was refused
            return
        self.stats["param_set"] += 1
        self.on_change(name)
        self._sent_values[name] = p[name]
        self.send_all(self.value_message(name))

    def broadcast_changes(self, t: float, force: bool) -> None:
        """PARAM_VALUE for every value changed since it was last sent (at most every 0.5 s
        unless ``force``)."""
        if not force and t - self._broadcast_t < 0.5:
            return
        self._broadcast_t = t
        for name, value in self.params.values.items():
            if self._sent_values[name] != value:
                self._sent_values[name] = value
                self.send_all(self.value_message(name))
