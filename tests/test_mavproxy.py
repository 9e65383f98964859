"""MAVProxy (the ground station of INTERFACES §2) connects to the SITL unchanged.

Needs the ``interop`` extra (``pip install -e '.[interop]'``, which CI installs); skipped
without it.  MAVProxy runs as a child process on loopback and is ended here, by PID.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pmrac_mav.config.vehicle import load_vehicle
from pmrac_mav.link.transport import free_udp_port
from sitl.mavlink_vehicle import SitlThread, build_sitl

from conftest import ROOT, stop_process
WAIT_S = 120.0


def _mavproxy() -> str | None:
    here = Path(sys.executable).parent / "mavproxy.py"
    return str(here) if here.is_file() else shutil.which("mavproxy.py")


def _run_mavproxy(tmp_path, cmd: str, linger_s: float = 0.0):
    """A SITL on a free loopback port and MAVProxy against it running ``cmd`` until it reports
    the parameters (then ``linger_s`` more); MAVProxy is ended by PID. Returns (sitl, output)."""
    port = free_udp_port()
    sitl = build_sitl(vehicle=load_vehicle(ROOT / "configs/vehicles/px4_sih_quadx.toml"))
    sitl.open([f"udpout:127.0.0.1:{port}"])
    out = tmp_path / "mavproxy.out"
    with SitlThread(sitl), out.open("w") as fh:
        p = subprocess.Popen([sys.executable, _mavproxy(), f"--master=udpin:127.0.0.1:{port}",
                              "--non-interactive", f"--cmd={cmd}"],
                             stdout=fh, stderr=subprocess.STDOUT, cwd=tmp_path,
                             env=dict(os.environ, PYTHONUNBUFFERED="1"))
        try:
            deadline = time.monotonic() + WAIT_S
            while time.monotonic() < deadline and p.poll() is None:
                if re.search(r"Received \d+ parameters", out.read_text()):
                    break
                time.sleep(0.2)
            time.sleep(linger_s)
        finally:
            stop_process(p)
    return sitl, out.read_text()


@pytest.mark.slow
@pytest.mark.skipif(_mavproxy() is None, reason="MAVProxy not installed (pip install -e '.[interop]')")
def test_mavproxy_sees_a_px4_vehicle_and_reads_its_parameters(tmp_path):
    _, text = _run_mavproxy(tmp_path, "param set ftp_params 0; param fetch")
    assert "Detected vehicle 1:1" in text, text[-2000:]
    n = int(re.search(r"Received (\d+) parameters", text).group(1))
    assert n >= 10  # COM_OF_LOSS_T, SYS_FAILURE_EN, SIM_* ...
    params = (tmp_path / "mav.parm").read_text()
    assert "SYS_FAILURE_EN" in params and "SIM_WIND_DIR" in params


@pytest.mark.slow
@pytest.mark.skipif(_mavproxy() is None, reason="MAVProxy not installed (pip install -e '.[interop]')")
def test_mavproxy_default_fetch_falls_back_from_ftp_at_once_and_sees_no_fence_breach(tmp_path):
    """With MAVProxy's defaults (parameters over MAVLink FTP first) the SITL's NAK makes it fall
    back to the parameter protocol at once; a vehicle without a fence is never reported breached."""
    sitl, text = _run_mavproxy(tmp_path, "param fetch", linger_s=3.0)  # a few SYS_STATUS more
    assert re.search(r"Received \d+ parameters", text), text[-2000:]
    assert sitl.stats["ftp_requests"] >= 1      # MAVProxy asked over FTP first, and was answered
    assert "fence breach" not in text, text[-2000:]

