"""The predictors' loop delay (``[adaptive] loop_delay_s``, ``run/fly --loop-delay``).

A measurement that reaches the controller ``D`` after the command that shaped it must be
compared with the thrust applied then: :func:`pmrac_mav.core.step.applied_thrust` integrates
the motor lag over the commands in force ``D`` earlier.
"""

import dataclasses
import math

import numpy as np
import pytest

from pmrac_mav.config.controller import AdaptiveConfig, ControllerConfig
from pmrac_mav.config.scenario import load_scenario
from pmrac_mav.controller import Controller
from pmrac_mav.core import layout as L
from pmrac_mav.core.step import applied_thrust
from pmrac_mav.sim.runner import result_json, simulate

from conftest import ROOT


def _reference_mean(cmds, t_sent, s_init, tau, delay, t0, t1):
    """Mean over (t0, t1] of a first-order lag (τ) driven by cmds[j] from t_sent[j] + delay on,
    integrated exactly between the switch times (before the first command the lag holds ``s_init``)."""
    switches = [tj + delay for tj in t_sent]
    edges = sorted({x for x in switches if x < t1} | {t0, t1})
    s, acc, x = s_init, 0.0, min(edges)
    for b in edges:
        if b <= x:
            continue
        on = [j for j, sw in enumerate(switches) if sw <= x]
        u = cmds[on[-1]] if on else s
        a_h = math.exp(-(b - x) / tau)
        if x >= t0:
            acc += u * (b - x) + (s - u) * tau * (1.0 - a_h)
        s, x = u + (s - u) * a_h, b
    return acc / (t1 - t0)


@pytest.mark.parametrize("delay", [0.0, 0.004, 0.0105, 0.03])
def test_applied_thrust_is_the_lag_of_the_delayed_commands(vehicle, delay):
    ctrl = Controller(vehicle, ControllerConfig(adaptive=AdaptiveConfig(loop_delay_s=delay)), "hierarchical")
    S, P = ctrl.S, ctrl.P
    tau, dt, n = float(P[L.P_TAU_M]), 0.004, 4
    rng = np.random.default_rng(3)
    cmds = rng.uniform(0.5, 4.5, size=(14, n))
    S[L.S_SLAG:L.S_SLAG + n] = 2.0
    S[L.S_U:L.S_U + n] = 2.0      # the first step starts the lag at the command in force
    t_sent = []
    for k in range(len(cmds)):
        t = k * dt
        applied_thrust(S, P, t, 0.0 if k == 0 else dt, n, k == 0)
        if k >= 1:
            t0 = t - dt
            for i in (0, 3):
                ref = _reference_mean([c[i] for c in cmds[:k]], t_sent, 2.0, tau, delay, t0, t)
                assert S[L.S_SAVG + i] == pytest.approx(ref, abs=1e-6), (k, i)
        S[L.S_U:L.S_U + n] = cmds[k]
        t_sent.append(t)


def test_zero_delay_keeps_the_undelayed_model(vehicle):
    """loop_delay_s = 0 is the model the predictors always had (bit-identical flights elsewhere)."""
    ctrl = Controller(vehicle, ControllerConfig(), "unified")
    S, P = ctrl.S, ctrl.P
    tau = float(P[L.P_TAU_M])
    S[L.S_SLAG:L.S_SLAG + 4] = 1.0
    S[L.S_U:L.S_U + 4] = 3.0
    applied_thrust(S, P, 0.01, 0.002, 4, False)
    a = math.exp(-0.002 / tau)
    assert S[L.S_SLAG] == 3.0 + (1.0 - 3.0) * a
    assert S[L.S_SAVG] == 3.0 + (1.0 - 3.0) * tau / 0.002 * (1.0 - a)


def _delayed_thesis(delay_s):
    """configs/scenarios/delay/thesis_rotor3_wind_100hz_10ms.toml (100 Hz loops, every sensor 10 ms late), 40 s."""
    sc = dataclasses.replace(load_scenario(ROOT / "configs/scenarios/delay/thesis_rotor3_wind_100hz_10ms.toml"),
                             duration_s=40.0)
    cfg = ControllerConfig(adaptive=AdaptiveConfig(loop_delay_s=delay_s))
    return result_json(simulate(sc, "hierarchical", cfg))


def test_matched_loop_delay_restores_the_effectiveness_estimate():
    """100 Hz loops, every sensor 10 ms late (what the DDS path through PX4 adds): with the delay
    unmodelled λ̂ scatters; with loop_delay_s = 10 ms it is as close as without any delay."""
    off, on = _delayed_thesis(0.0), _delayed_thesis(0.01)
    assert not off["crashed"] and not on["crashed"]
    err_off, err_on = max(off["lambda_err_max_after_5s"]), max(on["lambda_err_max_after_5s"])
    assert err_on < 0.5 * err_off, (err_on, err_off)
    assert err_on < 0.04
