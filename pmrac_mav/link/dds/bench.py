"""The DDS benchmark: lockstep real-time factor and telemetry -> setpoint latency over uXRCE-DDS topics.

:func:`run_dds_benchmark` flies a scenario with :func:`pmrac_mav.runtime.fly.fly`
and ``output="actuators-dds"``: ``pmrac-mav sitl --lockstep --dds-domain N``
(the SITL's DDS face, a native DDS participant with PX4's topic names and
types) and ``pmrac-mav run --output actuators-dds`` (hierarchical P-MRAC) as
two processes, cyclonedds on loopback, at the scenario's controller rates.
It reports the same keys as the MAVLink benchmark
(:func:`pmrac_mav.runtime.benchmark.run_mavlink_benchmark`):

- ``lockstep_rtf``: simulated seconds per wall second over the flight;
- ``latency_p50_us`` / ``latency_p99_us``: inside the companion, from a
  ``vehicle_odometry`` sample arriving in cyclonedds' listener thread to the
  ``actuator_motors`` answering it written (thread hand-over to the event
  loop, checks, both controller loops, serialisation, the DDS write);
- ``latency_sitl_p50_us`` / ``latency_sitl_p99_us``: as the SITL sees it,
  odometry written to the answering ``actuator_motors`` received;
- memory, ``inner_hz`` (setpoints per simulated second), times.

Returns None when the ``dds`` extra is not installed. As a script::

    python -m pmrac_mav.link.dds.bench [SCENARIO] [--duration S] [--json]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys

DEFAULT_SCENARIO = "thesis_rotor3_wind"
BENCH_CONTROLLER = "hierarchical"
TARGETS = {"dds_latency_p50_us": 200.0, "dds_latency_p99_us": 2000.0}
"""Issue targets for the DDS path on the development machine (2 cores)."""


def run_dds_benchmark(scenario_path: str = DEFAULT_SCENARIO, duration_s: float | None = None, *,
                      controller: str = BENCH_CONTROLLER) -> dict | None:
    """Fly ``scenario_path`` over loopback DDS in lockstep and measure (module docstring)."""
    try:
        from .participant import require
        require()
    except RuntimeError:
        return None
    from ...config.scenario import load_scenario
    from ...resources import find_scenario
    from ...runtime.fly import fly

    path = find_scenario(scenario_path)
    sc = load_scenario(path)
    res = fly(path, controller=controller, lockstep=True, duration_s=duration_s, output="actuators-dds")
    s = res.summary
    sim = float(s.get("flight_sim_s") or 0.0)
    wall = float(s.get("flight_wall_s") or 0.0)
    cst = res.companion_stats or {}
    n = (cst.get("counters") or {}).get("setpoints", 0)
    span = cst.get("sim_span_s") or 0.0

    def num(v):
        return float(v) if v is not None else math.nan

    return {
        "scenario": sc.name, "controller": controller, "output": "actuators-dds", "clock": "lockstep",
        "lockstep_rtf": sim / wall if wall > 0 else math.nan,
        "latency_p50_us": num(s.get("latency_p50_us")), "latency_p99_us": num(s.get("latency_p99_us")),
        "latency_sitl_p50_us": num(s.get("latency_sitl_p50_us")),
        "latency_sitl_p99_us": num(s.get("latency_sitl_p99_us")),
        "companion_peak_rss_mb": num(s.get("companion_peak_rss_mb")),
        "sitl_peak_rss_mb": num(s.get("sitl_peak_rss_mb")),
        "inner_hz": n / span if span > 0 else math.nan,
        "inner_hz_configured": float(sc.controller_rates.inner_hz),
        "simulated_s": sim, "wall_s": wall, "lockstep_timeouts": int(s.get("lockstep_timeouts") or 0),
        "post_event_peak_m": num(s.get("post_event_peak_m")), "cpus": os.cpu_count(),
    }


def check_targets(r: dict) -> dict:
    """``{name: {"value", "target", "met"}}`` for the DDS latency targets."""
    out = {}
    for key, bar in TARGETS.items():
        v = r.get(key.replace("dds_", ""), math.nan)
        out[key] = {"value": v, "target": f"<= {bar:g}", "met": bool(v <= bar)}
    return out


def format_result(r: dict | None) -> str:
    if r is None:
        return "DDS lockstep benchmark: not available (pip install 'pmrac-mav[dds]')"
    return (f"DDS {r['scenario']} ({r['controller']}, lockstep, {r['inner_hz']:.0f} Hz inner loop, {r['cpus']} CPUs): "
            f"{r['simulated_s']:.1f} s simulated in {r['wall_s']:.1f} s wall = {r['lockstep_rtf']:.2f}x real time\n"
            f"  odometry -> actuator_motors inside the companion: p50 {r['latency_p50_us']:.0f} µs, "
            f"p99 {r['latency_p99_us']:.0f} µs\n"
            f"  odometry -> actuator_motors seen by the SITL:      p50 {r['latency_sitl_p50_us']:.0f} µs, "
            f"p99 {r['latency_sitl_p99_us']:.0f} µs\n"
            f"  peak memory: companion {r['companion_peak_rss_mb']:.0f} MB, SITL {r['sitl_peak_rss_mb']:.0f} MB; "
            f"lockstep timeouts {r['lockstep_timeouts']}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m pmrac_mav.link.dds.bench", description=__doc__.split("\n\n")[0])
    ap.add_argument("scenario", nargs="?", default=DEFAULT_SCENARIO, help=f"default {DEFAULT_SCENARIO}")
    ap.add_argument("--duration", type=float, metavar="S", help="fly only the first S s of the scenario")
    ap.add_argument("--json", action="store_true", help="print JSON")
    a = ap.parse_args(argv)
    r = run_dds_benchmark(a.scenario, a.duration)
    if a.json:
        print(json.dumps(None if r is None else {**r, "targets": check_targets(r)}, indent=1))
    else:
        print(format_result(r))
    return 0 if r is not None else 2


if __name__ == "__main__":
    sys.exit(main())
