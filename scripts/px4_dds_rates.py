"""What PX4 actually sends over uXRCE-DDS: rate and sample spacing of the topics an inner loop can use.

    PX4_SITL_DIR=... MICROXRCE_AGENT=... python scripts/px4_dds_rates.py [--seconds 15] [--param NAME=VALUE ...]

Boots one PX4 SIH instance (free ``-i N``) and an agent on loopback, subscribes
with cyclonedds to vehicle_odometry, sensor_combined, vehicle_attitude and
vehicle_angular_velocity (present only in a PX4 built with it in
dds_topics.yaml) and prints, per topic, the rate (Hz) and the p5/p50/p95 of the
spacing of ``timestamp_sample`` (ms), as JSON. Ends both processes by PID.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pmrac_mav.link.dds.participant import Participant  # noqa: E402
from sitl.dds_px4 import Px4Sitl, free_instance  # noqa: E402

TOPICS = (("fmu/out/vehicle_odometry", "VehicleOdometry"), ("fmu/out/sensor_combined", "SensorCombined"),
          ("fmu/out/vehicle_attitude", "VehicleAttitude"),
          ("fmu/out/vehicle_angular_velocity", "VehicleAngularVelocity"))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=15.0)
    ap.add_argument("--param", action="append", default=[])
    a = ap.parse_args(argv)
    inst = free_instance()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    domain = 150 + (os.getpid() + inst) % 30
    params = {"UXRCE_DDS_PTCFG": 1, **dict(kv.split("=", 1) for kv in a.param)}
    px4 = Px4Sitl(instance=inst, agent_port=port, domain_id=domain, params=params)
    px4.start()
    stamps = {base: [] for base, _ in TOPICS}
    lock = threading.Lock()
    dp = None
    try:
        if not px4.wait_for_log("Ready for takeoff", 90):
            raise SystemExit("PX4 did not get ready:\n" + px4.log_text()[-2000:])
        dp = Participant(domain)
        for base, name in TOPICS:
            def cb(sample, base=base):
                with lock:
                    stamps[base].append((time.monotonic(), int(getattr(sample, "timestamp_sample", 0) or sample.timestamp)))
            dp.reader(base, name, cb)
        time.sleep(3.0)
        with lock:
            for v in stamps.values():
                v.clear()
        time.sleep(a.seconds)
        with lock:
            snap = {k: list(v) for k, v in stamps.items()}
    finally:
        if dp is not None:
            dp.close()
        px4.stop()
    out = {"px4": str(px4_dir) if (px4_dir := os.environ.get("PX4_SITL_DIR")) else None, "params": params}
    for base, v in snap.items():
        if len(v) < 3:
            out[base.split("/")[-1]] = {"rate_hz": 0.0, "note": "not received (not in this build's dds_topics.yaml?)"}
            continue
        wall = np.array([w for w, _ in v])
        ts = np.array([t for _, t in v], dtype=float)
        d = np.diff(ts) * 1e-3
        out[base.split("/")[-1]] = {"rate_hz": round((len(v) - 1) / (wall[-1] - wall[0]), 1),
                                    "spacing_ms_p5_p50_p95": np.percentile(d, [5, 50, 95]).round(1).tolist()}
    out["load_avg_1min"] = round(os.getloadavg()[0], 2)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
