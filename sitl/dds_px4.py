"""Start real PX4 SITL (SIH) and the Micro XRCE-DDS agent as processes, on loopback.

A developer tool for the tests marked ``px4`` and for measurements against
real firmware; nothing in the project's normal paths needs it. Environment:

- ``PX4_SITL_DIR``: a PX4-Autopilot checkout with ``build/px4_sitl_default``
  built (``make px4_sitl_default``), or that build directory itself;
- ``MICROXRCE_AGENT``: the ``MicroXRCEAgent`` binary (only for DDS).

Each :class:`Px4Sitl` boots PX4 with its own throw-away root file system
(``px4 -d -w <tmp>``, so the build's own rootfs and parameters stay
untouched), as instance ``-i N`` (MAVLink ports shift by N: the onboard link
goes to udp 14540+N, PX4 listens on 14580+N; GCS 14550 / 18570+N), with the
uXRCE-DDS client pointed at the agent's UDP port on 127.0.0.1 and without a
topic namespace, and ``PX4_PARAM_<NAME>`` parameters in the environment
(``SYS_FAILURE_EN=1``, ``CA_FAILURE_MODE=1`` by default, so
``MAV_CMD_INJECT_FAILURE`` acts). :meth:`stop` ends exactly the processes it
started, by PID (SIGINT, then SIGKILL).
"""

from __future__ import annotations

import math
import os
import shutil
import signal
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path


# SIH adds hard-coded sensor noise (sih.cpp, armed: accel std 0.5/1.7/1.4 m/s², gyro 0.14/0.07/0.03 rad/s
# about x/y/z; measured after PX4's IMU filters at 250 Hz: accel 0.37/1.22/0.99, gyro 0.117/0.055/0.026),
# 3-8x what EKF2's defaults assume (EKF2_ACC_NOISE 0.35, EKF2_GYR_NOISE 0.015), while its simulated GPS
# reports eph 0.9 m / 0.4 m/s for 0.2 m / 0.07 m/s of real noise. EKF2 then trusts the IMU too much and
# its East (body y at yaw 0: the noisiest accel and gyro axes) estimate wanders by up to 0.5 m/s: PX4's own
# position controller held its estimate within only 0.77 m. EKF2 noise matched to SIH's sensors:
SIH_EKF2_PARAMS = {"EKF2_ACC_NOISE": 1.0, "EKF2_GYR_NOISE": 0.1}

SIH_STEP_S = 0.004
"""SIH's physics step (sih.cpp: 250 Hz in SITL)."""


def sih_motor_tau_param(command_hz: float, tau_s: float = 0.05) -> float:
    """``SIH_T_TAU`` that gives motors of time constant ``tau_s`` under commands at ``command_hz``.

    SIH advances its first-order motor model (``u += dt / SIH_T_TAU * (u_sp - u)``, ``dt`` = its
    4 ms step) only in a step that received a new actuator sample (``Sih::read_motors``), so commands
    slower than 250 Hz make the motors slower by 250 Hz / rate: at the ~100 Hz of a companion on PX4's
    default DDS rates the default 50 ms behaved as ~100-125 ms (measured from PX4's ULog: actuator_motors
    vs SIH's true angular acceleration), a lag the attitude loop is not tuned for (roll diverged at
    ~1.2 Hz). PX4's own rate loop publishes every step and sees the nominal constant.
    """
    if not (math.isfinite(command_hz) and command_hz > 0 and math.isfinite(tau_s) and tau_s > 0):
        raise ValueError(f"command rate and time constant must be positive, got {command_hz!r}, {tau_s!r}")
    return tau_s * min(1.0, SIH_STEP_S * command_hz)


class Px4NotAvailable(RuntimeError):
    """PX4 SITL or the agent is not built / not configured (a reason to skip, not a failure)."""


def px4_build_dir(px4_dir: str | os.PathLike | None = None) -> Path:
    raw = px4_dir if px4_dir is not None else os.environ.get("PX4_SITL_DIR")
    if not raw:
        raise Px4NotAvailable("PX4_SITL_DIR is not set (a PX4-Autopilot checkout with build/px4_sitl_default)")
    p = Path(raw)
    for cand in (p, p / "build" / "px4_sitl_default"):
        if (cand / "bin" / "px4").is_file() and (cand / "etc").is_dir():
            return cand
    raise Px4NotAvailable(f"PX4_SITL_DIR={raw}: no bin/px4 in it or in its build/px4_sitl_default")


def px4_source_dir(px4_dir: str | os.PathLike | None = None) -> Path | None:
    """The PX4-Autopilot checkout (the one with msg/), if PX4_SITL_DIR leads to one."""
    raw = px4_dir if px4_dir is not None else os.environ.get("PX4_SITL_DIR")
    if not raw:
        return None
    p = Path(raw).resolve()
    for cand in (p, *p.parents):
        if (cand / "msg" / "versioned").is_dir() and (cand / "src" / "modules" / "uxrce_dds_client").is_dir():
            return cand
    return None


def agent_binary(path: str | os.PathLike | None = None) -> Path:
    raw = path if path is not None else os.environ.get("MICROXRCE_AGENT")
    if not raw:
        raise Px4NotAvailable("MICROXRCE_AGENT is not set (path of the MicroXRCEAgent binary)")
    p = Path(raw)
    if not (p.is_file() and os.access(p, os.X_OK)):
        raise Px4NotAvailable(f"MICROXRCE_AGENT={raw} is not an executable file")
    return p


def instance_free(n: int) -> bool:
    """No PX4 SITL instance ``n`` runs here (:func:`sitl.px4_hil.px4.px4_running`: its lock is not
    held; and its MAVLink ports are free)."""
    import socket

    from .px4_hil.px4 import px4_running

    if px4_running(n):
        return False
    for port in (14540 + n, 14580 + n, 18570 + n):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sk:
            try:
                sk.bind(("127.0.0.1", port))
            except OSError:
                return False
    return True


def free_instance(first: int = 1, last: int = 9) -> int:
    """The first PX4 SITL instance number in ``first..last`` that nobody uses (instances >= 10 would
    send their onboard link to 14550+, the ground-station port every instance uses)."""
    for n in range(first, last + 1):
        if instance_free(n):
            return n
    raise Px4NotAvailable(f"every PX4 SITL instance {first}..{last} is in use")


def _end(proc: subprocess.Popen | None, timeout_s: float = 5.0) -> None:
    if proc is None or proc.poll() is not None:
        return
    try:
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=timeout_s)
    except ProcessLookupError:
        pass


@dataclass
class Px4Sitl:
    """One PX4 SIH instance (and, with ``agent=True``, one agent) on loopback."""

    instance: int = 3
    agent_port: int = 8888
    domain_id: int = 0
    airframe: str = "sihsim_quadx"
    params: dict = field(default_factory=lambda: {"SYS_FAILURE_EN": 1, "CA_FAILURE_MODE": 1})
    agent: bool = True
    speed_factor: float | None = None
    px4_dir: str | None = None
    agent_path: str | None = None
    log_dir: str | None = None

    px4: subprocess.Popen | None = None
    agent_proc: subprocess.Popen | None = None
    rootfs: Path | None = None

    @property
    def mavlink_onboard_port(self) -> int:
        """PX4 sends its onboard MAVLink link (the one a companion uses) to this udp port."""
        return 14540 + self.instance

    @property
    def mavlink_onboard_remote_port(self) -> int:
        return 14580 + self.instance

    def start(self) -> "Px4Sitl":
        build = px4_build_dir(self.px4_dir)
        agent = agent_binary(self.agent_path) if self.agent else None
        self.rootfs = Path(tempfile.mkdtemp(prefix=f"px4-sitl-{self.instance}-"))
        logs = Path(self.log_dir) if self.log_dir else self.rootfs
        logs.mkdir(parents=True, exist_ok=True)
        if agent is not None:
            self.agent_proc = subprocess.Popen(
                [str(agent), "udp4", "-p", str(self.agent_port)], stdin=subprocess.DEVNULL,
                stdout=open(logs / "agent.log", "wb"), stderr=subprocess.STDOUT, start_new_session=True)
        env = {k: v for k, v in os.environ.items() if not k.startswith("PX4_PARAM_")}
        env.update({"PX4_SIM_MODEL": self.airframe, "PX4_SIMULATOR": "sihsim",
                    "PX4_UXRCE_DDS_PORT": str(self.agent_port), "PX4_UXRCE_DDS_NS": "",
                    "ROS_DOMAIN_ID": str(self.domain_id)})
        if self.speed_factor:
            env["PX4_SIM_SPEED_FACTOR"] = str(self.speed_factor)
        for k, v in self.params.items():
            env[f"PX4_PARAM_{k}"] = str(v)
        self.px4 = subprocess.Popen(
            [str(build / "bin" / "px4"), "-d", "-i", str(self.instance), "-w", str(self.rootfs),
             str(build / "etc")],
            cwd=self.rootfs, env=env, stdin=subprocess.DEVNULL,
            stdout=open(logs / "px4.log", "wb"), stderr=subprocess.STDOUT, start_new_session=True)
        self._log = logs / "px4.log"
        return self

    def log_text(self) -> str:
        try:
            return self._log.read_text(errors="replace")
        except (OSError, AttributeError):
            return ""

    def wait_for_log(self, text: str, timeout_s: float = 60.0) -> bool:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if text in self.log_text():
                return True
            if self.px4 is not None and self.px4.poll() is not None:
                return False
            time.sleep(0.2)
        return False

    def stop(self) -> None:
        _end(self.px4)
        _end(self.agent_proc)
        if self.rootfs is not None and not self.log_dir:
            shutil.rmtree(self.rootfs, ignore_errors=True)

    def __enter__(self) -> "Px4Sitl":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
