"""Controller configuration: baseline gains (DESIGN §4) and adaptive settings (§5, §6).

Every gain that depends on the vehicle (baseline K's, predictor ``K_pred``,
Γ's, projection bounds) defaults to ``None``: it is then derived from the
vehicle's physics and the user-facing targets of :class:`GainTargets`
(:func:`pmrac_mav.model.gains.resolve`, equations in docs/GAINS.md).  A value
given in a controller file overrides its derivation.  The default targets
reproduce the tuned gains of the default vehicle (PX4 SIH quad-X); the
adaptive architectures use exactly the same baseline gains.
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

    kp: tuple[float, ...] | None = param(None, unit="1/s", lo=0.0, hi=50.0, shape=3,
                                         doc="K_p, N E D (absent: derived)")
    kv: tuple[float, ...] | None = param(None, unit="N s/m", lo=0.0, hi=5000.0, shape=3, doc="K_v (absent: derived)")
    kiv: tuple[float, ...] | None = param(None, unit="N/m", lo=0.0, hi=5000.0, shape=3,
                                          doc="K_iv (absent: derived)")
    integrator_limit_n: tuple[float, ...] | None = param(
        None, unit="N", lo=0.0, hi=10000.0, shape=3,
        doc="anti-windup clamp on the integral force |K_iv x_iv| (absent: derived)"
    )
    vel_max_xy_m_s: float = param(5.0, unit="m/s", lo=0.1, hi=50.0, doc="sat_vmax, horizontal")
    vel_max_z_m_s: float = param(3.0, unit="m/s", lo=0.1, hi=20.0, doc="sat_vmax, vertical")
    tilt_max_deg: float = param(45.0, unit="deg", lo=5.0, hi=80.0, doc="tilt limit of b3_d (PX4 MPC_TILTMAX_AIR)")
    thrust_max_frac: float = param(0.9, lo=0.2, hi=1.0, doc="sat_fmax: |f_c| <= frac * n * T_max")
    thrust_min_frac: float = param(0.08, lo=0.0, hi=0.5, doc="minimum collective thrust in flight")


@dataclass(frozen=True, kw_only=True)
class AttitudeGains:
    """Attitude loop (PX4 AttitudeControl style) and rate loop, thesis (15)."""

    k_att: tuple[float, ...] | None = param(None, unit="1/s", lo=0.0, hi=50.0, shape=3,
                                            doc="roll pitch yaw (absent: derived)")
    rate_max_rad_s: tuple[float, ...] = param(
        (4.0, 4.0, 2.0), unit="rad/s", lo=0.1, hi=30.0, shape=3, doc="limit on w_c"
    )
    kw: tuple[float, ...] | None = param(None, unit="N m s/rad", lo=0.0, hi=50.0, shape=3,
                                         doc="K_w (absent: derived)")
    kiw: tuple[float, ...] | None = param(None, unit="N m/rad", lo=0.0, hi=50.0, shape=3,
                                          doc="K_iw (absent: derived)")
    integrator_limit_n_m: tuple[float, ...] | None = param(
        None, unit="N m", lo=0.0, hi=100.0, shape=3,
        doc="anti-windup clamp on the integral torque |K_iw x_iw| (absent: derived)"
    )
    rate_ff_tau_s: float = param(
        0.0, unit="s", lo=0.0, hi=1.0, doc="filter of the J w_c_dot feed-forward; 0 disables it"
    )


@dataclass(frozen=True, kw_only=True)
class SubsystemAdaptation:
    """Predictor and update-law gains of one subsystem (attitude or position)."""

    k_pred: tuple[float, ...] | None = param(None, unit="1/s", lo=0.0, hi=1e4, shape=3,
                                             doc="K_pred (L = A + K_pred; absent: derived)")
    gamma_theta_ap: tuple[float, ...] = param((0.0, 0.0, 0.0), lo=0.0, hi=1e6, shape=3,
                                              doc="diagonal Γ for θ_Ap (damping mismatch; 0: off)")
    gamma_theta_d: tuple[float, ...] | None = param(None, lo=0.0, hi=1e7, shape=3,
                                                    doc="diagonal Γ for θ_d (disturbance; absent: derived)")
    gamma_lambda: float | None = param(None, unit="", lo=0.0, hi=1e6,
                                       doc="Γ for the effectiveness estimate (absent: derived)")
    theta_ap_max: float = param(unit="", lo=1e-6, hi=1e6, doc="projection bound |θ_Ap|")
    theta_d_max: float | None = param(None, unit="N or N m", lo=1e-6, hi=1e6,
                                      doc="projection bound |θ_d| (absent: derived)")
    dead_zone: float = param(0.0, unit="rad/s or m/s", lo=0.0, hi=10.0,
                             doc="freeze the laws while |e| is below this (0 = off)")


@dataclass(frozen=True, kw_only=True)
class AdaptiveConfig:
    """P-MRAC settings (DESIGN §5) shared by `unified` and `hierarchical`."""

    parametrisation: str = param(
        "symmetric", choices=PARAMETRISATIONS, doc="attitude effectiveness parametrisation (§5.3)"
    )
    attitude: SubsystemAdaptation = param(
        default_factory=lambda: SubsystemAdaptation(theta_ap_max=0.05),
        doc="attitude subsystem (§5.1)",
    )
    position: SubsystemAdaptation = param(
        default_factory=lambda: SubsystemAdaptation(theta_ap_max=2.0),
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
    loop_delay_s: float = param(
        0.0, unit="s", lo=0.0, hi=0.1,
        doc="latency from sending a command to seeing its effect in the measurements, beyond the sample "
            "hold (transport + autopilot + estimator); the predictors compare each measurement with the "
            "thrusts applied that long before (0: none, the in-process default)")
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
class GainTargets:
    """User-facing targets from which absent gains are derived (docs/GAINS.md; pairs are
    (horizontal, vertical) for the position loop and (roll/pitch, yaw) for the attitude loops).

    The defaults are the closed-loop figures of the tuned gains on the PX4 SIH quad-X, so the
    derivation reproduces them there (1 kg, J = diag(0.025, 0.025, 0.030), 4 × 5 N, τ_m 0.05 s).
    """

    position_bandwidth_rad_s: tuple[float, ...] = param(
        (1.8, 2.0), unit="rad/s", lo=0.01, hi=50.0, shape=2, doc="ω_p: K_p = ω_p (position loop)")
    velocity_bandwidth_rad_s: tuple[float, ...] = param(
        (5.5, 7.0), unit="rad/s", lo=0.05, hi=200.0, shape=2, doc="ω_v: K_v = m ω_v - D_fv (velocity loop)")
    velocity_integral_time_s: tuple[float, ...] = param(
        (7.5, 1.5), unit="s", lo=0.01, hi=1000.0, shape=2, doc="T_iv: K_iv = K_v / T_iv")
    velocity_integral_limit_frac: float = param(
        0.35, lo=0.0, hi=1.0, doc="|K_iv x_iv| <= frac · n T_max (total thrust)")
    attitude_bandwidth_rad_s: tuple[float, ...] = param(
        (7.0, 3.0), unit="rad/s", lo=0.01, hi=100.0, shape=2, doc="ω_att: K_att = ω_att")
    rate_bandwidth_rad_s: tuple[float, ...] = param(
        (13.0, 7.5), unit="rad/s", lo=0.1, hi=500.0, shape=2,
        doc="ω_w: K_w = J ω_w - D_tw, capped at rate_motor_limit / τ_m")
    rate_motor_limit: float = param(
        1.0, lo=0.05, hi=10.0, doc="ω_w τ_m at most this (phase margin ≥ 45° against the motor lag)")
    rate_integral_time_s: tuple[float, ...] = param(
        (1.0, 2.0), unit="s", lo=0.01, hi=1000.0, shape=2, doc="T_iw: K_iw = K_w / T_iw")
    rate_integral_limit_frac: tuple[float, ...] = param(
        (0.2, 0.5), lo=0.0, hi=1.0, shape=2, doc="|K_iw x_iw| <= frac · torque authority of the axis")
    position_predictor_rad_s: tuple[float, ...] = param(
        (5.0, 5.0), unit="rad/s", lo=0.0, hi=1e4, shape=2, doc="K_pred of the velocity predictor")
    position_disturbance_time_s: tuple[float, ...] = param(
        (0.004166666666666667, 1.0), unit="s", lo=1e-5, hi=1e6, shape=2,
        doc="τ_d: Γ_d,pos = m² K_pred / τ_d (the disturbance estimate's time constant)")
    position_effectiveness_time_s: float = param(
        0.20796423100200953, unit="s", lo=1e-5, hi=1e6,
        doc="τ_λ: Γ_λ,pos = K_pred,D n / (τ_λ g²) (the collective effectiveness' time constant)")
    attitude_predictor_rad_s: tuple[float, ...] = param(
        (40.0, 40.0), unit="rad/s", lo=0.0, hi=1e4, shape=2, doc="K_pred of the body-rate predictor")
    attitude_disturbance_time_s: tuple[float, ...] = param(
        (125.0, 180.0), unit="s", lo=1e-5, hi=1e7, shape=2, doc="τ_d: Γ_d,att,i = J_ii² K_pred / τ_d")
    attitude_effectiveness_time_s: float = param(
        0.012952789474173604, unit="s", lo=1e-6, hi=1e6,
        doc="τ_λ: Γ_λ,att = K_pred / (τ_λ Σ_i |J⁻¹ W_M,i|² s_h²) (the per-rotor effectiveness' time constant)")
    quiet_predictor_rad_s: float = param(
        0.0, unit="rad/s", lo=0.0, hi=1e4,
        doc="K_pred of a quiet horizontal disturbance estimator used in f_c while the fast one's error is "
            "sensor noise (0: off, the fast estimate always)")
    quiet_disturbance_time_s: float = param(
        0.08, unit="s", lo=1e-4, hi=1e4, doc="its τ_d: Γ_q = m² K_pred,q / τ_d")
    velocity_noise_m_s: float = param(
        0.01, unit="m/s", lo=1e-5, hi=10.0, doc="the velocity measurement's noise (1 sigma), for the switch")
    fast_trigger_sigmas: float = param(
        6.0, lo=1.0, hi=100.0, doc="the fast estimate takes over when |e_NE| > this many velocity-noise sigmas")
    fast_hold_s: float = param(0.5, unit="s", lo=0.0, hi=100.0, doc="… and keeps f_c this long after the trigger")
    fast_release_s: float = param(0.1, unit="s", lo=0.0, hi=100.0,
                                  doc="time constant of the hand-back to the quiet estimate")
    position_disturbance_bound_frac: float = param(
        0.4, lo=0.0, hi=2.0, doc="|θ̂_d,pos| <= frac · n T_max")
    attitude_disturbance_bound_frac: float = param(
        0.25, lo=0.0, hi=2.0, doc="|θ̂_d,att| <= frac · the smaller roll/pitch torque authority")


@dataclass(frozen=True, kw_only=True)
class ControllerConfig:
    """Everything the controller needs besides the vehicle."""

    targets: GainTargets = param(default_factory=GainTargets, doc="targets of the gain derivation")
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
