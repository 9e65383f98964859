"""Vehicle description (DESIGN §2): mass, inertia, rotor geometry, motors, drag."""

from __future__ import annotations

import math

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .schema import ConfigError, build, load_toml, param

SUPPORTED_ROTOR_COUNTS = (4, 6, 8)
"""Rotor counts a vehicle may have: quad, hexa, octo (coplanar, axes along z_b)."""
COPLANAR_TOL_M = 0.01
"""Largest spread of the rotors' ``z_m`` accepted as coplanar."""
ROTOR_SPACING_MIN_M = 0.01
"""Two rotors closer than this (in x, y) are one rotor entered twice."""
CONTROL_RANK_TOL = 1e-6
"""Smallest singular value of ``[1ᵀ; W_M]/|.|`` (thrust and three moments) that counts as controllable."""


@dataclass(frozen=True, kw_only=True)
class RotorConfig:
    """One rotor, in PX4 numbering in the file (rotor 1 first; PX4 ``CA_ROTORn``, n = index - 1).

    The rotor axis is the body z axis (thrust along -z_b), so the height
    ``z_m`` does not enter the input map (13) (``r × (0, 0, -T)`` has no
    ``z`` term); it is kept for the record (``CA_ROTORn_PZ``) and all rotors
    must share it (a coplanar vehicle).
    """

    x_m: float = param(unit="m", lo=-5.0, hi=5.0, doc="rotor position, FRD x (forward)")
    y_m: float = param(unit="m", lo=-5.0, hi=5.0, doc="rotor position, FRD y (right)")
    z_m: float = param(0.0, unit="m", lo=-5.0, hi=5.0, doc="rotor position, FRD z (down); equal for all rotors")
    spin: int = param(lo=-1, hi=1, doc="+1 CCW seen from above, -1 CW")

    def validate(self, file=None, prefix=""):
        if self.spin not in (-1, 1):
            raise ConfigError(file, f"{prefix}.spin", f"must be +1 (CCW) or -1 (CW), got {self.spin}")


@dataclass(frozen=True, kw_only=True)
class VehicleConfig:
    """A multirotor; every number should state its source in the TOML file."""

    name: str = param(doc="vehicle name")
    mass_kg: float = param(unit="kg", lo=0.05, hi=100.0, doc="take-off mass")
    inertia_kg_m2: tuple[float, ...] = param(
        unit="kg m^2", lo=1e-6, hi=100.0, shape=3, doc="principal inertia Ixx, Iyy, Izz (FRD)"
    )
    inertia_products_kg_m2: tuple[float, ...] = param(
        (0.0, 0.0, 0.0), unit="kg m^2", lo=-100.0, hi=100.0, shape=3, doc="products Ixy, Ixz, Iyz"
    )
    rotors: tuple[RotorConfig, ...] = param(doc="rotor geometry, PX4 numbering")
    kappa_m: float = param(unit="m", lo=0.0, hi=1.0, doc="yaw moment per unit thrust (Q_max/T_max)")
    thrust_max_n: float = param(unit="N", lo=0.01, hi=500.0, doc="maximum thrust of one rotor")
    thrust_curve_factor: float = param(
        0.0, lo=0.0, hi=1.0, doc="THR_MDL_FAC-style: T = T_max (f c^2 + (1-f) c)"
    )
    motor_tau_s: float = param(unit="s", lo=0.0, hi=1.0, doc="first-order motor time constant")
    drag_lin_n_s_m: tuple[float, ...] = param(
        unit="N s/m", lo=0.0, hi=100.0, shape=3, doc="linear body drag D_fv, diagonal (FRD)"
    )
    drag_rot_n_m_s_rad: tuple[float, ...] = param(
        unit="N m s/rad", lo=0.0, hi=10.0, shape=3, doc="rotational damping D_tw, diagonal"
    )
    rotor_inertia_kg_m2: float = param(
        0.0, unit="kg m^2", lo=0.0, hi=1.0, doc="inertia of one rotor (propeller + motor bell) about its axis; "
        "0 = no rotor gyroscopic torque"
    )
    rotor_speed_max_rad_s: float = param(
        0.0, unit="rad/s", lo=0.0, hi=1.0e5, doc="rotor speed at thrust_max_n (speed = max * sqrt(T / T_max))"
    )
    source: str = param("", doc="where the numbers come from")

    @property
    def rotor_momentum_coeff(self) -> float:
        """Rotor angular momentum per sqrt(N) of thrust: J_r Omega_max / sqrt(T_max) (N^-1/2 kg m^2/s)."""
        return self.rotor_inertia_kg_m2 * self.rotor_speed_max_rad_s / math.sqrt(self.thrust_max_n)

    def validate(self, file=None, prefix=""):
        key = f"{prefix}.rotors" if prefix else "rotors"
        n = len(self.rotors)
        if n not in SUPPORTED_ROTOR_COUNTS:
            raise ConfigError(file, key, f"{n} rotors: supported are "
                              + ", ".join(str(k) for k in SUPPORTED_ROTOR_COUNTS) + " (quad, hexa, octo)")
        z = [r.z_m for r in self.rotors]
        if max(z) - min(z) > COPLANAR_TOL_M:
            raise ConfigError(file, key, f"rotors are not coplanar: z_m spans {min(z):g}..{max(z):g} m "
                              f"(only coplanar rotors with axes along z_b are modelled)")
        xy = self.rotor_xy_m
        for i in range(n):
            for j in range(i):
                if np.hypot(*(xy[i] - xy[j])) < ROTOR_SPACING_MIN_M:
                    raise ConfigError(file, key, f"rotors {j + 1} and {i + 1} are at the same position "
                                      f"({xy[i][0]:g}, {xy[i][1]:g}) m (coaxial rotors are not modelled)")
        spins = [r.spin for r in self.rotors]
        if sum(spins) != 0:
            raise ConfigError(file, key, f"{spins.count(1)} CCW and {spins.count(-1)} CW rotors: yaw needs "
                              "as many of each")
        # thrust and the three moments must be independently controllable: [1ᵀ; W_M] of rank 4
        B4 = np.vstack([np.ones(n), -xy[:, 1], xy[:, 0], np.asarray(spins, dtype=float) * self.kappa_m])
        sv = np.linalg.svd(B4 / np.abs(B4).max(axis=1, keepdims=True).clip(1e-12), compute_uv=False)
        if sv[-1] < CONTROL_RANK_TOL:
            raise ConfigError(file, key, "rotor geometry cannot produce thrust, roll, pitch and yaw "
                              "independently ([1ᵀ; W_M] has rank < 4)")
        J = self.inertia
        if np.any(np.linalg.eigvalsh(J) <= 0.0):
            raise ConfigError(file, "inertia_products_kg_m2", "inertia matrix is not positive definite")
        hover = self.mass_kg * 9.80665 / (len(self.rotors) * self.thrust_max_n)
        if hover >= 0.9:
            raise ConfigError(file, "thrust_max_n",
                              f"hover needs {hover:.0%} of total thrust; must be < 90 %")

    # --- derived arrays (float64, C order); cheap, computed on demand -------------
    @property
    def inertia(self) -> np.ndarray:
        ixx, iyy, izz = self.inertia_kg_m2
        ixy, ixz, iyz = self.inertia_products_kg_m2
        return np.array([[ixx, -ixy, -ixz], [-ixy, iyy, -iyz], [-ixz, -iyz, izz]], dtype=float)

    @property
    def drag_lin(self) -> np.ndarray:
        return np.diag(np.asarray(self.drag_lin_n_s_m, dtype=float))

    @property
    def drag_rot(self) -> np.ndarray:
        return np.diag(np.asarray(self.drag_rot_n_m_s_rad, dtype=float))

    @property
    def rotor_xy_m(self) -> np.ndarray:
        return np.array([[r.x_m, r.y_m] for r in self.rotors], dtype=float)

    @property
    def spins(self) -> np.ndarray:
        return np.array([r.spin for r in self.rotors], dtype=float)

    @property
    def n_rotors(self) -> int:
        return len(self.rotors)

    def with_changes(self, **kw) -> "VehicleConfig":
        """A copy with some fields replaced (e.g. a payload changes the mass)."""
        from dataclasses import replace

        return replace(self, **kw)


def vehicle_from_dict(data: dict, file=None) -> VehicleConfig:
    return build(VehicleConfig, data, file=file)


def load_vehicle(path: str | Path | None = None) -> VehicleConfig:
    """Load and validate a vehicle TOML file (top-level keys are the fields).

    ``path`` is a file or a name (:func:`pmrac_mav.resources.find`); ``None``
    is the default vehicle.
    """
    from ..resources import find_vehicle

    path = find_vehicle(path)
    return vehicle_from_dict(load_toml(path), file=path)
