"""Bad input to the MAVLink commands (sitl, run, inject, profile play, fly): one line, exit status 2,
before anything starts (no socket opened, no process spawned)."""

from __future__ import annotations

import os

import pytest

from pmrac_mav.cli import main


@pytest.mark.parametrize("argv, needle", [
    (["sitl", "--speed", "0"], "--speed must be a finite number > 0"),
    (["sitl", "--speed", "nan"], "--speed must be a finite number"),
    (["sitl", "--duration", "nan"], "--duration must be a finite number"),
    (["sitl", "--lockstep-timeout", "-1"], "--lockstep-timeout"),
    (["sitl", "--timeline-delay", "inf"], "--timeline-delay"),
    (["sitl", "--rate", "ATTITUDE_QUATERNION=-5"], "--rate ATTITUDE_QUATERNION must be"),
    (["sitl", "--rate", "ATTITUDE_QUATERNION=1e9"], "<= 2000"),
    (["sitl", "--log", "/proc/no/such/dir/truth.csv"], "--log /proc/no/such/dir/truth.csv: cannot write"),
    (["sitl", "-i", "300"], "instance must be an integer 0..254"),
    (["sitl", "--signing-key", "/no/such/key"], "signing key /no/such/key"),
    (["run", "--output", "bogus"], "--output must be one of actuators-mavlink, rates-mavlink, actuators-dds"),
    (["run", "--log", "/proc/no/such/dir/c.csv"], "cannot write"),
    (["run", "--ulog", "/proc/no/such/dir/c.ulg"], "cannot write"),
    (["run", "--stats", "/proc/no/such/dir/s.json"], "cannot write"),
    (["run", "--duration", "nan"], "duration_s"),
    (["run", "--heartbeat-timeout", "0"], "heartbeat_timeout_s"),
    (["run", "--connect", "bogus"], "bad connection URL"),
    (["inject", "wind", "--speed", "1", "--from", "0", "--timeout", "-1"], "--timeout must be"),
    (["inject", "motor", "3", "--efficiency", "nan"], "--efficiency"),
    (["profile", "play", "hover", "--delay", "nan"], "--delay must be"),
    (["profile", "play", "hover", "--timeout", "-1"], "--timeout must be"),
    (["fly", "hover", "--output", "bogus"], "--output must be one of"),
    (["fly", "hover", "--duration", "nan"], "--duration must be"),
    (["fly", "hover", "--log-dir", "/proc/no/such"], "cannot write"),
    (["fly", "hover", "--autopilot", "bogus"], "--autopilot must be sitl or px4"),
])
def test_bad_input_is_one_line_and_exit_2(capsys, argv, needle):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert needle in err and err.count("\n") == 1 and "Traceback" not in err, err


def test_signing_key_file_with_group_access_is_refused(tmp_path, capsys):
    key = tmp_path / "key"
    key.write_text("00" * 32)
    os.chmod(key, 0o644)
    assert main(["run", "--signing-key", str(key)]) == 2
    err = capsys.readouterr().err
    assert "chmod 600" in err and err.count("\n") == 1
