"""PX4's own position controller hovering on SIH: the floor a companion on the same estimate can reach.

    PX4_SITL_DIR=... python scripts/px4_own_hover.py [--alt 2.5] [--hover-s 30] [--param NAME=VALUE ...] [--json]

Boots one PX4 SIH instance (a free ``-i N``, isolated root file system), arms
and takes off with ``MAV_CMD_NAV_TAKEOFF`` (``MIS_TAKEOFF_ALT`` = ``--alt``),
holds for ``--hover-s`` seconds, lands, and analyses PX4's own ULog with
:mod:`sitl.px4_ulog` (truth vs estimate vs ``trajectory_setpoint``). Every
process started is ended by its PID.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sitl.px4_ulog import analyse  # noqa: E402

from pmrac_mav.link.transport import mavlink as M, open_mavlink, read_messages  # noqa: E402
from sitl.dds_px4 import Px4Sitl, free_instance  # noqa: E402


def _wait_heartbeat(gcs, timeout_s: float = 30.0):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        gcs.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        for msg in read_messages(gcs) or []:
            if msg.get_type() == "HEARTBEAT" and msg.get_srcComponent() == 1:
                return msg
        time.sleep(0.1)
    raise SystemExit("no heartbeat from PX4")


def _command(gcs, sysid: int, cmd: int, *p: float, timeout_s: float = 10.0) -> int | None:
    p = list(p) + [0.0] * (7 - len(p))
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        gcs.mav.command_long_send(sysid, 1, cmd, 0, *p)
        t_end = time.monotonic() + 0.5
        while time.monotonic() < t_end:
            for msg in read_messages(gcs) or []:
                if msg.get_type() == "COMMAND_ACK" and msg.command == cmd:
                    return int(msg.result)
            time.sleep(0.02)
    return None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--alt", type=float, default=2.5)
    ap.add_argument("--hover-s", type=float, default=30.0)
    ap.add_argument("--param", action="append", default=[], help="PX4 parameter NAME=VALUE at boot")
    a = ap.parse_args(argv)
    params = {"MIS_TAKEOFF_ALT": a.alt}
    for kv in a.param:
        k, v = kv.split("=", 1)
        params[k] = v
    inst = free_instance()
    work = Path(tempfile.mkdtemp(prefix="px4-own-hover-"))
    px4 = Px4Sitl(instance=inst, agent=False, params=params, log_dir=str(work))
    px4.start()
    try:
        if not px4.wait_for_log("Ready for takeoff", 90):
            raise SystemExit("PX4 did not get ready:\n" + px4.log_text()[-2000:])
        gcs = open_mavlink(f"udpout:127.0.0.1:{18570 + inst}", source_system=255, source_component=190)
        hb = _wait_heartbeat(gcs)
        sysid = hb.get_srcSystem()
        if _command(gcs, sysid, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) != 0:
            raise SystemExit("arm refused")
        _command(gcs, sysid, M.MAV_CMD_NAV_TAKEOFF, float("nan"), 0, 0, float("nan"), float("nan"),
                 float("nan"), float("nan"))
        end = time.monotonic() + 10.0 + a.hover_s
        while time.monotonic() < end:
            gcs.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            read_messages(gcs)
            time.sleep(0.5)
        _command(gcs, sysid, M.MAV_CMD_NAV_LAND, 0, 0, 0, float("nan"), float("nan"), float("nan"), float("nan"))
        end = time.monotonic() + 40.0
        while time.monotonic() < end and "Disarmed" not in px4.log_text():
            gcs.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            read_messages(gcs)
            time.sleep(0.5)
        gcs.close()
    finally:
        px4.stop()
    logs = sorted(px4.rootfs.glob("log/*/*.ulg"))
    if not logs:
        raise SystemExit("PX4 wrote no ULog")
    out = analyse(str(logs[-1]), hover_from_s=6.0, hover_s=min(a.hover_s, 20.0), climb_m=0.8 * a.alt)
    out["params"] = params
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
