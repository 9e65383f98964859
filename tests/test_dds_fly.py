"""``--output actuators-dds`` end to end: the companion and the SITL's DDS face as two processes.

Loopback only (cyclonedds on 127.0.0.1, no multicast), a DDS domain per test,
every process ended by PID (``pmrac-mav fly`` does it for its children).
Needs the ``dds`` extra; skipped with that reason otherwise.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("cyclonedds", reason="DDS tests need the dds extra: pip install 'pmrac-mav[dds]'")

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "configs" / "scenarios" / "thesis_rotor3_wind.toml"
CLI = [sys.executable, "-m", "pmrac_mav.cli"]


def _domain(k: int) -> int:
    return 20 + (os.getpid() % 60) * 3 + k


def _run(args, timeout_s, env=None):
    return subprocess.run(CLI + args, capture_output=True, text=True, timeout=timeout_s, cwd=ROOT,
                          env={**os.environ, **(env or {})})


def _one_line_error(stderr: str) -> str:
    lines = [ln for ln in stderr.strip().splitlines() if ln.startswith("pmrac-mav")]
    assert "Traceback" not in stderr, stderr
    assert len(lines) == 1, stderr
    return lines[0]


@pytest.mark.slow
def test_fly_thesis_rotor3_wind_over_dds_matches_in_process_sim():
    from pmrac_mav.cli import main  # noqa: F401  (import check before the long run)

    sim = _run(["sim", str(SCENARIO), "--controller", "hierarchical", "--json"], 300)
    assert sim.returncode == 0, sim.stderr
    ref = json.loads(sim.stdout)
    fly = _run(["fly", str(SCENARIO), "--output", "actuators-dds", "--json", "--quiet"], 560)
    assert fly.returncode == 0, fly.stderr[-3000:]
    out = json.loads(fly.stdout)
    assert out["output"] == "actuators-dds" and not out["crashed"] and not out["left_offboard"]
    peak, peak_sim = out["post_event_peak_m"], ref["post_event_peak_m"]
    assert abs(peak - peak_sim) <= 0.10 * peak_sim, (peak, peak_sim)
    assert abs(out["lambda_hat_final"][2] - 0.8) <= 0.03, out["lambda_hat_final"]


def test_no_agent_is_one_line_and_exit_1():
    r = _run(["run", "--output", "actuators-dds", "--dds-domain", str(_domain(0)), "--connect-timeout", "2",
              "--arm", "--offboard", "--quiet"], 120)
    assert r.returncode == 1, r.stderr
    assert "no DDS participant in domain" in _one_line_error(r.stderr)


def test_px4_with_other_message_versions_is_one_line_and_exit_1():
    """A 'PX4' whose vehicle_status is version 3: the companion says so instead of waiting silently."""
    from cyclonedds.pub import DataWriter
    from cyclonedds.topic import Topic

    from pmrac_mav.link.dds import px4_msgs as P
    from pmrac_mav.link.dds.participant import Participant

    dom = _domain(1)
    dp = Participant(dom)
    writers = []
    for name, cls in (("rt/fmu/out/vehicle_status_v3", P.VehicleStatus),
                      ("rt/fmu/out/vehicle_odometry", P.VehicleOdometry),
                      ("rt/fmu/out/vehicle_command_ack_v1", P.VehicleCommandAck)):
        writers.append(DataWriter(dp.dp, Topic(dp.dp, name, cls), qos=dp.qos))
    try:
        r = _run(["run", "--output", "actuators-dds", "--dds-domain", str(dom), "--connect-timeout", "3",
                  "--quiet"], 120)
    finally:
        dp.close()
    assert r.returncode == 1, r.stderr
    line = _one_line_error(r.stderr)
    assert "rt/fmu/out/vehicle_status_v3" in line and "vehicle_status_v2" in line, line


def test_missing_dds_extra_is_one_line_and_exit_2(tmp_path):
    fake = tmp_path / "cyclonedds"
    fake.mkdir()
    (fake / "__init__.py").write_text("raise ImportError('No module named cyclonedds (test stand-in)')\n")
    env = {"PYTHONPATH": f"{tmp_path}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    for args in (["run", "--output", "actuators-dds", "--connect-timeout", "1", "--quiet"],
                 ["sitl", "--dds-domain", str(_domain(2)), "--duration", "0.1", "--quiet"]):
        t0 = time.monotonic()
        r = _run(args, 120, env=env)
        assert r.returncode == 2, (args, r.stderr)
        assert "pip install 'pmrac-mav[dds]'" in _one_line_error(r.stderr), r.stderr
        assert time.monotonic() - t0 < 100


@pytest.mark.slow
def test_autopilot_lost_over_dds_is_a_safety_hold(tmp_path):
    """The SITL (the DDS autopilot) dies in flight: the companion stops its setpoints and asks HOLD,
    as over MAVLink."""
    dom = _domain(3)
    scen = str(ROOT / "configs" / "scenarios" / "takeoff_hover.toml")
    run_err = tmp_path / "run.err"
    sitl = subprocess.Popen(CLI + ["sitl", "--dds-domain", str(dom), "--scenario", scen, "--quiet",
                                   "-i", str(100 + os.getpid() % 50)], cwd=ROOT,  # its own tool port
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    comp = None
    try:
        with run_err.open("w") as err:
            # a generous staleness limit: a loaded CI machine can stall a real-time SITL for a while
            comp = subprocess.Popen(CLI + ["run", "--output", "actuators-dds", "--dds-domain", str(dom), "--arm",
                                           "--offboard", "--scenario", scen, "--attitude-timeout", "2",
                                           "--position-timeout", "2"], cwd=ROOT,
                                    stdout=subprocess.DEVNULL, stderr=err)
            end = time.monotonic() + 150
            while time.monotonic() < end and "flying:" not in run_err.read_text():
                assert comp.poll() is None, run_err.read_text()[-2000:]
                time.sleep(0.2)
            assert "flying:" in run_err.read_text(), run_err.read_text()[-2000:]
            time.sleep(2.0)
            sitl.kill()  # by PID
            sitl.wait(timeout=10)
            rc = comp.wait(timeout=60)
        text = run_err.read_text()
        # safety hold first (exit 3), then, as over MAVLink, the autopilot's liveness signal is lost for
        # good (exit 1, one line) if the process is not stopped before
        assert rc in (1, 3), text[-2000:]
        assert "SAFETY: no" in text and "motor setpoints stopped" in text and "HOLD" in text, text[-2000:]
        assert "Traceback" not in text
    finally:
        for p in (comp, sitl):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait(timeout=10)


def test_inject_reaches_a_sitl_that_runs_only_the_dds_face(tmp_path):
    """``sitl --dds-domain N`` keeps the MAVLink tool port (18570 + instance) beside the DDS face:
    ``pmrac-mav inject`` changes the plant there as with the MAVLink face."""
    import signal

    instance = 40 + os.getpid() % 50  # far from PX4's instances (1..9) and the default 0
    stats = tmp_path / "sitl_stats.json"
    sitl = subprocess.Popen(CLI + ["sitl", "--dds-domain", str(_domain(3)), "-i", str(instance), "--quiet",
                                   "--stats", str(stats)], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        url = f"udpout:127.0.0.1:{18570 + instance}"
        end = time.monotonic() + 90.0  # the SITL compiles or loads its kernels first
        r = None
        while time.monotonic() < end:
            assert sitl.poll() is None, sitl.stderr.read()[-2000:]
            r = _run(["inject", "--connect", url, "motor", "2", "--efficiency", "0.7"], 60)
            if r.returncode == 0:
                break
            time.sleep(1.0)
        assert r is not None and r.returncode == 0, (r.stdout, r.stderr)
    finally:
        if sitl.poll() is None:
            sitl.send_signal(signal.SIGINT)
            try:
                sitl.wait(timeout=20)
            except subprocess.TimeoutExpired:
                sitl.kill()
                sitl.wait(timeout=10)
    counters = json.loads(stats.read_text())["counters"]
    assert counters.get("rx_PARAM_SET", 0) >= 1, counters
