"""ULog writer: files read back by pyulog (PX4's reference reader) with the values, types and messages written."""

import math
import struct
import subprocess
import sys

import numpy as np
import pytest

from pmrac_mav.logs.ulog import MAGIC, FlightULog, ULogError, ULogWriter

pyulog = pytest.importorskip("pyulog", reason="pyulog not installed (pip install pyulog)")


def _read(path):
    from pyulog import ULog

    return ULog(str(path))


def test_round_trip_values_info_params_messages(tmp_path):
    f = tmp_path / "a.ulg"
    with ULogWriter(f, start_us=1_000, info={"sys_name": "pmrac-mav", "ver_sw": "1.2.3", "n": 7},
                    params={"PMRAC_GAIN": 1.5, "PMRAC_MODE": 2}) as w:
        pos = w.add_topic("vehicle_local_position", [("x", "float"), ("y", "float"), ("z", "double")])
        est = w.add_topic("pmrac_estimates", [("lambda_hat", "float", 4), ("count", "uint32_t"),
                                              ("flag", "bool")])
        for i in range(200):
            t = 1_000 + 10_000 * i
            w.write(pos, t, (0.01 * i, -0.5, -2.0 - 1e-9 * i))
            w.write(est, t, (1.0, 0.9, 0.5, math.nan, i, i % 2 == 0))
            if i == 120:
                w.log("rotor 3 at 50 %", t, level="WARNING")
                w.set_param("PMRAC_GAIN", 2.5, t)
    u = _read(f)
    assert u.msg_info_dict["sys_name"] == "pmrac-mav" and u.msg_info_dict["ver_sw"] == "1.2.3"
    assert u.msg_info_dict["n"] == 7
    assert u.initial_parameters == {"PMRAC_GAIN": 1.5, "PMRAC_MODE": 2}
    assert u.changed_parameters == [(1_201_000, "PMRAC_GAIN", 2.5)]
    d = {x.name: x.data for x in u.data_list}
    assert set(d) == {"vehicle_local_position", "pmrac_estimates"}
    p = d["vehicle_local_position"]
    np.testing.assert_array_equal(p["timestamp"], 1_000 + 10_000 * np.arange(200))
    np.testing.assert_allclose(p["x"], np.float32(0.01 * np.arange(200)))
    np.testing.assert_array_equal(p["z"], -2.0 - 1e-9 * np.arange(200))  # double kept exactly
    e = d["pmrac_estimates"]
    assert e["lambda_hat[2]"][0] == 0.5 and np.isnan(e["lambda_hat[3]"]).all()
    np.testing.assert_array_equal(e["count"], np.arange(200))
    assert list(e["flag"][:3]) == [1, 0, 1]
    msgs = [(m.log_level_str(), m.message, m.timestamp) for m in u.logged_messages]
    assert msgs == [("WARNING", "rotor 3 at 50 %", 1_201_000)]


def test_header_and_definitions_follow_the_spec(tmp_path):
    f = tmp_path / "h.ulg"
    with ULogWriter(f, start_us=123_456) as w:
        t = w.add_topic("a", [("v", "float")])
        w.write(t, 123_456, (1.0,))
    raw = f.read_bytes()
    assert raw[:7] == MAGIC and raw[7] == 1 and struct.unpack("<Q", raw[8:16])[0] == 123_456
    size, kind = struct.unpack("<HB", raw[16:19])
    assert chr(kind) == "B" and size == 40  # flag bits come first, fixed size
    assert b"a:uint64_t timestamp;float v;" in raw


def test_a_log_cut_off_after_a_flush_is_readable(tmp_path):
    """A killed process leaves the flushed part: still a valid file for pyulog."""
    f = tmp_path / "cut.ulg"
    w = ULogWriter(f, start_us=0)
    t = w.add_topic("a", [("v", "float")])
    for i in range(50):
        w.write(t, i * 1000, (float(i),))
    w.flush()
    data = f.read_bytes()
    (tmp_path / "copy.ulg").write_bytes(data + b"\x07\x00D")  # plus a torn, partial message
    u = _read(tmp_path / "copy.ulg")
    assert len(u.data_list[0].data["v"]) == 50
    w.close()


@pytest.mark.parametrize("build, needle", [
    (lambda w: w.add_topic("bad name", [("x", "float")]), "topic"),
    (lambda w: w.add_topic("t", [("x", "float128")]), "type"),
    (lambda w: w.add_topic("t", [("x", "float"), ("x", "float")]), "twice"),
    (lambda w: w.write(w.add_topic("t", [("x", "float", 3)]), 0, (1.0, 2.0)), "3 values"),
    (lambda w: w.write(w.add_topic("t", [("x", "uint8_t")]), 0, (300,)), "t:"),
])
def test_misuse_is_a_clear_error(tmp_path, build, needle):
    with ULogWriter(tmp_path / "m.ulg") as w:
        with pytest.raises(ULogError, match=needle.rstrip(":")):
            build(w)


def test_topics_are_declared_before_data(tmp_path):
    with ULogWriter(tmp_path / "late.ulg") as w:
        w.write(w.add_topic("a", [("v", "float")]), 0, (1.0,))
        with pytest.raises(ULogError, match="before the first sample"):
            w.add_topic("b", [("v", "float")])


def test_flight_log_vocabulary_topics(tmp_path):
    """Rows in the flight-log column vocabulary become PX4-named topics (companion use)."""
    f = tmp_path / "c.ulg"
    cols = ("t_s", "pos_n", "pos_e", "pos_d", "ref_n", "ref_e", "ref_d", "lambda_hat_1", "saturated")
    with FlightULog(f, columns=cols, extra={"pmrac_companion": [("armed", "uint8_t", ("armed",))]}) as ul:
        assert "pmrac_truth" not in ul.topics and "pmrac_companion" in ul.topics
        for i in range(10):
            row = {"pos_n": 0.1 * i, "pos_d": -2.0, "ref_d": -2.0, "lambda_hat_1": 0.8, "armed": 1,
                   "saturated": 0}
            ul.write_row(i * 4000, row.get)
        ul.log("safety hold", 40_000, "ERR")
    u = _read(f)
    d = {x.name: x.data for x in u.data_list}
    np.testing.assert_allclose(d["vehicle_local_position"]["x"], np.float32(0.1 * np.arange(10)))
    assert np.isnan(d["vehicle_local_position"]["vx"]).all()  # a column the rows do not have
    assert d["pmrac_estimates"]["lambda_hat[0]"][0] == pytest.approx(0.8)
    assert list(d["pmrac_companion"]["armed"]) == [1] * 10
    assert u.msg_info_dict["sys_name"] == "pmrac-mav"
    assert u.logged_messages[0].message == "safety hold"


def test_sim_log_ulg_reads_back_and_plots(tmp_path):
    """`sim --log x.ulg` then `plot x.ulg`, and pyulog's own ulog_info on the file."""
    from pmrac_mav.cli import main
    from pmrac_mav.sim.log import FlightLog

    f = tmp_path / "hover.ulg"
    assert main(["sim", "hover", "--duration", "2", "--log", str(f), "--json", "-q"]) == 0
    log = FlightLog.load(f)
    assert log.meta["scenario"] == "hover" and len(log) > 150
    assert abs(log.col("pos_d")[-1] + 2.0) < 0.2 and "lambda_hat_1" in log.columns
    assert main(["plot", str(f), "-o", str(tmp_path / "fig")]) == 0
    info = subprocess.run([sys.executable, "-c", "import sys; from pyulog.info import main; "
                           "sys.argv = ['ulog_info', sys.argv[1]]; main()", str(f)],
                          capture_output=True, text=True, timeout=60)
    assert info.returncode == 0, info.stderr
    assert "vehicle_local_position" in info.stdout and "sys_name: pmrac-mav" in info.stdout


def test_ulog_messages_become_event_marks(tmp_path):
    """A companion ULog's phase messages are drawn as labelled event lines by `plot`."""
    from pmrac_mav.sim.log import FlightLog
    from pmrac_mav.sim.plot import meta_marks

    f = tmp_path / "m.ulg"
    with FlightULog(f, columns=("pos_n", "pos_e", "pos_d"), info={"pmrac_controller": "hierarchical"}) as ul:
        ul.log("phase connecting -> streaming", 0)
        ul.log("phase streaming -> flying", 0)
        for i in range(5):
            ul.write_row(i * 1_000_000, {"pos_n": 0.0, "pos_e": 0.0, "pos_d": -1.0}.get)
        ul.log("safety hold: position stale", 3_000_000, "ERR")
    log = FlightLog.load(f)
    assert log.meta["controller"] == "hierarchical"
    assert meta_marks(log) == [(0.0, "phase streaming -> flying"), (3.0, "safety hold: position stale")]
