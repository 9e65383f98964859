"""PX4 parameters for a project vehicle, and the PX4-to-project rotor map.

PX4's control allocation needs the geometry the plant simulates:
``CA_ROTOR_COUNT``, per rotor ``CA_ROTORn_PX/PY`` (m, FRD) and ``CA_ROTORn_KM``
(yaw moment per unit thrust, positive for a rotor turning CCW seen from
above: PX4's yaw torque is ``KM·T`` about FRD z, the plant's is
``spin·kappa_m·T``), ``CA_ROTORn_CT`` (thrust at full command, N),
``THR_MDL_FAC`` (the vehicle's thrust-curve factor) and the hover thrust
``MPC_THR_HOVER`` (the command at which the four rotors carry the weight).
PX4 rotor ``n`` is the vehicle file's rotor ``n + 1`` here.

Two ways to hand them to PX4 (both documented in the README):

- ``PX4_PARAM_<NAME>=<value>`` environment overrides on top of the stock
  ``none_iris`` airframe (PX4's ``rcS`` applies them after the airframe):
  :func:`px4_env`; ``pmrac-mav px4sim --print-airframe env`` prints them.
- An airframe file (``param set-default`` lines, the format of PX4's
  ``ROMFS/.../init.d-posix/airframes``): :func:`airframe_text`; the bundled
  vehicle's is ``pmrac_mav/data/px4/22100_none_pmrac_quadx`` (a test checks it
  matches this module).

:func:`rotor_map` reads the same parameters back (from a dict or an airframe
file) and matches each PX4 rotor to a vehicle rotor by position and spin, so
``HIL_ACTUATOR_CONTROLS.controls[n]`` goes to the right motor even when an
airframe numbers the rotors differently from the vehicle file.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np

from pmrac_mav.model.effectiveness import thrust_to_command

from .defaults import ESTIMATOR_SOURCES

G = 9.80665
AIRFRAME_ID = 22100
AIRFRAME_NAME = "none_pmrac_quadx"
BASE_MODEL = "none_iris"
"""Stock PX4 SITL airframe the environment overrides go on top of (starts ``simulator_mavlink``)."""

EXTRA_PARAMS = {
    "EKF2_GPS_DELAY": 0.0,      # the simulator's GPS has no transport delay
    "CA_AIRFRAME": 0,           # multirotor
}
"""Parameters that do not come from the vehicle geometry."""

_POS_TOL_M = 1e-3


def hover_command(vehicle) -> float:
    """Normalised per-rotor command that carries the vehicle's weight (nominal efficiencies)."""
    t = vehicle.mass_kg * G / vehicle.n_rotors
    return float(thrust_to_command(np.array([t]), vehicle.thrust_max_n, vehicle.thrust_curve_factor)[0])


def px4_params(vehicle) -> dict:
    """Ordered ``{PX4 name: value}`` for the vehicle (see module docstring)."""
    p: dict = {"CA_AIRFRAME": EXTRA_PARAMS["CA_AIRFRAME"], "CA_ROTOR_COUNT": vehicle.n_rotors}
    for n, r in enumerate(vehicle.rotors):
        p[f"CA_ROTOR{n}_PX"] = float(r.x_m)
        p[f"CA_ROTOR{n}_PY"] = float(r.y_m)
        p[f"CA_ROTOR{n}_KM"] = float(r.spin * vehicle.kappa_m)
        p[f"CA_ROTOR{n}_CT"] = float(vehicle.thrust_max_n)
    for n in range(vehicle.n_rotors):
        p[f"PWM_MAIN_FUNC{n + 1}"] = 101 + n   # output n+1 = Motor n+1 (= CA_ROTORn)
    p["THR_MDL_FAC"] = float(vehicle.thrust_curve_factor)
    p["MPC_THR_HOVER"] = round(hover_command(vehicle), 4)
    p["EKF2_GPS_DELAY"] = EXTRA_PARAMS["EKF2_GPS_DELAY"]
    return p


VISION_EVERY = 5
"""External-vision fixes every 5 samples (50 Hz, a motion-capture rate EKF2's 100 Hz filter takes)."""


def estimator_params(source: str, noise=None) -> dict:
    """EKF2 parameters a user sets for the plant's position sources (``noise``: the plant's
    :class:`~.sensors.HilNoise`, default the standard one).

    - ``gps``: PX4's defaults (GPS position noise floor ``EKF2_GPS_P_NOISE`` 0.5 m, barometer
      ``EKF2_BARO_NOISE`` 3.5 m, GPS height reference), only ``EKF2_GPS_DELAY = 0``.
    - ``gps-matched``: the same sources with EKF2's noise floors set to what the plant's GPS and
      barometer actually have (white GPS noise; an RTK-grade receiver).
    - ``vision``: a motion-capture set-up: the plant sends ``ODOMETRY`` position fixes
      (:data:`VISION_EVERY`), EKF2 fuses them for horizontal and vertical position
      (``EKF2_EV_CTRL = 3``, height reference vision), GPS fusion off (``EKF2_GPS_CTRL = 0``;
      with GPS on EKF2 floors the vision variance at ``EKF2_GPS_P_NOISE``), heading from the
      magnetometer as before.
    """
    from .sensors import HilNoise

    n = noise if noise is not None else HilNoise()
    if source == "gps":
        return {}
    if source == "gps-matched":
        return {"EKF2_GPS_P_NOISE": round(max(0.01, n.gps_h_white_m), 4),
                "EKF2_GPS_V_NOISE": round(max(0.01, n.gps_vel_m_s), 4),
                "EKF2_BARO_NOISE": round(max(0.01, n.baro_alt_m), 4)}
    if source == "vision":
        return {"EKF2_GPS_CTRL": 0, "EKF2_EV_CTRL": 3, "EKF2_HGT_REF": 3, "EKF2_EV_DELAY": 0.0,
                "EKF2_EVP_NOISE": round(max(0.01, n.vision_pos_m), 4)}
    raise ValueError(f"estimator source must be one of {', '.join(ESTIMATOR_SOURCES)}, got {source!r}")


def _fmt(v) -> str:
    if isinstance(v, int):
        return str(v)
    s = f"{v:.6g}"
    return s


def px4_env(vehicle, extra: dict | None = None) -> dict:
    """Environment for PX4 SITL on the plant: model ``none_iris`` + ``PX4_PARAM_*`` overrides
    (``extra``: more PX4 parameters, e.g. :func:`estimator_params`)."""
    env = {"PX4_SIM_MODEL": BASE_MODEL}
    env.update({f"PX4_PARAM_{k}": _fmt(v) for k, v in {**px4_params(vehicle), **(extra or {})}.items()})
    return env


def airframe_text(vehicle, extra: dict | None = None) -> str:
    """A PX4 SITL airframe file for the vehicle (drop it into ``etc/init.d-posix/airframes``);
    ``extra``: more parameters (e.g. :func:`estimator_params`)."""
    lines = [
        "#!/bin/sh",
        "#",
        f"# @name {vehicle.name} on the pmrac-mav plant (PX4 MAVLink simulator API, TCP 4560)",
        "#",
        "# @type Quadrotor x",
        "#",
        "# Generated by `pmrac-mav px4sim --print-airframe file` from the vehicle file; every value",
        "# follows from the vehicle (sitl/px4_hil/airframe.py says how).",
        "#",
        "",
        ". ${R}etc/init.d/rc.mc_defaults",
        "",
    ]
    lines += [f"param set-default {k} {_fmt(v)}" for k, v in {**px4_params(vehicle), **(extra or {})}.items()]
    return "\n".join(lines) + "\n"


def read_airframe(path) -> dict:
    """``{name: value}`` of the ``param set[-default] NAME VALUE`` lines of an airframe file."""
    out = {}
    text = Path(path).read_text()
    for line in text.splitlines():
        m = re.match(r"\s*param\s+set(?:-default)?\s+([A-Z0-9_]+)\s+(\S+)", line)
        if m:
            try:
                out[m.group(1)] = float(m.group(2))
            except ValueError:
                raise ValueError(f"{path}: parameter {m.group(1)}: not a number: {m.group(2)!r}") from None
    return out


def rotor_map(vehicle, params: dict | None = None) -> tuple[int, ...]:
    """``map[n]`` = 0-based vehicle rotor driven by PX4 output ``controls[n]`` (= ``CA_ROTORn``).

    Each PX4 rotor is matched by position (1 mm) and by the sign of its KM to
    the vehicle's spin; an airframe that does not describe the vehicle raises
    ``ValueError`` naming the rotor.
    """
    params = px4_params(vehicle) if params is None else params
    count = int(params.get("CA_ROTOR_COUNT", -1))
    if count != vehicle.n_rotors:
        raise ValueError(f"airframe has CA_ROTOR_COUNT = {count}, the vehicle has {vehicle.n_rotors} rotors")
    out = []
    for n in range(count):
        try:
            px, py = float(params[f"CA_ROTOR{n}_PX"]), float(params[f"CA_ROTOR{n}_PY"])
            km = float(params.get(f"CA_ROTOR{n}_KM", 0.05))   # PX4's default KM is +0.05
        except KeyError as exc:
            raise ValueError(f"airframe lacks {exc.args[0]}") from None
        hits = [i for i, r in enumerate(vehicle.rotors)
                if math.hypot(r.x_m - px, r.y_m - py) <= _POS_TOL_M and (km > 0) == (r.spin > 0)]
        if len(hits) != 1:
            raise ValueError(f"airframe CA_ROTOR{n} (PX {px:g}, PY {py:g}, KM {km:g}) matches no single rotor of "
                             f"vehicle {vehicle.name!r} (position within 1 mm and spin sign)")
        out.append(hits[0])
    if sorted(out) != list(range(count)):
        raise ValueError(f"airframe maps two PX4 rotors onto one vehicle rotor: {out}")
    return tuple(out)


def bundled_airframe_path() -> Path:
    import pmrac_mav

    return Path(pmrac_mav.__file__).resolve().parent / "data" / "px4" / f"{AIRFRAME_ID}_{AIRFRAME_NAME}"
