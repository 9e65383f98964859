#!/usr/bin/env python3
"""Measure the MAVLink layer: lockstep real-time factor and telemetry -> setpoint latency.

Starts ``pmrac-mav sitl`` and ``pmrac-mav run`` as two processes on loopback
UDP (free ports), flies ``--duration`` seconds of autopilot time (take-off,
hover), ends both by PID and prints, for each clock (lockstep, real time):

- the real-time factor: autopilot time / wall time over the flight
  (companion ``--stats``);
- latency seen by the autopilot: ATTITUDE_QUATERNION sent -> the
  SET_ACTUATOR_CONTROL_TARGET answering it received (includes both UDP hops,
  decoding, the controller and the SITL's own loop);
- latency inside the companion: datagram decoded -> setpoint handed to the socket.

Usage:  python scripts/mavlink_latency.py [--duration 30] [--controller hierarchical] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LAT_RE = re.compile(r"(\d+) answers, p50 ([\d.]+) ms p99 ([\d.]+) ms")


def fly(lockstep: bool, duration: float, controller: str, inner_hz: float, tmp: Path) -> dict:
    from pmrac_mav.runtime.transport import free_udp_port

    port = free_udp_port()
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    cli = [sys.executable, "-m", "pmrac_mav.cli"]
    ls = ["--lockstep"] if lockstep else []
    sitl_out = (tmp / f"sitl_{lockstep}.out").open("w")
    sitl = subprocess.Popen(cli + ["sitl", *ls, "--connect", f"udpout:127.0.0.1:{port}"], cwd=ROOT, env=env,
                            stdout=sitl_out, stderr=subprocess.STDOUT)
    stats = tmp / f"stats_{lockstep}.json"
    try:
        comp = subprocess.run(cli + ["run", "--connect", f"udpin:127.0.0.1:{port}", "--arm", "--offboard", *ls,
                                     "--controller", controller, "--inner-hz", str(inner_hz),
                                     "--duration", str(duration), "--stats", str(stats), "--quiet"],
                              cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
        if comp.returncode != 0:
            raise SystemExit(f"companion failed ({comp.returncode}): {comp.stderr[-2000:]}")
    finally:
        if sitl.poll() is None:
            os.kill(sitl.pid, signal.SIGINT)
        try:
            sitl.wait(30)
        except subprocess.TimeoutExpired:
            os.kill(sitl.pid, signal.SIGKILL)
            sitl.wait()
        sitl_out.close()
    st = json.loads(stats.read_text())
    m = LAT_RE.search((tmp / f"sitl_{lockstep}.out").read_text())
    autopilot = {"n": int(m.group(1)), "p50": float(m.group(2)), "p99": float(m.group(3))} if m else {}
    return {"clock": "lockstep" if lockstep else "real time", "autopilot_s": st["sim_span_s"],
            "wall_s": st["wall_span_s"], "realtime_factor": st["realtime_factor"],
            "latency_autopilot_ms": autopilot, "latency_companion_ms": st["latency_ms"]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=30.0, help="autopilot seconds per run (default 30)")
    ap.add_argument("--controller", default="hierarchical", choices=("baseline", "unified", "hierarchical"))
    ap.add_argument("--inner-hz", type=float, default=250.0, help="attitude sample rate (default 250)")
    ap.add_argument("--json", action="store_true", help="print JSON")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        res = [fly(lock, a.duration, a.controller, a.inner_hz, Path(d)) for lock in (True, False)]
    if a.json:
        print(json.dumps(res, indent=1))
        return 0
    print(f"{a.controller}, {a.inner_hz:g} Hz attitude samples, {a.duration:g} s per run, {os.cpu_count()} CPUs")
    for r in res:
        ap_l, co_l = r["latency_autopilot_ms"], r["latency_companion_ms"]
        print(f"{r['clock']:>9}: {r['autopilot_s']:6.1f} s in {r['wall_s']:6.1f} s wall = "
              f"{r['realtime_factor']:5.2f}x real time | sample->setpoint at the autopilot p50 "
              f"{ap_l.get('p50', float('nan')):.3f} ms p99 {ap_l.get('p99', float('nan')):.3f} ms | inside the "
              f"companion p50 {co_l.get('p50', float('nan')):.3f} ms p99 {co_l.get('p99', float('nan')):.3f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
