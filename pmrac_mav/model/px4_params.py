"""A vehicle file from a PX4 / QGroundControl parameter file (``pmrac-mav vehicle from-px4``).

The ``.params`` format (what QGroundControl's "Save to file" and MAVProxy's
``param save`` write): one parameter per line, tab-separated
``vehicle-id  component-id  NAME  VALUE  TYPE`` (``TYPE`` a MAV_PARAM_TYPE:
6 = INT32, 9 = REAL32, ...); lines starting with ``#`` are comments.  A
two-column ``NAME VALUE`` line (MAVProxy's other format) is read too.

What is read (PX4 definitions: src/modules/control_allocator/module.yaml,
src/modules/simulation/simulator_sih/sih_params.c):

- ``CA_AIRFRAME`` (must be 0, multirotor, when present), ``CA_ROTOR_COUNT``;
- per rotor ``i = 0 .. n-1``: ``CA_ROTORi_PX``, ``_PY`` (m, FRD, from the centre of
  gravity; rotor ``i`` is the file's rotor ``i + 1``), ``_PZ`` (m; equal for all rotors: coplanar),
  ``_AX``, ``_AY``, ``_AZ`` (thrust axis; must be -z: no tilted rotors), ``_KM``
  (torque = KM · thrust, positive for a CCW rotor: the spin and ``kappa_m``);
- ``SIH_*`` when present (the simulated vehicle's truth): ``SIH_T_MAX`` (N),
  ``SIH_Q_MAX`` (``kappa_m = Q_max / T_max``), ``SIH_T_TAU`` (s), ``SIH_KDV``,
  ``SIH_KDW``, and ``SIH_MASS`` / ``SIH_IXX..IZZ`` as a cross-check of the given
  mass and inertia;
- ``THR_MDL_FAC`` (thrust curve) and ``MPC_THR_HOVER``: the hover throttle,
  which with the mass gives ``T_max = m g / (n T(h))``, ``T(h) = f h² + (1 - f) h``
  when no ``SIH_T_MAX`` or ``--thrust-max`` is given, and otherwise is a
  cross-check of ``m g`` against the thrust.

Mass and inertia are not PX4 parameters of a real vehicle: they are given.
Every number of the written file carries its source; a number that is
neither in the file nor given is not invented: it is an error, except drag
(0, written as an assumption).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from ..config.schema import ConfigError
from ..config.vehicle import COPLANAR_TOL_M, SUPPORTED_ROTOR_COUNTS
from ..core.constants import G

#: Relative mismatch of MPC_THR_HOVER against m g / (n T_max) that is an error.
HOVER_TOLERANCE = 0.25
#: Relative mismatch of a given mass / inertia against SIH_MASS / SIH_I** that is an error.
SIH_TOLERANCE = 0.05


class ParamsError(ConfigError):
    """A parameter file that cannot be read or does not describe a supported multirotor."""

    def __init__(self, file, message: str, key: str = "<params>"):
        super().__init__(file, key, message)


def read_params(path: str | Path) -> dict[str, float]:
    """``{NAME: value}`` of a ``.params`` file; a malformed line is an error naming its number."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ParamsError(path, "no such file") from None
    except IsADirectoryError:
        raise ParamsError(path, "is a directory, expected a .params file") from None
    except UnicodeDecodeError:
        raise ParamsError(path, "not a text file") from None
    out: dict[str, float] = {}
    for no, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        cols = s.split("\t") if "\t" in s else s.split()
        cols = [c.strip() for c in cols if c.strip()]
        if len(cols) == 5:
            name, value = cols[2], cols[3]
        elif len(cols) == 2:
            name, value = cols
        else:
            raise ParamsError(path, f"line {no}: expected 'vehicle-id component-id NAME VALUE TYPE' "
                                    f"(tab-separated), got {s[:60]!r}")
        try:
            v = float(value)
        except ValueError:
            raise ParamsError(path, f"line {no}: {name}: value {value!r} is not a number") from None
        if not math.isfinite(v):
            raise ParamsError(path, f"line {no}: {name}: value {value!r} is not finite")
        if name in out and out[name] != v:
            raise ParamsError(path, f"line {no}: {name} given twice with different values "
                                    f"({out[name]:g}, {v:g})")
        out[name] = v
    if not out:
        raise ParamsError(path, "no parameters in the file")
    return out


@dataclass
class Imported:
    """The vehicle as TOML-ready numbers, each with a source comment."""

    values: dict = field(default_factory=dict)      # key -> value
    sources: dict = field(default_factory=dict)     # key -> comment
    rotors: list = field(default_factory=list)      # (x, y, spin, comment)
    z_m: list = field(default_factory=list)         # CA_ROTORi_PZ (m), equal for all rotors
    notes: list = field(default_factory=list)


def _need(p: dict, name: str, file) -> float:
    if name not in p:
        raise ParamsError(file, f"{name} missing (needed for the rotor geometry)", key=name)
    return p[name]


def vehicle_from_params(params: dict[str, float], *, mass_kg: float, inertia_kg_m2, file="<params>",
                        name: str | None = None, thrust_max_n: float | None = None,
                        motor_tau_s: float | None = None) -> Imported:
    """Interpret PX4 parameters as a vehicle (module docstring); raises :class:`ParamsError`."""
    if not (math.isfinite(mass_kg) and mass_kg > 0):
        raise ParamsError(file, f"--mass must be > 0 kg, got {mass_kg!r}")
    inertia = tuple(float(x) for x in inertia_kg_m2)
    if len(inertia) != 3 or not all(math.isfinite(x) and x > 0 for x in inertia):
        raise ParamsError(file, f"--inertia needs three values > 0 kg m^2, got {inertia_kg_m2!r}")
    p = params
    af = p.get("CA_AIRFRAME")
    if af is not None and int(af) != 0:
        raise ParamsError(file, f"CA_AIRFRAME = {int(af)} is not a multirotor (0)", key="CA_AIRFRAME")
    if "CA_ROTOR_COUNT" not in p:
        raise ParamsError(file, "CA_ROTOR_COUNT missing: not a PX4 (v1.13+) multirotor parameter file",
                          key="CA_ROTOR_COUNT")
    n = p["CA_ROTOR_COUNT"]
    if n != int(n) or int(n) not in SUPPORTED_ROTOR_COUNTS:
        raise ParamsError(file, f"CA_ROTOR_COUNT = {n:g}: supported are "
                                f"{', '.join(map(str, SUPPORTED_ROTOR_COUNTS))} coplanar rotors",
                          key="CA_ROTOR_COUNT")
    n = int(n)
    out = Imported()
    kms, pzs = [], []
    for i in range(n):
        x = _need(p, f"CA_ROTOR{i}_PX", file)
        y = _need(p, f"CA_ROTOR{i}_PY", file)
        pzs.append(p.get(f"CA_ROTOR{i}_PZ", 0.0))
        ax, ay, az = p.get(f"CA_ROTOR{i}_AX", 0.0), p.get(f"CA_ROTOR{i}_AY", 0.0), p.get(f"CA_ROTOR{i}_AZ", -1.0)
        norm = math.sqrt(ax * ax + ay * ay + az * az)
        if norm == 0.0 or az / norm > -0.999:
            raise ParamsError(file, f"rotor {i}: thrust axis ({ax:g}, {ay:g}, {az:g}) is not -z (tilted or "
                                    "upside-down rotors are not supported)", key=f"CA_ROTOR{i}_AX")
        if p.get(f"CA_ROTOR{i}_TILT", 0.0) != 0.0:
            raise ParamsError(file, f"rotor {i} is assigned a tilt servo (CA_ROTOR{i}_TILT): not supported",
                              key=f"CA_ROTOR{i}_TILT")
        km = _need(p, f"CA_ROTOR{i}_KM", file)
        if km == 0.0:
            raise ParamsError(file, f"CA_ROTOR{i}_KM = 0: the spin direction is unknown", key=f"CA_ROTOR{i}_KM")
        kms.append(abs(km))
        spin = 1 if km > 0 else -1
        out.rotors.append((x, y, spin, f"CA_ROTOR{i}_PX/PY/PZ, spin from the sign of CA_ROTOR{i}_KM "
                                       f"({'CCW' if spin > 0 else 'CW'})"))
    out.z_m = list(pzs)
    _sih_geometry(p, out, file)
    if max(pzs) - min(pzs) > COPLANAR_TOL_M:
        raise ParamsError(file, f"rotor heights CA_ROTORi_PZ differ by {max(pzs) - min(pzs):.3g} m: "
                                "only coplanar rotors are supported", key="CA_ROTOR0_PZ")
    if max(kms) - min(kms) > 1e-6 * max(kms):
        raise ParamsError(file, f"CA_ROTORi_KM magnitudes differ ({', '.join(f'{k:g}' for k in kms)}): "
                                "the vehicle model has one moment coefficient", key="CA_ROTOR0_KM")
    v, src = out.values, out.sources
    v["name"] = name or Path(str(file)).stem
    v["mass_kg"] = float(mass_kg)
    src["mass_kg"] = "given (--mass)"
    v["inertia_kg_m2"] = list(inertia)
    src["inertia_kg_m2"] = "given (--inertia)"
    # SIH cross-checks of the given mass and inertia
    if "SIH_MASS" in p and abs(p["SIH_MASS"] - mass_kg) > SIH_TOLERANCE * mass_kg:
        raise ParamsError(file, f"--mass {mass_kg:g} kg disagrees with SIH_MASS = {p['SIH_MASS']:g} kg",
                          key="SIH_MASS")
    for k, nm in enumerate(("SIH_IXX", "SIH_IYY", "SIH_IZZ")):
        if nm in p and abs(p[nm] - inertia[k]) > SIH_TOLERANCE * inertia[k]:
            raise ParamsError(file, f"--inertia {inertia[k]:g} kg m^2 disagrees with {nm} = {p[nm]:g}", key=nm)
    prods = [p.get(nm, 0.0) for nm in ("SIH_IXY", "SIH_IXZ", "SIH_IYZ")]
    v["inertia_products_kg_m2"] = prods
    src["inertia_products_kg_m2"] = ("SIH_IXY, SIH_IXZ, SIH_IYZ" if any(nm in p for nm in ("SIH_IXY", "SIH_IXZ",
                                                                                             "SIH_IYZ"))
                                     else "assumption: principal axes (no products given)")
    f = p.get("THR_MDL_FAC", 0.0)
    if not 0.0 <= f <= 1.0:
        raise ParamsError(file, f"THR_MDL_FAC = {f:g} outside [0, 1]", key="THR_MDL_FAC")
    v["thrust_curve_factor"] = f
    src["thrust_curve_factor"] = "THR_MDL_FAC" if "THR_MDL_FAC" in p else "assumption: linear (no THR_MDL_FAC)"
    # thrust limit: --thrust-max, SIH_T_MAX, or the hover throttle
    hover = p.get("MPC_THR_HOVER")
    if hover is not None and not 0.05 <= hover <= 0.95:
        raise ParamsError(file, f"MPC_THR_HOVER = {hover:g} outside [0.05, 0.95]", key="MPC_THR_HOVER")
    weight = mass_kg * G
    if thrust_max_n is not None:
        t_max, t_src = float(thrust_max_n), "given (--thrust-max)"
    elif "SIH_T_MAX" in p:
        t_max, t_src = p["SIH_T_MAX"], "SIH_T_MAX"
    elif hover is not None:
        t_max = weight / (n * (f * hover * hover + (1.0 - f) * hover))
        t_src = f"m g / (n T(MPC_THR_HOVER = {hover:g})), T(h) = f h² + (1 - f) h, f = THR_MDL_FAC"
        hover = None  # used, not a cross-check
    else:
        raise ParamsError(file, "rotor thrust limit unknown: no SIH_T_MAX or MPC_THR_HOVER in the file; "
                                "give --thrust-max N", key="SIH_T_MAX")
    if not (math.isfinite(t_max) and t_max > 0):
        raise ParamsError(file, f"rotor thrust limit {t_max!r} N is not > 0")
    if hover is not None:
        need = weight / (n * t_max)  # thrust fraction at hover
        h_model = f * hover * hover + (1.0 - f) * hover
        if abs(h_model - need) > HOVER_TOLERANCE * need:
            raise ParamsError(
                file, f"MPC_THR_HOVER = {hover:g} gives {n * t_max * h_model:.3g} N of hover thrust, but "
                      f"m g = {weight:.3g} N ({n} x {t_max:g} N rotors hover at {need:.2f}): mass, thrust "
                      "limit or MPC_THR_HOVER is wrong", key="MPC_THR_HOVER")
        out.notes.append(f"MPC_THR_HOVER = {hover:g} consistent with m g / (n T_max) = {need:.3f}")
    v["thrust_max_n"] = float(t_max)
    src["thrust_max_n"] = t_src
    if "SIH_Q_MAX" in p and "SIH_T_MAX" in p:
        v["kappa_m"] = p["SIH_Q_MAX"] / p["SIH_T_MAX"]
        src["kappa_m"] = "SIH_Q_MAX / SIH_T_MAX (the simulated vehicle)"
        if abs(v["kappa_m"] - kms[0]) > 1e-6:
            out.notes.append(f"CA_ROTORi_KM = {kms[0]:g} differs from SIH_Q_MAX / SIH_T_MAX = {v['kappa_m']:g}; "
                             "the SIH values are the plant's")
    else:
        v["kappa_m"] = kms[0]
        src["kappa_m"] = "|CA_ROTORi_KM|"
    if motor_tau_s is not None:
        v["motor_tau_s"], src["motor_tau_s"] = float(motor_tau_s), "given (--motor-tau)"
    elif "SIH_T_TAU" in p:
        v["motor_tau_s"], src["motor_tau_s"] = p["SIH_T_TAU"], "SIH_T_TAU"
    else:
        raise ParamsError(file, "motor time constant unknown: no SIH_T_TAU in the file; give --motor-tau S",
                          key="SIH_T_TAU")
    if "SIH_KDV" in p:
        v["drag_lin_n_s_m"], src["drag_lin_n_s_m"] = [p["SIH_KDV"]] * 3, "SIH_KDV (isotropic)"
    else:
        v["drag_lin_n_s_m"], src["drag_lin_n_s_m"] = [0.0] * 3, "assumption: no drag (no SIH_KDV)"
    if "SIH_KDW" in p:
        v["drag_rot_n_m_s_rad"], src["drag_rot_n_m_s_rad"] = [p["SIH_KDW"]] * 3, "SIH_KDW (isotropic)"
    else:
        v["drag_rot_n_m_s_rad"], src["drag_rot_n_m_s_rad"] = [0.0] * 3, "assumption: no damping (no SIH_KDW)"
    return out


#: SIH_VEHICLE_TYPE values whose moments sih.cpp computes from SIH_L_ROLL / SIH_L_PITCH and the rotor pattern.
SIH_MULTIROTOR_TYPES = {0: 4, 4: 6}   # quadcopter, hexacopter -> rotor count


def _sih_geometry(p: dict, out: Imported, file) -> None:
    """On SIH, the plant's arms are ``SIH_L_PITCH`` (x) and ``SIH_L_ROLL`` (y) times the unit rotor pattern.

    PX4's SIH airframes (10040_sihsim_quadx, 10044_sihsim_hex) give ``CA_ROTORi_PX/PY`` of unit
    radius (the allocator only needs the pattern) while sih.cpp computes the moments as
    ``L_ROLL T_max (±u_i ...)`` and ``L_PITCH T_max (...)``: the plant's rotor ``i`` sits at
    ``(PX_i L_PITCH, PY_i L_ROLL)``.  Without ``SIH_VEHICLE_TYPE`` the CA positions are metres.
    """
    typ = p.get("SIH_VEHICLE_TYPE")
    if typ is None or "SIH_L_ROLL" not in p or "SIH_L_PITCH" not in p:
        return
    typ = int(typ)
    if typ not in SIH_MULTIROTOR_TYPES:
        raise ParamsError(file, f"SIH_VEHICLE_TYPE = {typ} is not a SIH multirotor (0 quadcopter, 4 hexacopter)",
                          key="SIH_VEHICLE_TYPE")
    if SIH_MULTIROTOR_TYPES[typ] != len(out.rotors):
        raise ParamsError(file, f"SIH_VEHICLE_TYPE = {typ} simulates {SIH_MULTIROTOR_TYPES[typ]} rotors, "
                                f"CA_ROTOR_COUNT = {len(out.rotors)}", key="CA_ROTOR_COUNT")
    radius = [math.hypot(x, y) for x, y, _, _ in out.rotors]
    lx, ly = p["SIH_L_PITCH"], p["SIH_L_ROLL"]
    if all(abs(r - 1.0) < 0.02 for r in radius) or all(abs(r - math.sqrt(2.0)) < 0.02 for r in radius):
        out.rotors[:] = [(x * lx, y * ly, s, f"CA_ROTOR{i}_PX x SIH_L_PITCH, CA_ROTOR{i}_PY x SIH_L_ROLL "
                                             f"(the SIH plant), spin from the sign of CA_ROTOR{i}_KM")
                         for i, (x, y, s, _) in enumerate(out.rotors)]
        out.notes.append(f"SIH plant geometry: unit CA_ROTOR positions scaled by SIH_L_PITCH = {lx:g} m, "
                         f"SIH_L_ROLL = {ly:g} m")
        return
    # metres already: on the quadcopter they must be the SIH arms
    for i, (x, y, _, _) in enumerate(out.rotors):
        if typ == 0 and (abs(abs(x) - lx) > 0.02 * lx or abs(abs(y) - ly) > 0.02 * ly):
            raise ParamsError(file, f"CA_ROTOR{i} at ({x:g}, {y:g}) m disagrees with SIH_L_PITCH = {lx:g}, "
                                    f"SIH_L_ROLL = {ly:g} (the simulated arms)", key=f"CA_ROTOR{i}_PX")


def _num(x) -> str:
    if isinstance(x, list):
        return "[" + ", ".join(_num(e) for e in x) + "]"
    return repr(float(x))


def to_toml(imp: Imported, origin: str) -> str:
    """The vehicle file text, every number with its source."""
    v, src = imp.values, imp.sources
    lines = [f"# Imported by `pmrac-mav vehicle from-px4` from {origin}.",
             "# Each number's source is in its comment; 'assumption' marks numbers not in the file.",
             f"name = {v['name']!r}".replace("'", '"'),
             f'source = "PX4 parameters ({Path(origin).name}); mass and inertia given"', ""]
    for key in ("mass_kg", "inertia_kg_m2", "inertia_products_kg_m2", "kappa_m", "thrust_max_n",
                "thrust_curve_factor", "motor_tau_s", "drag_lin_n_s_m", "drag_rot_n_m_s_rad"):
        lines.append(f"{key} = {_num(v[key])}   # {src[key]}")
    for note in imp.notes:
        lines.append(f"# note: {note}")
    for i, (x, y, spin, why) in enumerate(imp.rotors):
        lines += ["", f"[[rotors]]   # {i + 1} (PX4 CA_ROTOR{i}): {why}",
                  f"x_m = {_num(x)}", f"y_m = {_num(y)}", f"z_m = {_num(imp.z_m[i])}", f"spin = {spin}"]
    return "\n".join(lines) + "\n"
