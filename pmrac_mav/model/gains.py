"""Controller gains derived from the vehicle's physics and a few user-facing targets (docs/GAINS.md).

Every gain of :class:`~pmrac_mav.config.controller.ControllerConfig` that is
absent (``None``) is derived here from the vehicle (mass ``m``, inertia ``J``,
rotor geometry ``W_M``, thrust limit ``T_max``, motor time constant ``τ_m``,
drag ``D_fv``, ``D_tw``, rotor count ``n``) and the targets of
:class:`~pmrac_mav.config.controller.GainTargets`; a gain given in the
controller file is used as it is.  Nothing here depends on the allocation:
the quantities used are the total thrust ``n T_max``, the torque authority of
each axis ``A_k = ½ Σ_i |W_M[k, i]| T_max`` (half the rotors at full thrust,
the others at zero), the hover thrust per rotor ``s_h = m g / n`` and
``J⁻¹ W_M`` — so the same equations hold for 4, 6 or 8 rotors.

Baseline (DESIGN §4, thesis (14)–(15)), per axis, a cascade of first-order
loops whose bandwidths are the targets:

- position P loop ``v_c = -K_p e_p``:           ``K_p = ω_p``
- velocity PI loop on ``m v̇ = f - D_fv v``:     ``K_v = m ω_v - D_fv``,  ``K_iv = K_v / T_iv``
  (closed loop ``m s² + (K_v + D_fv) s + K_v K_p`` without the integrator:
  ``ω_n = √(K_v K_p / m)``, ``ζ = (K_v + D_fv) / (2 m ω_n)``, reported by :func:`figures`)
- attitude P loop ``w_c = 2 K_att q_e``:        ``K_att = ω_att``
- rate PI loop on ``J ẇ = τ - D_tw w``:          ``K_w = J_ii ω_w - D_tw``, ``K_iw = K_w / T_iw``,
  with ``ω_w ≤ c / τ_m`` (``c`` = ``rate_motor_limit``, 1: the rate loop's
  crossover at the motor pole keeps ≥ 45° of phase margin)
- anti-windup clamps: ``|K_iv x_iv| ≤ f_i n T_max``, ``|K_iw x_iw| ≤ f_w A_k``.

Adaptive (DESIGN §5).  Each update law with the predictor error
``e' = -K_pred e + B θ̃`` and ``θ̂' = Γ Bᵀ e`` is the second-order estimator
``θ̂ = Γ|B|² / (s² + K_pred s + Γ|B|²) θ`` of natural frequency
``ω_e = √(Γ|B|²)`` and damping ``ζ_e = K_pred / (2 ω_e)``; below ``ω_e`` it is
a first-order lag of time constant ``τ = K_pred / (Γ |B|²)``.  The targets are
``K_pred`` (predictor bandwidth, rad/s) and ``τ`` (adaptation time constant,
s), so:

- position disturbance (``B = 1/m``):      ``Γ_d,pos = m² K_pred / τ_d``
- attitude disturbance (``B = J⁻¹``):      ``Γ_d,att,i = J_ii² K_pred / τ_d``
- collective effectiveness (thrust channel, ``|B|² = Σ_i (s_h/m)² = g²/n``):
  ``Γ_λ,pos = K_pred,D n / (τ_λ g²)``
- per-rotor effectiveness (attitude channel, ``|B|² = Σ_i |J⁻¹ W_M,i|² s_h²``):
  ``Γ_λ,att = K_pred,att / (τ_λ Σ_i |J⁻¹ W_M,i|² s_h²)``
- projection bounds: ``|θ̂_d,pos| ≤ b_p n T_max``, ``|θ̂_d,att| ≤ b_a min(A_roll, A_pitch)``.

With these the estimators have the same bandwidths on every vehicle (the
previous per-vehicle normalisation to the reference quad is a special case).
The position disturbance estimate's output noise for white velocity noise of
standard deviation ``σ_v`` sampled every ``Δt`` is
``σ_θ = m σ_v √(Δt / (2 K_pred)) / τ_d`` (N), reported by :func:`figures`:
the price of a fast ``τ_d`` (docs/GAINS.md, "motor chatter").
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np

from ..config.controller import ControllerConfig, GainTargets
from ..config.vehicle import VehicleConfig
from ..core.constants import G
from . import effectiveness as eff

ORIGIN_FILE = "controller file"


@dataclass(frozen=True)
class Gain:
    """One resolved gain: its value, unit and where it comes from."""

    key: str                  # dotted config key, e.g. "position.kv"
    value: tuple | float
    unit: str
    origin: str               # "derived (target …)" or "controller file"


def torque_authority(vehicle: VehicleConfig) -> np.ndarray:
    """``A_k = ½ Σ_i |W_M[k, i]| T_max`` (N m) for roll, pitch, yaw: any rotor count."""
    return 0.5 * np.abs(eff.moment_map(vehicle)).sum(axis=1) * vehicle.thrust_max_n


def hover_thrust_per_rotor(vehicle: VehicleConfig) -> float:
    """``s_h = m g / n`` (N)."""
    return vehicle.mass_kg * G / vehicle.n_rotors


def attitude_lambda_metric(vehicle: VehicleConfig) -> float:
    """``Σ_i |J⁻¹ W_M[:, i]|² s_h²`` (1/s²): the attitude λ̂ law's loop gain per unit Γ in hover."""
    g = np.linalg.solve(vehicle.inertia, eff.moment_map(vehicle)) * hover_thrust_per_rotor(vehicle)
    return float((g ** 2).sum())


def position_lambda_metric(vehicle: VehicleConfig) -> float:
    """``Σ_i (s_h / m)² = g² / n`` (m²/s⁴ per N², i.e. 1/s² per Γ): the thrust-channel λ̂ law's loop gain."""
    return G * G / vehicle.n_rotors


def rate_bandwidth(vehicle: VehicleConfig, t: GainTargets) -> tuple[tuple[float, float], str]:
    """``ω_w`` (roll/pitch, yaw) after the motor-lag cap ``ω_w ≤ c / τ_m``, and a note when it binds."""
    cap = t.rate_motor_limit / vehicle.motor_tau_s if vehicle.motor_tau_s > 0 else math.inf
    w = tuple(min(x, cap) for x in t.rate_bandwidth_rad_s)
    note = ""
    if any(x > cap for x in t.rate_bandwidth_rad_s):
        note = (f"rate bandwidth capped at {cap:.3g} rad/s = {t.rate_motor_limit:g} / tau_m "
                f"(motor time constant {vehicle.motor_tau_s:g} s)")
    return w, note


def _derive(vehicle: VehicleConfig, t: GainTargets) -> dict[str, tuple[object, str, str]]:
    """Every derivable gain: key -> (value, unit, the targets it comes from)."""
    m = vehicle.mass_kg
    J = np.diag(vehicle.inertia)
    D = np.asarray(vehicle.drag_lin_n_s_m, dtype=float)
    Dw = np.asarray(vehicle.drag_rot_n_m_s_rad, dtype=float)
    total = vehicle.n_rotors * vehicle.thrust_max_n
    A = torque_authority(vehicle)
    wp_h, wp_v = t.position_bandwidth_rad_s
    wv = np.array([t.velocity_bandwidth_rad_s[0]] * 2 + [t.velocity_bandwidth_rad_s[1]])
    tiv = np.array([t.velocity_integral_time_s[0]] * 2 + [t.velocity_integral_time_s[1]])
    # K_v = m ω_v - D_fv, at least a tenth of m ω_v (a vehicle whose drag alone exceeds the target)
    kv = np.maximum(m * wv - D, 0.1 * m * wv)
    ww, _ = rate_bandwidth(vehicle, t)
    wwv = np.array([ww[0], ww[0], ww[1]])
    kw = np.maximum(J * wwv - Dw, 0.1 * J * wwv)
    tiw = np.array([t.rate_integral_time_s[0]] * 2 + [t.rate_integral_time_s[1]])
    watt = t.attitude_bandwidth_rad_s
    fw = np.array([t.rate_integral_limit_frac[0]] * 2 + [t.rate_integral_limit_frac[1]])
    kp_pos = np.array([t.position_predictor_rad_s[0]] * 2 + [t.position_predictor_rad_s[1]])
    td_pos = np.array([t.position_disturbance_time_s[0]] * 2 + [t.position_disturbance_time_s[1]])
    kp_att = np.array([t.attitude_predictor_rad_s[0]] * 2 + [t.attitude_predictor_rad_s[1]])
    td_att = np.array([t.attitude_disturbance_time_s[0]] * 2 + [t.attitude_disturbance_time_s[1]])

    def vec(a):
        return tuple(float(x) for x in a)

    return {
        "position.kp": (vec([wp_h, wp_h, wp_v]), "1/s", "K_p = ω_p; position_bandwidth_rad_s"),
        "position.kv": (vec(kv), "N s/m", "K_v = m ω_v - D_fv; velocity_bandwidth_rad_s"),
        "position.kiv": (vec(kv / tiv), "N/m", "K_iv = K_v / T_iv; velocity_integral_time_s"),
        "position.integrator_limit_n": (vec([t.velocity_integral_limit_frac * total] * 3), "N",
                                        "frac · n T_max; velocity_integral_limit_frac"),
        "attitude.k_att": (vec([watt[0], watt[0], watt[1]]), "1/s", "K_att = ω_att; attitude_bandwidth_rad_s"),
        "attitude.kw": (vec(kw), "N m s/rad", "K_w = J ω_w - D_tw; rate_bandwidth_rad_s, rate_motor_limit"),
        "attitude.kiw": (vec(kw / tiw), "N m/rad", "K_iw = K_w / T_iw; rate_integral_time_s"),
        "attitude.integrator_limit_n_m": (vec(fw * A), "N m", "frac · A_k; rate_integral_limit_frac"),
        "adaptive.position.k_pred": (vec(kp_pos), "1/s", "position_predictor_rad_s"),
        "adaptive.position.gamma_theta_d": (vec(m * m * kp_pos / td_pos), "kg²/s²",
                                            "Γ = m² K_pred / τ_d; position_disturbance_time_s"),
        "adaptive.position.gamma_lambda": (
            float(kp_pos[2] / (t.position_effectiveness_time_s * position_lambda_metric(vehicle))), "s²/m²",
            "Γ = K_pred,D n / (τ_λ g²); position_effectiveness_time_s"),
        "adaptive.position.theta_d_max": (float(t.position_disturbance_bound_frac * total), "N",
                                          "frac · n T_max; position_disturbance_bound_frac"),
        "adaptive.attitude.k_pred": (vec(kp_att), "1/s", "attitude_predictor_rad_s"),
        "adaptive.attitude.gamma_theta_d": (vec(J * J * kp_att / td_att), "kg² m⁴/s²",
                                            "Γ = J_ii² K_pred / τ_d; attitude_disturbance_time_s"),
        "adaptive.attitude.gamma_lambda": (
            float(kp_att[0] / (t.attitude_effectiveness_time_s * attitude_lambda_metric(vehicle))), "s²",
            "Γ = K_pred / (τ_λ Σ|J⁻¹W_M,i|² s_h²); attitude_effectiveness_time_s"),
        "adaptive.attitude.theta_d_max": (float(t.attitude_disturbance_bound_frac * min(A[0], A[1])), "N m",
                                          "frac · min(A_roll, A_pitch); attitude_disturbance_bound_frac"),
    }


def quiet_estimator(vehicle: VehicleConfig, t: GainTargets) -> tuple[float, float, float, float, float]:
    """``(K_pred,q, Γ_q, e_trigger, hold, release)`` of the quiet horizontal disturbance estimator.

    ``Γ_q = m² K_pred,q / τ_q`` (as the fast one); the fast estimate enters ``f_c`` when the fast
    predictor's horizontal error exceeds ``e_trigger = k σ_v`` (its innovation in hover is about
    1.5 σ_v per axis, so k = 6 is rarely reached by noise alone).  ``K_pred,q = 0``: off (zeros).
    """
    k = t.quiet_predictor_rad_s
    if k <= 0.0:
        return 0.0, 0.0, 0.0, 0.0, 0.0
    m = vehicle.mass_kg
    return (float(k), float(m * m * k / t.quiet_disturbance_time_s), float(t.fast_trigger_sigmas * t.velocity_noise_m_s),
            float(t.fast_hold_s), float(t.fast_release_s))


def _get(cfg, key: str):
    obj = cfg
    for part in key.split("."):
        obj = getattr(obj, part)
    return obj


def _set(cfg, key: str, value):
    head, _, rest = key.partition(".")
    if not rest:
        return replace(cfg, **{head: value})
    return replace(cfg, **{head: _set(getattr(cfg, head), rest, value)})


def resolve_with_origins(vehicle: VehicleConfig, config: ControllerConfig) -> tuple[ControllerConfig, list[Gain]]:
    """``config`` with every absent gain derived for ``vehicle``, and the origin of each gain."""
    derived = _derive(vehicle, config.targets)
    out = config
    table = []
    for key, (value, unit, why) in derived.items():
        given = _get(config, key)
        if given is None:
            out = _set(out, key, value)
            table.append(Gain(key, value, unit, f"derived ({why})"))
        else:
            table.append(Gain(key, given, unit, ORIGIN_FILE))
    return out, table


def resolve(vehicle: VehicleConfig, config: ControllerConfig) -> ControllerConfig:
    """``config`` with every absent (``None``) gain derived for ``vehicle``; given gains unchanged."""
    if not any(_get(config, k) is None for k in DERIVED_KEYS):
        return config
    return resolve_with_origins(vehicle, config)[0]


DERIVED_KEYS = (
    "position.kp", "position.kv", "position.kiv", "position.integrator_limit_n",
    "attitude.k_att", "attitude.kw", "attitude.kiw", "attitude.integrator_limit_n_m",
    "adaptive.position.k_pred", "adaptive.position.gamma_theta_d", "adaptive.position.gamma_lambda",
    "adaptive.position.theta_d_max",
    "adaptive.attitude.k_pred", "adaptive.attitude.gamma_theta_d", "adaptive.attitude.gamma_lambda",
    "adaptive.attitude.theta_d_max")
"""The config keys :func:`_derive` fills (the gains ``pmrac-mav gains`` lists)."""


def figures(vehicle: VehicleConfig, config: ControllerConfig, velocity_noise_m_s: float = 0.01,
            outer_hz: float = 100.0, inner_hz: float = 500.0) -> dict:
    """Closed-loop figures of a resolved configuration, and notes on what binds.

    - position loop (N/E and D, integrator neglected): ``ω_n = √(K_v K_p / m)``,
      ``ζ = (K_v + D_fv) / (2 m ω_n)``;
    - rate loop: ``ω_w = (K_w + D_tw) / J`` and ``ω_w τ_m``;
    - position disturbance estimator: ``ω_e = √Γ / m``, ``ζ_e = K_pred / (2 ω_e)``,
      ``τ_d = K_pred m² / Γ``, its noise ``σ_θ = m σ_v √(Δt / (2 K_pred)) Γ / m²``
      for white velocity noise ``σ_v`` at the outer rate, and ``ω_e Δt``
      (the forward-Euler law needs it well below 1).
    """
    c = resolve(vehicle, config)
    m = vehicle.mass_kg
    J = np.diag(vehicle.inertia)
    D = np.asarray(vehicle.drag_lin_n_s_m)
    Dw = np.asarray(vehicle.drag_rot_n_m_s_rad)
    kp, kv = np.asarray(c.position.kp), np.asarray(c.position.kv)
    wn = np.sqrt(kv * kp / m)
    zeta = (kv + D) / (2.0 * m * np.where(wn > 0, wn, 1.0))
    ww = (np.asarray(c.attitude.kw) + Dw) / J
    p = c.adaptive.position
    kpred, gam = np.asarray(p.k_pred), np.asarray(p.gamma_theta_d)
    we = np.sqrt(gam) / m
    dt = 1.0 / outer_hz
    with np.errstate(divide="ignore", invalid="ignore"):
        ze = np.where(we > 0, kpred / (2.0 * we), np.inf)
        td = np.where(gam > 0, kpred * m * m / gam, np.inf)
        noise = np.where(kpred > 0, m * velocity_noise_m_s * np.sqrt(dt / (2.0 * kpred)) * gam / (m * m), np.inf)
    notes = []
    _, note = rate_bandwidth(vehicle, c.targets)
    if note and config.attitude.kw is None:
        notes.append(note)
    if np.any(ww * vehicle.motor_tau_s > 1.0 + 1e-9):
        notes.append(f"rate bandwidth x tau_m = {np.max(ww * vehicle.motor_tau_s):.2f} > 1: "
                     "little phase margin against the motor lag")
    if np.any(we * dt > 0.5):
        notes.append(f"disturbance estimator omega_e dt = {np.max(we * dt):.2f} at {outer_hz:g} Hz: "
                     "near the forward-Euler limit")
    if np.any(ww > 0.1 * 2 * math.pi * inner_hz):
        notes.append(f"rate bandwidth above a tenth of the inner loop rate ({inner_hz:g} Hz)")
    k_q, g_q, e_q, hold_q, off_q = quiet_estimator(vehicle, c.targets)
    quiet = None
    if k_q > 0.0:
        w_q = math.sqrt(g_q) / m
        quiet = {"k_pred_1_s": k_q, "gamma": round(g_q, 6), "frequency_rad_s": round(w_q, 6),
                 "damping": round(k_q / (2.0 * w_q), 6), "trigger_m_s": e_q, "hold_s": hold_q, "release_s": off_q}
    hover = m * G / (vehicle.n_rotors * vehicle.thrust_max_n)
    r = lambda a: [float(round(x, 6)) for x in np.asarray(a, dtype=float)]  # noqa: E731
    return {
        "vehicle": vehicle.name, "n_rotors": vehicle.n_rotors, "hover_throttle": round(hover, 4),
        "torque_authority_n_m": r(torque_authority(vehicle)),
        "position_natural_frequency_rad_s": r(wn), "position_damping": r(zeta),
        "rate_bandwidth_rad_s": r(ww), "rate_bandwidth_x_tau_m": r(ww * vehicle.motor_tau_s),
        "disturbance_estimator_frequency_rad_s": r(we), "disturbance_estimator_damping": r(ze),
        "disturbance_time_constant_s": r(td), "disturbance_estimate_noise_n": r(noise),
        "quiet_disturbance_estimator": quiet,
        "velocity_noise_m_s": velocity_noise_m_s, "outer_hz": outer_hz, "inner_hz": inner_hz,
        "notes": notes,
    }


def gains_report(vehicle: VehicleConfig, config: ControllerConfig, **kw) -> dict:
    """What ``pmrac-mav gains`` prints: every derivable gain with origin, the targets, the figures."""
    _, table = resolve_with_origins(vehicle, config)
    t = config.targets
    return {
        "vehicle": vehicle.name,
        "gains": [{"key": g.key, "value": list(g.value) if isinstance(g.value, tuple) else g.value,
                   "unit": g.unit, "origin": g.origin} for g in table],
        "targets": {f.name: (list(v) if isinstance(v := getattr(t, f.name), tuple) else v) for f in fields(t)},
        "figures": figures(vehicle, config, **kw),
    }
