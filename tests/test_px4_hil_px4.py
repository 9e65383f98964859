"""Real PX4 SITL on the plant (PX4's external-simulator path), PX4's own controllers, no companion.

Needs a PX4 SITL build: ``PX4_SITL_DIR`` = a PX4-Autopilot checkout with
``build/px4_sitl_default`` (or that build directory). Each test boots its own
PX4 instance on free ports and ends it by PID. The numbers are printed
(``pytest -s``) — they are the measurements the README quotes.
"""

from __future__ import annotations

import json
import os
from dataclasses import replace
from pathlib import Path

import pytest

from pmrac_mav.config.scenario import load_scenario

pytestmark = [
    pytest.mark.px4,
    pytest.mark.skipif(not os.environ.get("PX4_SITL_DIR"),
                       reason="needs real PX4 SITL: set PX4_SITL_DIR to a PX4-Autopilot tree with "
                              "build/px4_sitl_default"),
]

SCEN = Path(__file__).resolve().parents[1] / "pmrac_mav" / "data" / "scenarios"


def _fly(name: str, **kw) -> dict:
    from sitl.px4_hil.flight import fly_px4

    res = fly_px4(load_scenario(SCEN / f"{name}.toml"), speed=None, **kw)
    short = {k: v for k, v in res.items() if not k.startswith("ekf2_status")}
    print(f"\n{name}: " + json.dumps(short, default=str))
    print(res.get("ekf2_status_end", ""))
    return res


def _ekf_healthy(res) -> None:
    est = res["ekf2_estimator_status"]
    assert est["n"] > 50
    for key in ("vel_ratio_max", "pos_horiz_ratio_max", "pos_vert_ratio_max", "mag_ratio_max"):
        assert est[key] < 1.0, (key, est)          # innovation test ratio < 1: measurement accepted
    assert "healthy" in res["ekf2_status_end"]


def test_px4_hovers_on_the_plant_within_half_a_metre():
    """GPS with white noise only: the hover error is PX4's estimator + position controller on the plant."""
    from sitl.px4_hil.sensors import HilNoise

    res = _fly("hover", hover_s=30.0, noise=replace(HilNoise(), gps_h_drift_m=0.0, gps_v_drift_m=0.0))
    sim = res["simulator"]
    assert not sim["crashed"] and sim["stale_answers"] == 0 and sim["malformed_frames"] == 0
    assert res["hover_window_s"] > 15.0
    assert res["hover_err_peak_m"] <= 0.5
    _ekf_healthy(res)
    assert sim["lockstep_s"] > 30.0 and sim["answers"] > 7000   # lockstep held for the whole flight


def test_px4_hover_with_a_drifting_gps():
    """Default sensors (GPS error wandering with 0.25 m / 0.4 m 1-sigma): the truth follows the GPS's
    error, as a real vehicle does; EKF2 must stay healthy and the vehicle near the point."""
    res = _fly("hover", hover_s=30.0)
    assert not res["simulator"]["crashed"]
    _ekf_healthy(res)
    assert res["hover_err_peak_m"] <= 1.5


def test_px4_flies_thesis_rotor3_wind_on_the_plant():
    """PX4's own controllers through the thesis experiment (east wind 3 m/s, then rotor 3 at 0.8)."""
    res = _fly("thesis_rotor3_wind")
    sim = res["simulator"]
    assert not sim["crashed"] and sim["events_applied"] == 2
    _ekf_healthy(res)
