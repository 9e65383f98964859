"""Real PX4 SITL on the plant: find the build, start/stop it, talk to it over MAVLink.

``PX4_SITL_DIR`` names either a PX4-Autopilot checkout with a built
``build/px4_sitl_default`` or that build directory itself (``bin/px4`` and
``etc``). PX4 is booted isolated, as PX4's external-simulator path wants::

    PX4_SIM_MODEL=none_iris  PX4_PARAM_...=...  (PX4_SIMULATOR unset)
    <build>/bin/px4 -d -i <instance> -w <fresh rootfs dir> <build>/etc

``-w`` keeps PX4's parameter and log files out of the build tree; instance
``N`` moves every port PX4 uses (simulator TCP ``4560 + N``, MAVLink
offboard ``14540 + N`` remote / ``14580 + N`` local, GCS ``18570 + N`` local,
shell socket ``/tmp/px4-sock-N``), so several PX4s coexist on one machine;
:func:`free_instance` picks one whose ports and socket are unused.
:class:`Px4Process` ends PX4 by its PID (SIGTERM, then SIGKILL).

:class:`Px4Link` is a small pymavlink client on PX4's offboard port: wait for
the heartbeat, arm, ``MAV_CMD_NAV_TAKEOFF``, read ``LOCAL_POSITION_NED`` and
``ESTIMATOR_STATUS`` (EKF2 innovation test ratios and flags). ``ekf2 status``
through PX4's shell is :meth:`Px4Process.shell`.
"""

from __future__ import annotations

import math
import os
import shutil
import signal
import socket
import subprocess
import tempfile
import time
from pathlib import Path

from .simulator import HilError

SIM_PORT_BASE = 4560
OFFBOARD_REMOTE_BASE = 14540
OFFBOARD_LOCAL_BASE = 14580
GCS_LOCAL_BASE = 18570


def find_px4(px4_dir: str | os.PathLike | None = None) -> Path:
    """The PX4 SITL build directory (holding ``bin/px4`` and ``etc``), from ``px4_dir`` or PX4_SITL_DIR."""
    raw = px4_dir if px4_dir is not None else os.environ.get("PX4_SITL_DIR")
    if not raw:
        raise HilError("PX4 not found: set PX4_SITL_DIR to a PX4-Autopilot checkout with a built "
                       "build/px4_sitl_default (make px4_sitl_default)")
    d = Path(raw).expanduser()
    for cand in (d, d / "build" / "px4_sitl_default"):
        if (cand / "bin" / "px4").is_file() and (cand / "etc" / "init.d-posix" / "rcS").is_file():
            return cand.resolve()
    raise HilError(f"PX4 not found at PX4_SITL_DIR={raw}: no bin/px4 and etc/init.d-posix/rcS there or in "
                   f"build/px4_sitl_default (build PX4 SITL first: make px4_sitl_default)")


def port_free(port: int, kind: int = socket.SOCK_DGRAM) -> bool:
    """Whether ``port`` on 127.0.0.1 can be bound (``kind``: socket.SOCK_DGRAM for UDP, SOCK_STREAM for TCP)."""
    s = socket.socket(socket.AF_INET, kind)
    try:
        s.bind(("127.0.0.1", port))
        return True
    except OSError:
        return False
    finally:
        s.close()


def px4_running(instance: int) -> bool:
    """True while a PX4 SITL of this instance runs: PX4 holds a POSIX record lock on
    ``/tmp/px4_lock-N`` for its lifetime (``platforms/posix/src/px4/common/main.cpp``, the test PX4 itself
    makes); a ``/tmp/px4-sock-N`` left by a killed PX4 is stale and PX4 unlinks it at start."""
    import fcntl

    path = f"/tmp/px4_lock-{instance}"
    try:
        fd = os.open(path, os.O_RDWR)
    except FileNotFoundError:
        return False
    except OSError:
        return True                     # cannot tell: treat as taken
    try:
        fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        return True
    else:
        fcntl.lockf(fd, fcntl.LOCK_UN)
        return False
    finally:
        os.close(fd)


def free_instance(first: int = 5, last: int = 9) -> int:
    """A PX4 instance number with no PX4 running (:func:`px4_running`) and all its ports unused."""
    for n in range(first, last + 1):
        if px4_running(n):
            continue
        if (port_free(SIM_PORT_BASE + n, socket.SOCK_STREAM) and port_free(OFFBOARD_REMOTE_BASE + n)
                and port_free(OFFBOARD_LOCAL_BASE + n) and port_free(GCS_LOCAL_BASE + n)):
            return n
    raise HilError(f"no free PX4 instance in {first}..{last} (a PX4 of that instance runs, or ports 4560+N, "
                   f"14540+N, 14580+N, 18570+N in use)")


class Px4Process:
    """One PX4 SITL process on the plant (see module docstring)."""

    def __init__(self, build: Path, *, instance: int, env: dict, workdir: str | None = None,
                 log_path: str | None = None):
        self.build = Path(build)
        self.instance = int(instance)
        self.extra_env = dict(env)
        self._own_workdir = workdir is None
        self.workdir = Path(workdir or tempfile.mkdtemp(prefix="pmrac-px4-"))
        self.log_path = Path(log_path) if log_path else self.workdir / "px4.log"
        self.proc: subprocess.Popen | None = None
        self._log_fh = None

    @property
    def sim_port(self) -> int:
        return SIM_PORT_BASE + self.instance

    @property
    def offboard_port(self) -> int:
        """The UDP port PX4 sends its onboard/offboard MAVLink stream to (listen here)."""
        return OFFBOARD_REMOTE_BASE + self.instance

    def start(self) -> None:
        env = {k: v for k, v in os.environ.items()
               if not (k.startswith("PX4_PARAM_") or k in ("PX4_SIMULATOR", "PX4_SIM_MODEL", "PX4_SYS_AUTOSTART",
                                                           "PX4_SIM_SPEED_FACTOR", "PX4_SIM_HOSTNAME",
                                                           "PX4_SIM_HOST_ADDR"))}
        env.update(self.extra_env)
        rootfs = self.workdir / "rootfs"
        rootfs.mkdir(parents=True, exist_ok=True)
        self._log_fh = open(self.log_path, "wb")
        cmd = [str(self.build / "bin" / "px4"), "-d", "-i", str(self.instance), "-w", str(rootfs),
               str(self.build / "etc")]
        try:
            self.proc = subprocess.Popen(cmd, cwd=str(rootfs), env=env, stdin=subprocess.DEVNULL,
                                         stdout=self._log_fh, stderr=subprocess.STDOUT, start_new_session=True)
        except OSError as exc:
            self._log_fh.close()
            raise HilError(f"cannot start PX4 ({cmd[0]}): {exc.strerror or exc}") from None

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def log_tail(self, n: int = 15) -> str:
        try:
            lines = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join(lines[-n:])

    def log_text(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""

    def shell(self, *args: str, timeout_s: float = 10.0) -> str:
        """Run a PX4 shell command on this instance (e.g. ``shell("ekf2", "status")``); its output."""
        client = self.build / "bin" / f"px4-{args[0]}"
        if not client.exists():
            return f"(no {client.name} in the build)"
        try:
            r = subprocess.run([str(client), "--instance", str(self.instance), *args[1:]], cwd=str(self.workdir),
                               capture_output=True, text=True, timeout=timeout_s)
        except (OSError, subprocess.TimeoutExpired) as exc:
            return f"({' '.join(args)} failed: {exc})"
        return (r.stdout + r.stderr).strip()

    def stop(self, timeout_s: float = 10.0) -> int | None:
        """End PX4 (SIGTERM to its PID, SIGKILL after ``timeout_s``); its exit status."""
        rc = None
        if self.proc is not None:
            if self.proc.poll() is None:
                try:
                    self.proc.send_signal(signal.SIGTERM)
                    rc = self.proc.wait(timeout_s)
                except subprocess.TimeoutExpired:
                    self.proc.kill()
                    rc = self.proc.wait(5.0)
                except ProcessLookupError:
                    pass
            rc = self.proc.returncode
        if self._log_fh is not None:
            self._log_fh.close()
            self._log_fh = None
        sock = Path(f"/tmp/px4-sock-{self.instance}")
        if rc is not None and sock.exists():   # PX4 killed hard leaves its shell socket behind
            try:
                sock.unlink()
            except OSError:
                pass
        return rc

    def cleanup(self) -> None:
        if self._own_workdir:
            shutil.rmtree(self.workdir, ignore_errors=True)


# --------------------------------------------------------------------------- MAVLink client
class Px4Link:
    """pymavlink on PX4's offboard port (we are system 255, a ground station)."""

    def __init__(self, port: int):
        from pymavlink import mavutil

        self.mavutil = mavutil
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190,
                                               dialect="common")
        from pymavlink.dialects.v20 import common

        self.M = common
        self.target = None
        self.last: dict = {}
        self.texts: list[str] = []
        self.local_pos: list = []         # (time_boot_ms, x, y, z)
        self.estimator: list = []         # ESTIMATOR_STATUS messages

    def close(self) -> None:
        try:
            self.conn.close()
        except OSError:
            pass

    def pump(self, wall_s: float = 0.0) -> None:
        """Read everything that arrived (and wait up to ``wall_s`` for the first message)."""
        end = time.monotonic() + wall_s
        while True:
            msg = self.conn.recv_match(blocking=wall_s > 0, timeout=max(0.0, end - time.monotonic()) or 0.01)
            if msg is None:
                if time.monotonic() >= end:
                    return
                continue
            self._note(msg)
            if time.monotonic() >= end and wall_s > 0:
                return

    def _note(self, msg) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            return
        if kind == "HEARTBEAT" and msg.get_srcComponent() == 1 and self.target is None:
            self.target = msg.get_srcSystem()
        self.last[kind] = msg
        if kind == "STATUSTEXT":
            self.texts.append(msg.text)
        elif kind == "LOCAL_POSITION_NED":
            self.local_pos.append((msg.time_boot_ms, msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz))
        elif kind == "ESTIMATOR_STATUS":
            self.estimator.append(msg)

    def wait_heartbeat(self, timeout_s: float) -> None:
        end = time.monotonic() + timeout_s
        while self.target is None:
            if time.monotonic() > end:
                raise HilError(f"no PX4 heartbeat on its offboard port within {timeout_s:g} s")
            self.pump(0.2)
        # a heartbeat back, so PX4 counts a ground station
        self.heartbeat()

    def heartbeat(self) -> None:
        M = self.M
        self.conn.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE)

    def command(self, cmd: int, *p, timeout_s: float = 2.0):
        """COMMAND_LONG; returns the COMMAND_ACK result (None: no answer)."""
        params = list(p) + [0.0] * (7 - len(p))
        self.last.pop("COMMAND_ACK", None)
        self.conn.mav.command_long_send(self.target, 1, cmd, 0, *params)
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            self.pump(0.05)
            ack = self.last.get("COMMAND_ACK")
            if ack is not None and ack.command == cmd:
                return ack.result
        return None

    def set_interval(self, msg_id: int, hz: float) -> None:
        self.command(self.M.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz, timeout_s=1.0)

    @property
    def armed(self) -> bool:
        hb = self.last.get("HEARTBEAT")
        return bool(hb and hb.base_mode & 128)


def ekf2_summary(est_msgs) -> dict:
    """Max / mean innovation test ratios of ESTIMATOR_STATUS messages, and their flags (healthy < 1)."""
    if not est_msgs:
        return {}
    out = {"n": len(est_msgs)}
    for f in ("vel_ratio", "pos_horiz_ratio", "pos_vert_ratio", "mag_ratio"):
        vals = [float(getattr(m, f)) for m in est_msgs if math.isfinite(getattr(m, f))]
        if vals:
            out[f + "_max"] = round(max(vals), 4)
            out[f + "_mean"] = round(sum(vals) / len(vals), 4)
    last = est_msgs[-1]
    out["flags_last"] = int(last.flags)
    out["pos_horiz_accuracy_m_last"] = round(float(last.pos_horiz_accuracy), 4)
    out["pos_vert_accuracy_m_last"] = round(float(last.pos_vert_accuracy), 4)
    return out
