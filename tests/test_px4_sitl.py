"""Real PX4 SITL (SIH quad-X): the companion flies it over uXRCE-DDS and over MAVLink rates.

Marker ``px4``. Runs only when ``PX4_SITL_DIR`` points at a built PX4 SITL
(``make px4_sitl_default``) and, for DDS, ``MICROXRCE_AGENT`` at the Micro
XRCE-DDS agent binary; skipped with that reason otherwise (CI has neither).
PX4 boots isolated (``px4 -d -w <tmp>``) as its own instance with
``SYS_FAILURE_EN=1`` and ``CA_FAILURE_MODE=1``; PX4, the agent and the
companion are processes on loopback, each ended by its PID.

Each flight: take off to 2.5 m, hover, land (the companion asks LAND on exit),
PX4 disarms. Checked: the hover holds within 0.3 m of the reference for 20 s
(the autopilot's own position estimate, logged by the companion), the vehicle
lands and disarms. Printed: hover error, inner-loop rate achieved,
telemetry -> setpoint latency p50/p99.
"""

from __future__ import annotations

import csv
import json
import math
import os
import re
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from sitl.dds_px4 import SIH_EKF2_PARAMS, Px4NotAvailable, sih_motor_tau_param, Px4Sitl, agent_binary, free_instance, px4_build_dir

pytestmark = [pytest.mark.px4, pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "pmrac_mav.cli"]
HOVER_ALT_M = 2.5
TAKEOFF_S = 4.0
HOVER_S = 20.0
HOVER_TOL_M = float(os.environ.get("PX4_HOVER_TOL_M", "0.3"))  # the target; override to explore
SETTLE_S = 3.0
# Gains for a 100 Hz loop on PX4's default DDS rates (vehicle_odometry ~100 Hz, 8/12 ms jitter, ~15 ms
# of delay): the built-in horizontal disturbance adaptation (gamma_theta_d 1200) is tuned for the 500 Hz
# / 100 Hz loops of the bundled SITL; at 100 Hz / 50 Hz with 15 ms of delay it chatters (in-process,
# `pmrac-mav sim` with those rates and delays: motors saturated 45 % of the time, thrust std 1.55 N, vs
# 0 % / 0.43 N with 100) -- on SIH that saturation cost roll authority and flipped the vehicle.
PX4_DDS_GAINS = {("adaptive.position", "gamma_theta_d"): "[100.0, 100.0, 5.0]"}
DDS_INNER_HZ = float(os.environ.get("PX4_DDS_INNER_HZ", "100"))
"""The rate PX4 sends the inner loop's samples (stock dds_topics.yaml: ~100 Hz; a PX4 built with
``rate_limit`` 1000 on vehicle_attitude / vehicle_angular_velocity: 250 Hz)."""


def _ekf2_params() -> dict:
    """EKF2 noise matched to SIH's sensors (sitl.dds_px4.SIH_EKF2_PARAMS); ``PX4_STOCK_EKF2=1`` keeps PX4's
    defaults; ``PX4_PARAMS="NAME=VALUE ..."`` adds or overrides parameters (exploration, e.g.
    SDLOG_PROFILE=17 to log actuator_motors at full rate)."""
    return {} if os.environ.get("PX4_STOCK_EKF2") == "1" else dict(SIH_EKF2_PARAMS)


def _extra_params() -> dict:
    return dict(kv.split("=", 1) for kv in os.environ.get("PX4_PARAMS", "").split())


def _need(dds: bool) -> None:
    try:
        px4_build_dir()
        if dds:
            agent_binary()
    except Px4NotAvailable as exc:
        pytest.skip(str(exc))


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _gains(tmp_path: Path) -> Path:
    """The default controller with PX4_DDS_GAINS written in (every other gain derived as by default)."""
    text = (ROOT / "configs" / "controllers" / "default.toml").read_text()
    for (section, key), value in PX4_DDS_GAINS.items():  # a written gain overrides its derivation
        text, n = re.subn(rf"(?m)^\[{re.escape(section)}\][^\n]*\n", lambda m: m.group(0) + f"{key} = {value}\n",
                          text, count=1)
        assert n == 1, (section, key)
    path = tmp_path / "px4_dds_gains.toml"
    path.write_text(text)
    return path


def _end(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)


def _hover_error(log: Path) -> dict:
    rows = list(csv.DictReader(ln for ln in log.open() if not ln.startswith("#")))
    t = np.array([float(r["t_s"]) for r in rows])
    e = np.array([[float(r[f"pos_{a}"]) - float(r[f"ref_{a}"]) for a in "ned"] for r in rows])
    flying = np.array([float(r["flying"]) for r in rows]) > 0.5
    t0 = t[flying][0]
    m = (t >= t0 + TAKEOFF_S + SETTLE_S) & (t <= t0 + TAKEOFF_S + SETTLE_S + HOVER_S)
    n = np.linalg.norm(e[m], axis=1)
    return {"hover_s": float(t[m][-1] - t[m][0]) if m.any() else 0.0, "max_m": float(n.max()),
            "rms_m": float(np.sqrt(np.mean(n ** 2))), "max_ned_m": np.abs(e[m]).max(axis=0).round(3).tolist()}


class _Status:
    """vehicle_status of a PX4 over DDS (armed / nav_state), read from the test."""

    def __init__(self, domain_id: int):
        from pmrac_mav.link.dds.participant import Participant
        self.dp = Participant(domain_id)
        self.last = None
        self.dp.reader("fmu/out/vehicle_status", "VehicleStatus", self._on)

    def _on(self, s):
        self.last = (int(s.arming_state) == 2, int(s.nav_state))

    def wait_disarmed(self, timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if self.last is not None and not self.last[0]:
                return True
            time.sleep(0.2)
        return False

    def close(self):
        self.dp.close()


def _flying_s(log: Path) -> float:
    """Seconds of flight in the companion's log so far (0 before the first flying row)."""
    try:
        rows = [ln.split(",") for ln in log.read_text().splitlines() if ln and not ln.startswith("#")]
    except OSError:
        return 0.0
    if len(rows) < 2:
        return 0.0
    head = rows[0]
    i_t, i_f = head.index("t_s"), head.index("flying")
    t = [float(r[i_t]) for r in rows[1:] if len(r) == len(head) and r[i_f] == "1"]
    return t[-1] - t[0] if len(t) > 1 else 0.0


def _flight_args(tmp_path: Path, flight_s: float) -> list[str]:
    return ["--arm", "--offboard", "--hover-alt", str(HOVER_ALT_M), "--takeoff", str(TAKEOFF_S),
            "--flight-duration", str(flight_s), "--outer-hz", "100", "--log", str(tmp_path / "companion.csv"),
            "--stats", str(tmp_path / "stats.json"), "--quiet", "--connect-timeout", "60"]


def _extra_run_args() -> list[str]:
    """``PX4_RUN_ARGS``: more ``pmrac-mav run`` options for exploration (e.g. ``--controller baseline``)."""
    return os.environ.get("PX4_RUN_ARGS", "").split()


def _truth(px4: Px4Sitl, log: Path) -> dict:
    """PX4's own ULog of the flight: SIH ground truth vs EKF2's estimate vs the companion's reference."""
    try:
        from sitl.px4_ulog import analyse
        ulgs = sorted(px4.rootfs.glob("log/*/*.ulg"))
        rows = [r for r in csv.DictReader(ln for ln in log.open() if not ln.startswith("#")) if r["flying"] == "1"]
        ref = [float(rows[-1][f"ref_{a}"]) for a in "ned"]
        a = analyse(str(ulgs[-1]), hover_from_s=TAKEOFF_S + SETTLE_S - 2.0, hover_s=HOVER_S, companion_ref=ref)
    except (ImportError, IndexError, OSError, SystemExit) as exc:  # evidence only, never the verdict
        return {"ulog": f"not analysed: {exc}"}
    return {"estimate_minus_truth_max_ned_m": a["estimate_minus_truth"]["max_ned_m"],
            "truth_minus_ref_max_m": a["truth_minus_setpoint"]["max_m"],
            "truth_roll_pitch_std_deg": a.get("truth_roll_pitch_std_deg")}


def _report(name: str, tmp_path: Path, err: dict, px4: Px4Sitl | None = None) -> dict:
    st = json.loads((tmp_path / "stats.json").read_text())
    lat = st.get("latency_ms") or {}
    rate = st["counters"].get("setpoints", 0) / max(st.get("wall_span_s") or 1e-9, 1e-9)
    out = {"mode": name, **err, "inner_loop_hz": round(rate, 1), "latency_p50_ms": lat.get("p50"),
           "latency_p99_ms": lat.get("p99"), "load_avg_1min": round(os.getloadavg()[0], 2)}
    if px4 is not None:
        out.update(_truth(px4, tmp_path / "companion.csv"))
    print(json.dumps(out))
    return out


def _start_px4(tmp_path: Path, *, agent: bool, motor_command_hz: float | None = None) -> tuple[Px4Sitl, int]:
    """PX4 SIH; ``motor_command_hz``: the rate the companion commands the motors directly (SIH_T_TAU so
    that SIH's motors keep the vehicle file's 50 ms at that rate: sitl.dds_px4.sih_motor_tau_param)."""
    instance = free_instance()  # other PX4 instances may run on this machine
    domain = 180 + (os.getpid() + instance) % 50
    params = {"SYS_FAILURE_EN": 1, "CA_FAILURE_MODE": 1, "UXRCE_DDS_PTCFG": 1, **_ekf2_params()}
    if motor_command_hz is not None:
        params["SIH_T_TAU"] = round(sih_motor_tau_param(motor_command_hz), 4)
    params.update(_extra_params())
    px4 = Px4Sitl(instance=instance, agent_port=_free_udp_port(), domain_id=domain, agent=agent,
                  params=params,
                  log_dir=str(tmp_path / "px4"))
    px4.start()
    if not px4.wait_for_log("Ready for takeoff", 90):
        px4.stop()
        pytest.fail("PX4 did not get ready for take-off:\n" + px4.log_text()[-3000:])
    return px4, domain


def test_px4_actuators_dds_hover_land_disarm(tmp_path):
    _need(dds=True)
    pytest.importorskip("cyclonedds", reason="needs the dds extra: pip install 'pmrac-mav[dds]'")
    px4, domain = _start_px4(tmp_path, agent=True, motor_command_hz=DDS_INNER_HZ)
    status = _Status(domain)
    comp = None
    try:
        flight_s = TAKEOFF_S + SETTLE_S + HOVER_S + 1.0
        comp = subprocess.Popen(CLI + ["run", "--output", "actuators-dds", "--dds-domain", str(domain),
                                       "--inner-hz", str(DDS_INNER_HZ), "--config", str(_gains(tmp_path))]
                                + _flight_args(tmp_path, flight_s) + _extra_run_args(), cwd=ROOT, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
        _, stderr = comp.communicate(timeout=flight_s + 120)
        assert comp.returncode == 0, stderr[-3000:]
        err = _hover_error(tmp_path / "companion.csv")
        _report("actuators-dds", tmp_path, err, px4)
        assert err["hover_s"] >= HOVER_S - 0.5
        assert err["max_m"] <= HOVER_TOL_M, err
        assert status.wait_disarmed(60), "PX4 did not land and disarm after the companion's LAND"
    finally:
        if comp is not None:
            _end(comp)
        status.close()
        px4.stop()


def _inject_motor1_off(instance: int) -> int | None:
    """MAV_CMD_INJECT_FAILURE (motor 1 off) from a ground-station link; the COMMAND_ACK result."""
    from pmrac_mav.link.transport import mavlink as M, open_mavlink, read_messages

    gcs = open_mavlink(f"udpout:127.0.0.1:{18570 + instance}", source_system=255, source_component=190)
    try:
        end = time.monotonic() + 10.0
        while time.monotonic() < end:
            gcs.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            gcs.mav.command_long_send(instance + 1, 1, M.MAV_CMD_INJECT_FAILURE, 0, 101, 1, 1, 0, 0, 0, 0)
            t_end = time.monotonic() + 0.5
            while time.monotonic() < t_end:
                for msg in read_messages(gcs) or []:
                    if msg.get_type() == "COMMAND_ACK" and msg.command == M.MAV_CMD_INJECT_FAILURE:
                        return int(msg.result)
                time.sleep(0.02)
        return None
    finally:
        gcs.close()


def _fly_and_inject(tmp_path: Path, run_args: list[str], *, agent: bool, motor_command_hz: float | None = None) -> dict:
    """Hover, inject motor 1 off, keep flying 12 s; error and motor-1 estimate before/after.
    ``{domain}`` and ``{port}`` in ``run_args``: the DDS domain and PX4's onboard MAVLink port."""
    px4, domain = _start_px4(tmp_path, agent=agent, motor_command_hz=motor_command_hz)
    instance = px4.instance
    comp = None
    try:
        flight_s = TAKEOFF_S + SETTLE_S + 12.0
        args = [a.replace("{domain}", str(domain)).replace("{port}", str(px4.mavlink_onboard_port))
                for a in run_args]
        comp = subprocess.Popen(CLI + ["run"] + args + _flight_args(tmp_path, flight_s), cwd=ROOT,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        log = tmp_path / "companion.csv"
        end = time.monotonic() + 120.0  # companion start (kernels), take-off, settle: from its log
        while time.monotonic() < end and _flying_s(log) < TAKEOFF_S + SETTLE_S:
            assert comp.poll() is None, comp.stderr.read()[-3000:]
            time.sleep(0.5)
        assert _flying_s(log) >= TAKEOFF_S + SETTLE_S, "the companion never reached the hover"
        t_flying = _flying_s(log)
        ack = _inject_motor1_off(instance)
        comp.communicate(timeout=flight_s + 120)
        rows = list(csv.DictReader(ln for ln in log.open() if not ln.startswith("#")))
        fly_rows = [r for r in rows if r["flying"] == "1"]
        t = np.array([float(r["t_s"]) for r in fly_rows])
        t = t - t[0]
        e = np.array([math.dist([float(r[f"pos_{a}"]) for a in "ned"], [float(r[f"ref_{a}"]) for a in "ned"])
                      for r in fly_rows])
        lam1 = np.array([float(r["lambda_hat_1"]) for r in fly_rows])
        before = (t >= TAKEOFF_S + SETTLE_S - 3.0) & (t < t_flying)
        after = t >= t_flying + 1.0
        out = {"ack": ack, "px4_logged": "CMD_INJECT_FAILURE, motor 1 off" in px4.log_text(),
               "px4_stopped_motor": "Stopping motors" in px4.log_text(),
               "error_before_max_m": round(float(e[before].max()), 3),
               "error_after_max_m": round(float(e[after].max()), 3) if after.any() else None,
               "lambda1_before_mean": round(float(lam1[before].mean()), 3),
               "lambda1_after_mean": round(float(lam1[after].mean()), 3) if after.any() else None}
        px4.stop()  # PX4's ULog is complete once PX4 has exited
        out.update(_motor1_after_injection(px4))
        print(json.dumps(out))
        return out
    finally:
        if comp is not None:
            _end(comp)
        px4.stop()


def _motor1_after_injection(px4: Px4Sitl) -> dict:
    """From PX4's ULog: motor 1's output (PWM-style 1000..2000) from 1 s to 4 s after PX4 logged the
    injection -- the evidence of whether PX4 stopped the motor."""
    try:
        from pyulog import ULog
        ulog = ULog(str(sorted(px4.rootfs.glob("log/*/*.ulg"))[-1]), ["actuator_outputs"])
    except (ImportError, IndexError, OSError) as exc:
        return {"motor1_output": f"not read: {exc}"}
    t_inj = next((m.timestamp for m in ulog.logged_messages if "CMD_INJECT_FAILURE, motor 1 off" in m.message), None)
    data = next((d.data for d in ulog.data_list if d.name == "actuator_outputs" and d.multi_id == 0), None)
    if t_inj is None or data is None:
        return {"motor1_output": "no injection or no actuator_outputs in the log"}
    m = (data["timestamp"] >= t_inj + 1_000_000) & (data["timestamp"] <= t_inj + 4_000_000)
    out = data["output[0]"][m]
    return {"motor1_output_min_max": [float(out.min()), float(out.max())] if out.size else None}


def test_px4_actuators_dds_motor_failure_injection(tmp_path):
    """MAV_CMD_INJECT_FAILURE (motor 1 off) from a ground-station link while the companion commands the
    motors over DDS (direct_actuator): PX4 accepts and logs it (SYS_FAILURE_EN=1, CA_FAILURE_MODE=1),
    but the motor stop is done by PX4's control allocator, which direct_actuator offboard bypasses:
    motor 1 keeps the companion's command and the hover holds (measured on PX4 main; PX4 logs
    "Stopping motors" only once its allocator runs again, after the companion's LAND)."""
    _need(dds=True)
    pytest.importorskip("cyclonedds", reason="needs the dds extra: pip install 'pmrac-mav[dds]'")
    pytest.importorskip("pyulog", reason="reads PX4's ULog")
    out = _fly_and_inject(tmp_path, ["--output", "actuators-dds", "--dds-domain", "{domain}", "--inner-hz", str(DDS_INNER_HZ),
                                     "--config", str(_gains(tmp_path))], agent=True, motor_command_hz=DDS_INNER_HZ)
    assert out["ack"] == 0 and out["px4_logged"], out  # MAV_RESULT_ACCEPTED, and PX4 logged it
    lo_hi = out.get("motor1_output_min_max")
    assert lo_hi is not None and lo_hi[0] > 1100, out  # still driven (idle/stopped would be <= 1000)
    assert out["error_after_max_m"] is not None and out["error_after_max_m"] <= HOVER_TOL_M, out


def test_px4_rates_mavlink_motor_failure_injection(tmp_path):
    """The same injection with PX4's allocator in the loop (rates-mavlink): PX4 stops motor 1
    (CA_FAILURE_MODE=1) and the vehicle departs from the hover."""
    _need(dds=False)
    out = _fly_and_inject(tmp_path, ["--output", "rates-mavlink", "--connect", "udpin:127.0.0.1:{port}",
                                     "--inner-hz", "200", "--config", str(_gains(tmp_path))], agent=False)
    # PX4 logs the accepted injection; its COMMAND_ACK to the ground-station link was not always seen
    # while the onboard link carried the companion (measured), so the log line is the evidence here
    assert out["ack"] in (0, None) and out["px4_logged"] and out["px4_stopped_motor"], out
    assert out["error_after_max_m"] is not None and out["error_after_max_m"] > 2.0 * out["error_before_max_m"], out


def test_px4_rates_mavlink_hover_land_disarm(tmp_path):
    _need(dds=False)
    px4, _ = _start_px4(tmp_path, agent=False)
    comp = None
    try:
        flight_s = TAKEOFF_S + SETTLE_S + HOVER_S + 1.0
        comp = subprocess.Popen(CLI + ["run", "--output", "rates-mavlink",
                                       "--connect", f"udpin:127.0.0.1:{px4.mavlink_onboard_port}",
                                       "--inner-hz", "200", "--config", str(_gains(tmp_path))]
                                + _flight_args(tmp_path, flight_s) + _extra_run_args(),
                                cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        _, stderr = comp.communicate(timeout=flight_s + 120)
        assert comp.returncode == 0, stderr[-3000:]
        err = _hover_error(tmp_path / "companion.csv")
        _report("rates-mavlink", tmp_path, err, px4)
        assert err["hover_s"] >= HOVER_S - 0.5
        assert err["max_m"] <= HOVER_TOL_M, err
        end = time.monotonic() + 60
        while time.monotonic() < end and "Disarmed" not in px4.log_text():
            time.sleep(0.5)
        assert "Disarmed" in px4.log_text(), "PX4 did not land and disarm"
    finally:
        if comp is not None:
            _end(comp)
        px4.stop()
