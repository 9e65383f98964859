"""``pmrac-mav fly --autopilot px4 --output ...``: bad input and failed starts, without PX4 (CI).

A fake PX4 build (``bin/px4`` a shell script, ``etc/init.d-posix/rcS``) and a
fake agent stand in for the real ones: each records its PID, and every test
checks that nothing it started is left running. The flight itself against
real PX4 is ``tests/test_px4_hil_px4.py::test_companion_through_px4_*``
(marker ``px4``).
"""

from __future__ import annotations

import os
import socket
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pmrac_mav.runtime.fly_px4 import INSTANCES, Px4FlyError, fly_px4_companion

ROOT = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "pmrac_mav.cli"]


def _script(path: Path, body: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("#!/bin/sh\n" + body)
    path.chmod(path.stat().st_mode | stat.S_IXUSR)
    return path


def _fake_build(tmp_path: Path, body: str) -> Path:
    """A directory that looks like build/px4_sitl_default; ``bin/px4`` runs ``body``."""
    build = tmp_path / "px4" / "build" / "px4_sitl_default"
    _script(build / "bin" / "px4", f'echo $$ >> "{tmp_path}/pids"\n' + body)
    (build / "etc" / "init.d-posix").mkdir(parents=True)
    (build / "etc" / "init.d-posix" / "rcS").write_text("# fake\n")
    return tmp_path / "px4"


def _pids(tmp_path: Path) -> list[int]:
    f = tmp_path / "pids"
    return [int(x) for x in f.read_text().split()] if f.exists() else []


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie of an already-reaped child cannot exist here (Popen reaps); treat any answer as alive
    return True


def _run(args: list[str], env_extra: dict, timeout: float = 120.0) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("PX4_SITL_DIR", "MICROXRCE_AGENT")}
    env.update(env_extra)
    return subprocess.run(CLI + args, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)


def _one_line_error(r: subprocess.CompletedProcess, status: int, text: str) -> None:
    assert r.returncode == status, (r.returncode, r.stderr[-2000:])
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, r.stderr[-2000:]
    assert "Traceback" not in r.stderr
    assert text in lines[0], lines[0]


def test_px4_not_found_is_one_line_exit_1(tmp_path):
    r = _run(["fly", "hover", "--autopilot", "px4", "--output", "rates-mavlink", "--quiet"], {})
    _one_line_error(r, 1, "PX4 not found: set PX4_SITL_DIR")
    r = _run(["fly", "hover", "--autopilot", "px4", "--output", "rates-mavlink", "--quiet"],
             {"PX4_SITL_DIR": str(tmp_path)})
    _one_line_error(r, 1, f"PX4 not found at PX4_SITL_DIR={tmp_path}")


def test_bad_flags_are_exit_2_before_anything_starts(tmp_path):
    px4 = _fake_build(tmp_path, "exec sleep 30\n")
    env = {"PX4_SITL_DIR": str(px4)}
    r = _run(["fly", "hover", "--autopilot", "px4", "--output", "actuators-mavlink", "--quiet"], env)
    _one_line_error(r, 2, "--output actuators-dds or rates-mavlink")
    key = tmp_path / "key.txt"
    key.write_text("00" * 32 + "\n")
    r = _run(["fly", "hover", "--autopilot", "px4", "--output", "rates-mavlink", "--signing-key", str(key),
              "--quiet"], env)
    assert r.returncode == 2, r.stderr
    r = _run(["fly", "no_such_scenario", "--autopilot", "px4", "--output", "rates-mavlink", "--quiet"], env)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert _pids(tmp_path) == []                 # PX4 never started


def test_agent_missing_is_one_line_exit_1(tmp_path):
    px4 = _fake_build(tmp_path, "exec sleep 30\n")
    r = _run(["fly", "hover", "--autopilot", "px4", "--output", "actuators-dds", "--quiet"],
             {"PX4_SITL_DIR": str(px4)})
    _one_line_error(r, 1, "actuators-dds needs the Micro XRCE-DDS agent: MICROXRCE_AGENT is not set")
    r = _run(["fly", "hover", "--autopilot", "px4", "--output", "actuators-dds", "--quiet"],
             {"PX4_SITL_DIR": str(px4), "MICROXRCE_AGENT": str(tmp_path / "nope")})
    _one_line_error(r, 1, "is not an executable file")
    assert _pids(tmp_path) == []


def test_ports_in_use_is_one_line_exit_1(tmp_path):
    """Both PX4 instances this path may use have their simulator port taken."""
    px4 = _fake_build(tmp_path, "exec sleep 30\n")
    held = []
    try:
        for n in INSTANCES:
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            try:
                s.bind(("127.0.0.1", 4560 + n))
            except OSError:
                s.close()          # already in use by something else: just as good for this test
                continue
            s.listen(1)
            held.append(s)
        r = _run(["fly", "hover", "--autopilot", "px4", "--output", "rates-mavlink", "--quiet"],
                 {"PX4_SITL_DIR": str(px4)})
        _one_line_error(r, 1, "no free PX4 instance in 8..9")
    finally:
        for s in held:
            s.close()
    assert _pids(tmp_path) == []


def test_px4_exiting_at_boot_ends_everything(tmp_path, monkeypatch):
    """PX4 dies right away: one line with its log's end; the agent started for it is ended too."""
    px4 = _fake_build(tmp_path, 'echo "ERROR [px4] fake boot failure"\nexit 3\n')
    agent = _script(tmp_path / "agent" / "MicroXRCEAgent", f'echo $$ >> "{tmp_path}/pids"\nexec sleep 60\n')
    monkeypatch.setenv("PX4_SITL_DIR", str(px4))
    monkeypatch.setenv("MICROXRCE_AGENT", str(agent))
    pytest.importorskip("cyclonedds", reason="needs the dds extra: pip install 'pmrac-mav[dds]'")
    with pytest.raises(Px4FlyError, match=r"PX4 exited \(status 3\).*fake boot failure"):
        fly_px4_companion("hover", output="actuators-dds", ready_timeout_s=20.0, log_dir=tmp_path / "logs")
    pids = _pids(tmp_path)
    assert len(pids) == 2, pids                  # PX4 and the agent both ran ...
    time.sleep(0.2)
    assert not any(_alive(p) for p in pids), pids  # ... and neither is left


def test_px4_not_answering_times_out_and_ends_px4(tmp_path, monkeypatch):
    """PX4 starts but never connects to the plant: one line after the timeout, PX4 ended by PID."""
    px4 = _fake_build(tmp_path, "exec sleep 60\n")
    monkeypatch.setenv("PX4_SITL_DIR", str(px4))
    t0 = time.monotonic()
    from sitl.px4_hil.simulator import HilError

    with pytest.raises((Px4FlyError, HilError), match=r"PX4 did not connect to (the plant|127\.0\.0\.1:456[89] "
                                                      r"within 3 s)"):
        fly_px4_companion("hover", output="rates-mavlink", ready_timeout_s=3.0)
    assert time.monotonic() - t0 < 60.0
    pids = _pids(tmp_path)
    assert len(pids) == 1
    time.sleep(0.2)
    assert not _alive(pids[0])


def test_attitude_gains_override_writes_a_valid_controller_file(tmp_path):
    """``fly_px4_companion(attitude_gains=...)`` (comparisons with the softened gains an earlier
    version flew over DDS): the written controller file loads and carries exactly those gains."""
    from pmrac_mav.config.controller import load_controller_config
    from pmrac_mav.runtime.fly_px4 import SOFT_ATTITUDE_GAINS, gains_config

    cfg = load_controller_config(gains_config(None, tmp_path / "c.toml", SOFT_ATTITUDE_GAINS))
    default = load_controller_config(None)
    att = cfg.attitude
    assert list(att.k_att) == [4.0, 4.0, 2.0] and list(att.kw) == [0.15] * 3 and list(att.kiw) == [0.10, 0.10, 0.08]
    assert cfg.position == default.position                  # only the attitude gains change
    with pytest.raises(ValueError, match=r"no \[attitude\] table"):
        bad = tmp_path / "bad.toml"
        bad.write_text("[position]\n")
        gains_config(bad, tmp_path / "c2.toml", SOFT_ATTITUDE_GAINS)


def test_sigterm_ends_the_flight_and_every_process_it_started(tmp_path):
    """`kill PID` of a `fly --autopilot px4` (a CI job cancelled, a service stopped): the same clean end
    as Ctrl-C — one line, exit 130, PX4 (and the agent) ended by their PIDs, nothing left behind."""
    px4 = _fake_build(tmp_path, "exec sleep 60\n")
    env = {k: v for k, v in os.environ.items() if k not in ("PX4_SITL_DIR", "MICROXRCE_AGENT")}
    env["PX4_SITL_DIR"] = str(px4)
    p = subprocess.Popen(CLI + ["fly", "hover", "--autopilot", "px4", "--output", "rates-mavlink"], cwd=ROOT,
                         env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 90.0
        while not _pids(tmp_path) and time.monotonic() < deadline and p.poll() is None:
            time.sleep(0.1)
        if not _pids(tmp_path) and p.poll() is not None and "no free PX4 instance" in p.stderr.read():
            pytest.skip("PX4 SITL instances of this machine are in use (another flight is running)")
        assert _pids(tmp_path), "the fake PX4 never started"
        p.terminate()
        out, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
    assert p.returncode == 130, (p.returncode, err[-2000:])
    assert "Traceback" not in err and "interrupted" in err.splitlines()[-1], err[-2000:]
    time.sleep(0.2)
    assert not any(_alive(pid) for pid in _pids(tmp_path)), _pids(tmp_path)
