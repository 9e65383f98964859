"""Controller configuration: baseline gains (DESIGN §4) and adaptive settings (§5, §6).

The defaults are the tuned baseline of the default vehicle
(configs/controllers/default.toml repeats them with comments); the adaptive
architectures use exactly the same baseline gains.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from .schema import build, load_toml, param

ARCHITECTURES = ("baseline", "unified", "hierarchical")
PARAMETRISATIONS = ("diagonal", "full", "symmetric")


@dataclass(frozen=True, kw_only=True)
class PositionGains:
    """Outer loop, thesis (14): P on position, PI on velocity (NED)."""

    kp: tuple[float, ...] = param((1.8, 1.8, 2.0), unit="1/s", lo=0.0, hi=50.0, shape=3, doc="K_p, N E D")
    kv: tuple[float, ...] = param((4.5, 4.5, 6.0), unit="N s/m", lo=0.0, hi=500.0, shape=3, doc="K_v")
    kiv: tuple[float, ...] = param((0.6, 0.6, 4.0), unit="N/m", lo=0.0, hi=500.0, shape=3, doc="K_iv")
    integrator_limit_n: tuple[float, ...] = param(
        (7.0, 7.0, 7.0), unit="N", lo=0.0, hi=1000.0, shape=3,
        doc="anti-windup clamp on the integral force |K_iv x_iv|"
    )
    vel_max_xy_m_s: float = param(5.0, unit="m/s", lo=0.1, hi=50.0, doc="sat_vmax, horizontal")
    vel_max_z_m_s: float = param(3.0, unit="m/s", lo=0.1, hi=20.0, doc="sat_vmax, vertical")
    tilt_max_deg: float = param(45.0, unit="deg", lo=5.0, hi=80.0, doc="tilt limit of b3_d (PX4 MPC_TILTMAX_AIR)")
    thrust_max_frac: float = param(0.9, lo=0.2, hi=1.0, doc="sat_fmax: |f_c| <= frac * n * T_max")
    thrust_min_frac: float = param(0.08, lo=0.0, hi=0.5, doc="minimum collective thrust in flight")


@dataclass(frozen=True, kw_only=True)
class AttitudeGains:
    """Attitude loop (PX4 AttitudeControl style) and rate loop, thesis (15)."""

    k_att: tuple[float, ...] = param((7.0, 7.0, 3.0), unit="1/s", lo=0.0, hi=50.0, shape=3, doc="roll pitch yaw")
    rate_max_rad_s: tuple[float, ...] = param(
        (4.0, 4.0, 2.0), unit="rad/s", lo=0.1, hi=30.0, shape=3, doc="limit on w_c"
    )
    kw: tuple[float, ...] = param((0.30, 0.30, 0.20), unit="N m s/rad", lo=0.0, hi=50.0, shape=3, doc="K_w")
    kiw: tuple[float, ...] = param((0.30, 0.30, 0.10), unit="N m/rad", lo=0.0, hi=50.0, shape=3, doc="K_iw")
    integrator_limit_n_m: tuple[float, ...] = param(
        (0.4, 0.4, 0.1), unit="N m", lo=0.0, hi=100.0, shape=3,
        doc="anti-windup clamp on the integral torque |K_iw x_iw|"
    )
    rate_ff_tau_s: float = param(
        0.0, unit="s", lo=0.0, hi=1.0, doc="filter of the J w_c_dot feed-forward; 0 disables it"
    )


@dataclass(frozen=True, kw_only=True)
class SubsystemAdaptation:
    """Predictor and update-law gains of one subsystem (attitude or position)."""

    k_pred: tuple[float, ...] = param(unit="1/s", lo=0.0, hi=1e4, shape=3, doc="K_pred (L = A + K_pred)")
    gamma_theta_ap: tuple[float, ...] = param(lo=0.0, hi=1e6, shape=3, doc="diagonal Γ for θ_Ap (damping mismatch)")
    gamma_theta_d: tuple[float, ...] = param(lo=0.0, hi=1e6, shape=3, doc="diagonal Γ for θ_d (disturbance)")
    gamma_lambda: float = param(unit="", lo=0.0, hi=1e6, doc="Γ for the effectiveness estimate")
    theta_ap_max: float = param(unit="", lo=1e-6, hi=1e6, doc="projection bound |θ_Ap|")
    theta_d_max: float = param(unit="N or N m", lo=1e-6, hi=1e6, doc="projection bound |θ_d|")
    dead_zone: float = param(0.0, unit="rad/s or m/s", lo=0.0, hi=10.0,
                             doc="freeze the laws while |e| is below this (0 = off)")


@dataclass(frozen=True, kw_only=True)
class AdaptiveConfig:
    """P-MRAC settings (DESIGN §5) shared by `unified` and `hierarchical`."""

    parametrisation: str = param(
        "symmetric", choices=PARAMETRISATIONS, doc="attitude effectiveness parametrisation (§5.3)"
    )
    attitude: SubsystemAdaptation = param(
        default_factory=lambda: SubsystemAdaptation(
            k_pred=(40.0, 40.0, 40.0), gamma_theta_ap=(0.0, 0.0, 0.0), gamma_theta_d=(2e-4, 2e-4, 2e-4),
            gamma_lambda=1.0, theta_ap_max=0.05, theta_d_max=0.5,
        ),
        doc="attitude subsystem (§5.1)",
    )
    position: SubsystemAdaptation = param(
        default_factory=lambda: SubsystemAdaptation(
            k_pred=(5.0, 5.0, 5.0), gamma_theta_ap=(0.0, 0.0, 0.0), gamma_theta_d=(1200.0, 1200.0, 5.0),
            gamma_lambda=1.0, theta_ap_max=2.0, theta_d_max=8.0,
        ),
        doc="position subsystem (§5.2)",
    )
    projection_eps: float = param(0.1, lo=1e-3, hi=1.0, doc="ε of the projection operator")
    lambda_min: float = param(0.05, lo=0.0, hi=0.9, doc="lower saturation of every λ̂")
    lambda_max: float = param(1.2, lo=1.0, hi=5.0, doc="upper saturation of every λ̂")
    inverse_threshold: float = param(0.1, lo=1e-4, hi=0.9, doc="1/λ̂ := 0 below this (19)")
    sigma_mod: float = param(0.0, lo=0.0, hi=100.0, doc="σ-modification leakage (off: 0)")
    e_mod: float = param(0.0, lo=0.0, hi=100.0, doc="e-modification leakage (off: 0)")
    motor_lag_model: bool = param(
        True, doc="drive predictors with the motor-lag model of the sent thrusts (vehicle tau_m)"
    )
    allocation_lambda_floor: float = param(
        0.5, lo=0.05, hi=1.0, doc="floor of the effectiveness the allocator acts on (the estimate itself "
                                  "keeps lambda_min): a rotor estimated lost gets at most 1/floor of its share"
    )
    cancel_bandwidth_rad_s: float = param(
        0.0, unit="rad/s", lo=0.0, hi=1000.0, doc="low-pass through which θ̂_d,pos enters f_c (0 = off)"
    )
    lambda_horizontal_weight: float = param(
        0.0, lo=0.0, hi=1.0, doc="weight of the horizontal predictor error in the thrust-channel λ̂ law "
                                 "(0: the collective learns from the vertical channel only)"
    )
    vertical_disturbance_leak_1_s: float = param(
        0.5, unit="1/s", lo=0.0, hi=10.0, doc="leakage of the vertical disturbance estimate θ̂_d,pos,D towards 0"
    )


@dataclass(frozen=True, kw_only=True)
class ControllerConfig:
    """Everything the controller needs besides the vehicle."""

    position: PositionGains = param(default_factory=PositionGains, doc="outer loop")
    attitude: AttitudeGains = param(default_factory=AttitudeGains, doc="attitude and rate loops")
    adaptive: AdaptiveConfig = param(default_factory=AdaptiveConfig, doc="P-MRAC")
    dt_min_s: float = param(1e-4, unit="s", lo=1e-6, hi=0.01, doc="clamp of measured dt")
    dt_max_s: float = param(0.05, unit="s", lo=0.001, hi=1.0, doc="clamp of measured dt")

    def validate(self, file=None, prefix=""):
        from .schema import ConfigError

        if self.dt_min_s >= self.dt_max_s:
            raise ConfigError(file, "dt_min_s", f"must be below dt_max_s ({self.dt_max_s})")
        a = self.adaptive
        if a.lambda_min >= a.lambda_max:
            raise ConfigError(file, "adaptive.lambda_min", f"must be below lambda_max ({a.lambda_max})")


def controller_from_dict(data: dict, file=None) -> ControllerConfig:
    return build(ControllerConfig, data, file=file)


def load_controller_config(path: str | Path | None) -> ControllerConfig:
    """Load a controller TOML file (a path or a name, :func:`pmrac_mav.resources.find`);
    ``None`` gives the defaults."""
    if path is None:
        return ControllerConfig()
    from ..resources import find_controller

    path = find_controller(path)
    return controller_from_dict(load_toml(path), file=path)
