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

from conftest import hover_scenario_toml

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


# --------------------------------------------------------------------------- the companion through PX4
def _short_fault_scenario(tmp_path: Path) -> Path:
    """thesis_rotor3_wind compressed: hover at 2 m, 3 m/s east wind at 2 s, rotor 3 -> 0.8 at 6 s, 16 s."""
    f = tmp_path / "px4_rotor3_wind_short.toml"
    f.write_text(hover_scenario_toml(SCEN.parent / "vehicles" / "px4_sih_quadx.toml", 16.0,
                                     head='name = "px4_rotor3_wind_short"\nseed = 13', airborne=True,
                                     events=[dict(t_s=2.0, type="wind", speed_m_s=3.0, from_deg=270.0),
                                             dict(t_s=6.0, type="rotor", motor=3, efficiency=0.8)]))
    return f


def _fly_companion(scenario: Path, tmp_path: Path, output: str, controller: str) -> dict:
    from pmrac_mav.runtime.fly_px4 import fly_px4_companion

    res = fly_px4_companion(scenario, output=output, controller=controller, log_dir=tmp_path / f"{output}-{controller}",
                            say=lambda text: print(f"  {text}"))
    keys = ("controller", "output", "duration_s", "pos_err_peak_m", "pos_err_rms_m", "post_event_peak_m",
            "lambda_hat_final", "lambda_hat_err_after_fault", "theta_d_pos_hat_final_n", "crashed", "left_offboard",
            "inner_loop_hz", "latency_p50_us", "latency_p99_us", "plant_lockstep_realtime_factor",
            "px4_disarmed_after_landing")
    print(json.dumps({k: res.get(k) for k in keys}))
    return res


def test_companion_through_px4_actuators_dds_holds_the_fault(tmp_path):
    """The companion (``actuators-dds``) flies real PX4 on the plant: take-off, hover, wind, rotor 3 at
    0.8, land. λ̂₃ within 0.03 of 0.8 from 5 s after the fault; the hierarchical controller's post-event
    peak well below the baseline's flown the same way (full thesis_rotor3_wind through PX4 with EKF2
    on GPS: 0.49x on the truth, 0.34x with EKF2's origin offset removed, 0.32x with motion capture;
    the README's table); no crash; PX4 lands and disarms."""
    if not os.environ.get("MICROXRCE_AGENT"):
        pytest.skip("needs the Micro XRCE-DDS agent: set MICROXRCE_AGENT to the MicroXRCEAgent binary")
    pytest.importorskip("cyclonedds", reason="needs the dds extra: pip install 'pmrac-mav[dds]'")
    sc = _short_fault_scenario(tmp_path)
    hier = _fly_companion(sc, tmp_path, "actuators-dds", "hierarchical")
    base = _fly_companion(sc, tmp_path, "actuators-dds", "baseline")
    for r in (hier, base):
        assert not r["crashed"] and r["px4_disarmed_after_landing"] and not r["left_offboard"], r
        assert r["duration_s"] >= 15.9
    (lam3,) = hier["lambda_hat_err_after_fault"]
    assert lam3["motor"] == 3 and lam3["max_abs_err"] <= 0.03, lam3
    ratio = hier["post_event_peak_m"] / base["post_event_peak_m"]
    print(f"post-event peak: hierarchical {hier['post_event_peak_m']:.3f} m, baseline "
          f"{base['post_event_peak_m']:.3f} m, ratio {ratio:.2f}")
    assert ratio <= 0.75


def test_companion_through_px4_rates_mavlink(tmp_path):
    """``rates-mavlink``: PX4's rate loop and allocation under the companion's outer loops."""
    res = _fly_companion(_short_fault_scenario(tmp_path), tmp_path, "rates-mavlink", "hierarchical")
    assert not res["crashed"] and res["px4_disarmed_after_landing"] and not res["left_offboard"], res
    assert res["duration_s"] >= 15.9
    assert res["post_event_peak_m"] <= 0.5
    assert res["lambda_hat_final"] is None        # PX4 allocates: no effectiveness estimate


def test_companion_through_px4_live_injection_acts_on_the_plant(tmp_path):
    """``pmrac-mav inject`` during a companion flight through real PX4 (``actuators-dds``) reaches the
    plant over its own injection port: rotor 3 -> 0.7 and a 2 m/s wind act on the truth, the
    companion's λ̂₃ follows the injected efficiency, nothing crashes, PX4 lands."""
    if not os.environ.get("MICROXRCE_AGENT"):
        pytest.skip("needs the Micro XRCE-DDS agent: set MICROXRCE_AGENT to the MicroXRCEAgent binary")
    pytest.importorskip("cyclonedds", reason="needs the dds extra: pip install 'pmrac-mav[dds]'")
    import csv
    import threading
    import time

    from pmrac_mav.cli import main
    from pmrac_mav.link.transport import free_udp_port
    from pmrac_mav.runtime.fly_px4 import fly_px4_companion

    sc = tmp_path / "px4_inject_hover.toml"
    sc.write_text(hover_scenario_toml(SCEN.parent / "vehicles" / "px4_sih_quadx.toml", 16.0,
                                      head='name = "px4_inject_hover"\nseed = 5', airborne=True))
    port = free_udp_port()
    logs = tmp_path / "inject"
    sent: dict = {}

    def scenario_t() -> float:
        try:
            with (logs / "truth.csv").open(newline="") as fh:
                rows = list(csv.DictReader(fh))
            return float(rows[-1]["scenario_t_s"]) if rows else float("nan")
        except (OSError, KeyError, ValueError, IndexError):
            return float("nan")

    def injector():
        end = time.monotonic() + 400.0
        while time.monotonic() < end and not scenario_t() >= 3.0:
            time.sleep(0.2)
        url = f"udpin:127.0.0.1:{port}"
        sent["motor"] = main(["inject", "--connect", url, "motor", "3", "--efficiency", "0.7"])
        sent["wind"] = main(["inject", "--connect", url, "wind", "--speed", "2", "--from", "270"])
        sent["at"] = scenario_t()

    th = threading.Thread(target=injector, daemon=True)
    th.start()
    res = fly_px4_companion(sc, output="actuators-dds", controller="hierarchical", log_dir=logs,
                            inject_url=f"udpout:127.0.0.1:{port}", say=lambda text: print(f"  {text}"))
    th.join(5)
    print(json.dumps({k: res.get(k) for k in ("post_event_peak_m", "lambda_hat_final", "plant_injections",
                                              "crashed", "px4_disarmed_after_landing")}), sent)
    assert sent.get("motor") == 0 and sent.get("wind") == 0, sent
    assert res["plant_injections"]["param_set"] >= 3                 # SIM_MOT3_EFF, SIM_WIND_SPD/DIR
    with (logs / "truth.csv").open(newline="") as fh:
        last = list(csv.DictReader(fh))[-1]
    assert float(last["lambda_3"]) == pytest.approx(0.7) and float(last["wind_e_m_s"]) == pytest.approx(2.0, abs=0.01)
    assert not res["crashed"] and res["px4_disarmed_after_landing"]
    assert abs(res["lambda_hat_final"][2] - 0.7) <= 0.05, res["lambda_hat_final"]
