"""Fuzzing both processes in flight: the SITL and ``pmrac-mav run`` over loopback UDP.

While the companion holds a hover, an attacker on the same machine sends each
process at least :data:`PER_PROCESS` datagrams: random bytes, truncated frames,
valid-CRC frames with NaN/inf/huge fields, COMMAND_LONG/COMMAND_INT of every
command the SITL supports with hostile parameters, frames with spoofed ids
(the autopilot's to the companion, the companion's to the SITL) and replays of
frames the SITL sent. Measured: no process ends, no non-finite motor command
leaves the companion, the vehicle stays within 0.5 m, and the counters of both
processes (printed). With signing on (the same key in both), no unsigned frame
is acted on. Real time (the attack is real time too); every process is ended
here by PID.
"""

from __future__ import annotations

import json
import math
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from pmrac_mav.link.transport import free_udp_port, mavlink as M

from conftest import ROOT, stop_process

PER_PROCESS = 20_000
ATTACK_S = 12.0
WAIT_S = 240.0
HOVER_NED = np.array([0.0, 0.0, -2.0])
ATTACKER = (200, 77)
COMPANION = (1, 191)      # the companion's ids (what a forger would claim towards the SITL)
AUTOPILOT = (1, 1)        # the SITL's ids (what a forger would claim towards the companion)
HOSTILE_F = (math.nan, math.inf, -math.inf, 1e38, -1e38, 3.4e38, -0.0, 1e-45, 2.0 ** 31)
OUT_OF_RANGE_F = (math.nan, math.inf, -math.inf, 1e38, -1e38, 3.4e38, 2.0 ** 31, -(2.0 ** 31))
"""Values no parameter of the SITL accepts (a PARAM_SET of an in-range value is a legitimate
request, which only signing can refuse)."""
SUPPORTED = (512, 520, 511, 510, 400, 176, 21, 22, 185, 420, 246)


class Proc:
    def __init__(self, name: str, args: list[str], tmp: Path):
        self.name = name
        self.out = tmp / f"{name}.out"
        self._fh = self.out.open("w")
        self.p = subprocess.Popen([sys.executable, "-m", "pmrac_mav.cli", *args], stdout=self._fh,
                                  stderr=subprocess.STDOUT, cwd=ROOT, env=dict(os.environ, PYTHONUNBUFFERED="1"))

    def alive(self) -> bool:
        return self.p.poll() is None

    def stop(self) -> int:
        code = stop_process(self.p)
        self._fh.close()
        return code

    def text(self) -> str:
        return self.out.read_text() if self.out.is_file() else ""


def read_rows(path: Path) -> list[dict]:
    import csv

    if not path.is_file():
        return []
    lines = [ln for ln in path.read_text().split("\n")[:-1] if ln and not ln.startswith("#")]
    return list(csv.DictReader(lines)) if len(lines) >= 2 else []


def position(row: dict) -> np.ndarray:
    keys = ("pos_n", "pos_e", "pos_d") if "pos_n" in row else ("pos_n_m", "pos_e_m", "pos_d_m")
    return np.array([float(row[k]) for k in keys])


# --------------------------------------------------------------------------- hostile frames
def _f(rng) -> float:
    return float(HOSTILE_F[rng.integers(0, len(HOSTILE_F))])


def _i(rng, bits: int, signed: bool = False) -> int:
    lo, hi = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if signed else (0, (1 << bits) - 1)
    return int((lo, hi, 0, hi // 2 + 1)[rng.integers(0, 4)])


def hostile_to_sitl(rng):
    """A message with hostile fields, of a kind the SITL handles."""
    k = rng.integers(0, 9)
    if k <= 2:
        p = [_f(rng) for _ in range(7)]
        if not any(math.isinf(v) or abs(v) >= 1e9 for v in p):
            p[int(rng.integers(0, 7))] = 1e38   # at least one field no command can take
        cmd = int(SUPPORTED[rng.integers(0, len(SUPPORTED))])
        if k == 2:
            return M.MAVLink_command_int_message(1, 1, _i(rng, 8), cmd, 0, 0, *p[0:4], _i(rng, 32, True),
                                                 _i(rng, 32, True), p[6])
        return M.MAVLink_command_long_message(1, 1, cmd, _i(rng, 8), *p)
    if k == 3:
        name = (b"COM_OF_LOSS_T", b"SIM_MOT1_EFF", b"COM_OBL_ACT", b"MC_ROLLRATE_P", b"\xff\xfe")[rng.integers(0, 5)]
        value = float(OUT_OF_RANGE_F[rng.integers(0, len(OUT_OF_RANGE_F))])
        return M.MAVLink_param_set_message(1, 1, name, value, _i(rng, 8))
    if k == 4:
        return M.MAVLink_set_actuator_control_target_message(_i(rng, 64), 0, 1, 1, [_f(rng) for _ in range(8)])
    if k == 5:
        return M.MAVLink_set_attitude_target_message(_i(rng, 32), 1, 1, _i(rng, 8), [_f(rng) for _ in range(4)],
                                                     _f(rng), _f(rng), _f(rng), _f(rng))
    if k == 6:
        return M.MAVLink_file_transfer_protocol_message(0, 1, 1, list(rng.integers(0, 256, 251)))
    if k == 7:
        return M.MAVLink_param_request_read_message(1, 1, b"\xff" * 16, _i(rng, 16, True))
    return M.MAVLink_timesync_message(_i(rng, 64, True), _i(rng, 64, True))


def plausible_from_companion(rng):
    """A believable setpoint claiming the companion's ids (a forger on another address)."""
    c = [0.3 + 0.4 * float(rng.random()) for _ in range(4)] + [0.0] * 4
    return M.MAVLink_set_actuator_control_target_message(0, 0, 1, 1, c)


def hostile_to_companion(rng):
    """Telemetry with hostile fields, of the kinds the companion reads."""
    k = rng.integers(0, 7)
    if k == 0:
        return M.MAVLink_attitude_quaternion_message(_i(rng, 32), *[_f(rng) for _ in range(7)], [0.0] * 4)
    if k == 1:
        return M.MAVLink_local_position_ned_message(_i(rng, 32), *[_f(rng) for _ in range(6)])
    if k == 2:
        return M.MAVLink_heartbeat_message(_i(rng, 8), _i(rng, 8), _i(rng, 8), _i(rng, 32), _i(rng, 8), 3)
    if k == 3:
        return M.MAVLink_command_ack_message(_i(rng, 16), _i(rng, 8), _i(rng, 8), _i(rng, 32, True), 1, 191)
    if k == 4:
        return M.MAVLink_extended_sys_state_message(_i(rng, 8), _i(rng, 8))
    if k == 5:
        return M.MAVLink_highres_imu_message(_i(rng, 64), *[_f(rng) for _ in range(13)], _i(rng, 16), 0)
    return M.MAVLink_statustext_message(_i(rng, 8), bytes(rng.integers(0, 256, 50, dtype=np.uint8)))


def plausible_from_autopilot(rng, t_ms: int):
    """Believable telemetry claiming the autopilot's ids: 1 m off to the north, level."""
    if rng.random() < 0.5:
        return M.MAVLink_local_position_ned_message(t_ms, 1.0, 0.0, -2.0, 0.0, 0.0, 0.0)
    return M.MAVLink_attitude_quaternion_message(t_ms, 0.996, 0.087, 0.0, 0.0, 0.0, 0.0, 0.0, [0.0] * 4)


class Attacker:
    """One UDP socket sending hostile datagrams to both processes and keeping what the SITL sends it."""

    def __init__(self, sitl_addr, comp_addr, seed: int, signing_key: bytes | None):
        self.rng = np.random.default_rng(seed)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.targets = {"sitl": sitl_addr, "companion": comp_addr}
        self.sent = {"sitl": 0, "companion": 0}
        self.kinds = {"sitl": {}, "companion": {}}
        self.captured: list[bytes] = []
        self.mine = M.MAVLink(None, *ATTACKER)
        self.as_companion = M.MAVLink(None, *COMPANION)
        self.as_autopilot = M.MAVLink(None, *AUTOPILOT)
        self.forged = None
        if signing_key is not None:  # frames signed with a wrong key
            from pmrac_mav.link.signing import enable_signing

            self.forged = M.MAVLink(None, *COMPANION)
            enable_signing(self.forged, bytes(b ^ 0x5A for b in signing_key))

    def hello(self) -> None:
        """Become a peer of the SITL's listening link (it then sends us telemetry to replay)."""
        self.sock.sendto(M.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(self.mine), self.targets["sitl"])

    def capture(self) -> None:
        for _ in range(200):
            try:
                data = self.sock.recv(4096)
            except BlockingIOError:
                return
            if len(self.captured) < 5000:
                self.captured.append(data)

    def datagram(self, target: str, t_ms: int) -> tuple[str, bytes]:
        rng = self.rng
        r = rng.random()
        if r < 0.2:
            return "random", bytes(rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8))
        hostile = hostile_to_sitl if target == "sitl" else hostile_to_companion
        if r < 0.35:
            raw = hostile(rng).pack(self.mine)
            return "truncated", raw[:int(rng.integers(1, len(raw)))]
        if r < 0.7:
            return "hostile_fields", hostile(rng).pack(self.mine)
        if r < 0.85:
            if target == "sitl":
                return "spoofed_ids", plausible_from_companion(rng).pack(self.as_companion)
            return "spoofed_ids", plausible_from_autopilot(rng, t_ms).pack(self.as_autopilot)
        if r < 0.93 and self.captured:
            return "replay", self.captured[int(rng.integers(0, len(self.captured)))]
        if self.forged is not None:
            return "wrong_key", plausible_from_companion(rng).pack(self.forged)
        return "hostile_fields", hostile(rng).pack(self.as_companion if target == "sitl" else self.as_autopilot)

    def send_burst(self, n: int, t_ms: int) -> None:
        for _ in range(n):
            for target in ("sitl", "companion"):
                kind, data = self.datagram(target, t_ms)
                try:
                    self.sock.sendto(data, self.targets[target])
                except (BlockingIOError, OSError):
                    continue
                self.sent[target] += 1
                self.kinds[target][kind] = self.kinds[target].get(kind, 0) + 1

    def close(self) -> None:
        self.sock.close()


# --------------------------------------------------------------------------- the run
def fly_under_attack(tmp_path: Path, signing: bool) -> dict:
    key_file = None
    key = None
    if signing:
        key = bytes(range(100, 132))
        key_file = tmp_path / "key"
        key_file.write_text(key.hex() + "\n")
        key_file.chmod(0o600)
    p_api, p_atk = free_udp_port(), free_udp_port()
    while p_atk == p_api:
        p_atk = free_udp_port()
    truth, comp_log = tmp_path / "truth.csv", tmp_path / "companion.csv"
    sitl_stats, comp_stats = tmp_path / "sitl.json", tmp_path / "companion.json"
    sign = ["--signing-key", str(key_file)] if signing else []
    sitl = comp = None
    attacker = Attacker(("127.0.0.1", p_atk), ("127.0.0.1", p_api), seed=11 + signing, signing_key=key)
    try:
        sitl = Proc("sitl", ["sitl", "--connect", f"udpout:127.0.0.1:{p_api}", "--connect",
                             f"udpin:127.0.0.1:{p_atk}", "--log", str(truth), "--stats", str(sitl_stats),
                             "--seed", "3", *sign], tmp_path)
        comp = Proc("companion", ["run", "--connect", f"udpin:127.0.0.1:{p_api}", "--arm", "--offboard",
                                  "--takeoff", "2", "--log", str(comp_log), "--stats", str(comp_stats),
                                  "--quiet", *sign], tmp_path)
        deadline = time.monotonic() + WAIT_S
        while True:
            rows = read_rows(truth)
            fly = [r for r in rows if r["mode"] == "OFFBOARD" and r["armed"] == "1"]
            if len(fly) > 200 and np.linalg.norm(position(fly[-1]) - HOVER_NED) < 0.2:
                break
            for p in (sitl, comp):
                assert p.alive(), f"{p.name} exited ({p.p.returncode}) before hovering:\n{p.text()[-3000:]}"
            assert time.monotonic() < deadline, "timed out waiting for the hover"
            time.sleep(0.2)
        t_attack0 = float(read_rows(truth)[-1]["t_s"])
        attacker.hello()
        wall0 = time.monotonic()
        per_tick = int(math.ceil(PER_PROCESS / (ATTACK_S / 0.01)))
        while attacker.sent["sitl"] < PER_PROCESS or attacker.sent["companion"] < PER_PROCESS:
            attacker.capture()
            attacker.send_burst(per_tick, int((time.monotonic() - wall0) * 1000) + 100_000)
            time.sleep(0.01)
        attack_wall_s = time.monotonic() - wall0
        time.sleep(2.0)  # the effects of the last datagrams
        alive = {p.name: p.alive() for p in (sitl, comp)}
        t_attack1 = float(read_rows(truth)[-1]["t_s"])
    finally:
        attacker.close()
        codes = {p.name: p.stop() for p in (comp, sitl) if p is not None}
    rows = read_rows(truth)
    attacked = [r for r in rows if t_attack0 <= float(r["t_s"]) <= t_attack1]
    dev = max(float(np.linalg.norm(position(r) - HOVER_NED)) for r in attacked)
    crows = read_rows(comp_log)
    cmds = np.array([[float(r[f"motor_cmd_{i}"]) for i in range(1, 5)] for r in crows])
    result = {
        "signing": signing, "alive_after_attack": alive, "exit_codes": codes, "sent": attacker.sent,
        "kinds": attacker.kinds, "captured_for_replay": len(attacker.captured), "attack_wall_s": attack_wall_s,
        "attack_sim_s": t_attack1 - t_attack0, "max_deviation_m": dev,
        "modes_during_attack": sorted({r["mode"] for r in attacked}),
        "companion_rows": len(crows), "companion_nonfinite_cmds": int(np.sum(~np.isfinite(cmds))),
        "sitl_counters": json.loads(sitl_stats.read_text())["counters"] if sitl_stats.is_file() else None,
        "companion_counters": json.loads(comp_stats.read_text()) if comp_stats.is_file() else None,
    }
    (tmp_path / "fuzz.json").write_text(json.dumps(result, indent=1, default=str))
    print(json.dumps({k: v for k, v in result.items() if k not in ("sitl_counters", "companion_counters")},
                     default=str))
    print("sitl counters:", json.dumps(result["sitl_counters"]))
    print("companion counters:", json.dumps(result["companion_counters"], default=str)[:4000])
    return result


def _check_common(r: dict) -> None:
    assert all(r["alive_after_attack"].values()), r["alive_after_attack"]
    assert all(n >= PER_PROCESS for n in r["sent"].values()), r["sent"]
    assert r["companion_nonfinite_cmds"] == 0
    assert r["modes_during_attack"] == ["OFFBOARD"], r["modes_during_attack"]
    assert r["max_deviation_m"] < 0.5, r["max_deviation_m"]
    c = r["sitl_counters"]
    assert c is not None and c.get("rx_rejected_malformed", 0) == 0   # every field caught by a check
    assert c.get("param_set", 0) == 0 and c.get("failures_injected", 0) == 0 and c.get("reboots", 0) == 0


@pytest.mark.slow
def test_fuzz_both_processes_in_flight(tmp_path):
    r = fly_under_attack(tmp_path, signing=False)
    _check_common(r)
    c = r["sitl_counters"]
    assert c.get("sp_other_source", 0) > 1000        # the forged setpoints were seen, and ignored
    assert c.get("cmd_not_accepted", 0) > 1000       # the hostile commands were answered, and denied
    assert c.get(f"rx_from_system_{ATTACKER[0]}", 0) > 1000


@pytest.mark.slow
def test_fuzz_with_signing_no_unsigned_frame_is_acted_on(tmp_path):
    r = fly_under_attack(tmp_path, signing=True)
    _check_common(r)
    c = r["sitl_counters"]
    # the attacker's own frames are unsigned: none reached a handler (its HELLO heartbeat is allowed
    # unsigned, as PX4 allows HEARTBEAT, and does nothing)
    assert c.get(f"rx_from_system_{ATTACKER[0]}", 0) <= 1
    assert c.get("sp_other_source", 0) == 0 and c.get("cmd_not_accepted", 0) <= 5  # the companion's own
    assert c["signing_unsigned_dropped"] > 5000 and c["signing_bad_signature"] > 100
    assert c["signing_replayed"] > 100
