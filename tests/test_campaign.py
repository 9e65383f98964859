"""Monte-Carlo campaigns: spec validation, reproducible draws, local and Dask runs, kill + resume, report."""

import dataclasses
import importlib.util
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from pmrac_mav.campaign.spec import draw, load_spec, scenario_toml, spec_from_dict
from pmrac_mav.cli import main
from pmrac_mav.config.schema import ConfigError

ROOT = Path(__file__).resolve().parent.parent
BASE = str(ROOT / "configs" / "scenarios" / "thesis_rotor3_wind.toml")
HAVE = {m: importlib.util.find_spec(m) is not None for m in ("pyarrow", "distributed", "tqdm")}
needs_arrow = pytest.mark.skipif(not HAVE["pyarrow"], reason="pyarrow not installed (pip install '.[campaign]')")
needs_dask = pytest.mark.skipif(not (HAVE["pyarrow"] and HAVE["distributed"]),
                                reason="distributed/pyarrow not installed (pip install '.[campaign]')")


def small_spec(tmp_path, name="small", draws=6, duration=3.0, controllers=("baseline", "hierarchical"), extra=""):
    p = tmp_path / f"{name}.toml"
    p.write_text(f"""
name = "{name}"
scenario = "{BASE}"
controllers = {json.dumps(list(controllers))}
draws = {draws}
seed = 11
duration_s = {duration}
[success]
max_peak_m = 0.3
[params]
fault_rotor = {{ dist = "choice", values = [1, 2, 3, 4] }}
efficiency = {{ dist = "uniform", lo = 0.5, hi = 0.95 }}
fault_time_s = {{ dist = "uniform", lo = 1.0, hi = 2.0 }}
wind_speed_m_s = {{ dist = "uniform", lo = 0.0, hi = 6.0 }}
wind_from_deg = {{ dist = "uniform", lo = 0.0, hi = 360.0 }}
wind_time_s = 0.5
{extra}
""")
    return p


def _spec(**over):
    d = {"scenario": BASE, "draws": 10, "seed": 3, "params": {}}
    params = over.pop("params", {})
    d.update(over)
    d["params"].update(params)
    return spec_from_dict(d, file="c.toml", base_dir=ROOT)


# ----------------------------------------------------------------------------- spec
@pytest.mark.parametrize("over, key, text", [
    ({"params": {"efficiency": {"dist": "uniform", "lo": 0.5, "hi": 1.2}, "fault_rotor": 1, "fault_time_s": 5.0}},
     "params.efficiency.hi", "out of range [0, 1]"),
    ({"params": {"wind_speed_m_s": {"dist": "unifrom", "lo": 0, "hi": 3}}}, "params.wind_speed_m_s.dist",
     "is not one of uniform, choice, normal, grid"),
    ({"params": {"fault_rotor": {"dist": "choice", "values": [1, 5]}, "efficiency": 0.8, "fault_time_s": 5.0}},
     "params.fault_rotor.values[1]", "out of range [0, 4]"),
    ({"params": {"fault_rotor": 2, "efficiency": 0.8, "fault_time_s": 61.0}}, "params.fault_time_s",
     "out of range [0, 60] s"),
    ({"params": {"efficiency": 0.8}}, "params.efficiency", "without params.fault_rotor"),
    ({"params": {"wind_speed_m_s": {"dist": "normal", "mean": 30.0, "std": 1.0, "lo": 0.0, "hi": 6.0}}},
     "params.wind_speed_m_s", "probability"),
    ({"params": {"wind_speed_m_s": {"dist": "uniform", "lo": 3.0, "hi": 3.0}}}, "params.wind_speed_m_s.hi",
     "must be > lo"),
    ({"params": {"gust": 1.0}}, "params.gust", "unknown key"),
    ({"controllers": ["baseline", "pid"]}, "controllers[1]", "is not one of baseline, unified, hierarchical"),
    ({"draws": 0}, "draws", "out of range [1,"),
    ({"seed": -1}, "seed", "out of range"),
    ({"scenario": "nope.toml"}, "scenario", "no such file"),
    ({"params": {"wind_speed_m_s": {"dist": "grid", "values": []}}}, "params.wind_speed_m_s.values",
     "non-empty list"),
])
def test_bad_spec_names_file_key_and_range(over, key, text):
    with pytest.raises(ConfigError) as e:
        _spec(**over)
    assert e.value.key == key and text in e.value.message
    assert str(e.value).startswith("c.toml: ")


def test_bad_spec_on_the_command_line_is_one_line_exit_2(tmp_path, capsys):
    p = small_spec(tmp_path, extra="payload_kg = -1.0")
    assert main(["campaign", str(p), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "params.payload_kg: value -1.0 out of range [0, 100] kg" in err
    assert not (tmp_path / "o").exists()


def test_draws_reproducible_from_seed_and_index_alone():
    s = _spec(params={"fault_rotor": {"dist": "choice", "values": [1, 2, 3, 4]},
                      "efficiency": {"dist": "uniform", "lo": 0.5, "hi": 0.95}, "fault_time_s": 20.0,
                      "wind_speed_m_s": {"dist": "normal", "mean": 3.0, "std": 2.0, "lo": 0.0, "hi": 6.0}})
    more = dataclasses.replace(s, draws=1000)
    a = [draw(s, n) for n in range(10)]
    assert [draw(more, n) for n in reversed(range(10))][::-1] == a        # order and count do not matter
    assert len({d["efficiency"] for d in a}) == 10 and len({d["seed"] for d in a}) == 10
    assert all(0.0 <= d["wind_speed_m_s"] <= 6.0 for d in (draw(more, n) for n in range(1000)))
    # a parameter's stream is its own: changing the wind distribution leaves the efficiency draws alone
    other = _spec(params={"fault_rotor": {"dist": "choice", "values": [1, 2, 3, 4]},
                          "efficiency": {"dist": "uniform", "lo": 0.5, "hi": 0.95}, "fault_time_s": 20.0})
    assert [draw(other, n)["efficiency"] for n in range(10)] == [d["efficiency"] for d in a]
    assert draw(other, 0)["wind_speed_m_s"] == 0.0                         # default: no wind
    # another campaign seed gives other draws
    assert draw(dataclasses.replace(s, seed=4), 0)["efficiency"] != a[0]["efficiency"]


def test_grid_cells_and_choice_weights():
    s = _spec(draws=3, params={"wind_speed_m_s": {"dist": "grid", "lo": 0.0, "hi": 4.0, "n": 5},
                               "fault_rotor": {"dist": "grid", "values": [1, 3]}, "fault_time_s": 10.0,
                               "efficiency": {"dist": "choice", "values": [0.5, 0.9], "weights": [0.0, 1.0]}})
    assert s.n_cells == 10 and s.n_draws == 30 and s.n_flights == 90
    cells = [(draw(s, n)["wind_speed_m_s"], draw(s, n)["fault_rotor"]) for n in range(30)]
    assert sorted(set(cells)) == sorted((w, r) for w in (0.0, 1.0, 2.0, 3.0, 4.0) for r in (1, 3))
    assert all(cells.count(c) == 3 for c in set(cells))
    assert cells[:10] == cells[10:20]                                      # every cell before any repeats
    assert {draw(s, n)["efficiency"] for n in range(30)} == {0.9}


def test_flight_scenario_events():
    from pmrac_mav.campaign.spec import flight_scenario

    s = _spec(params={"fault_rotor": 0, "efficiency": 0.7, "fault_time_s": 30.0, "wind_speed_m_s": 2.0,
                      "wind_from_deg": 270.0, "wind_time_s": 5.0, "payload_kg": 0.2, "payload_time_s": 40.0,
                      "vehicle": {"dist": "choice", "values": ["configs/vehicles/px4_sih_quadx.toml"]}})
    sc = flight_scenario(s, draw(s, 0))
    kinds = [(e.type, e.t_s) for e in sc.events]
    assert kinds == [("wind", 5.0)] + [("rotor", 30.0)] * 4 + [("payload", 40.0)]
    assert sc.events[0].mean_ned.tolist() == [0.0, 2.0, 0.0]
    assert sc.seed == draw(s, 0)["seed"] and sc.duration_s == 60.0
    assert sc.vehicle_path == (ROOT / "configs" / "vehicles" / "px4_sih_quadx.toml").resolve()
    with pytest.raises(ConfigError, match=r"params.vehicle.values\[0\]: no such file"):
        _spec(params={"vehicle": {"dist": "choice", "values": ["nope.toml"]}})


def test_bundled_specs_load():
    env = load_spec(ROOT / "configs" / "campaigns" / "thesis_envelope.toml")
    assert env.n_flights == 3000 and set(env.varied) >= {"fault_rotor", "efficiency", "wind_speed_m_s",
                                                          "wind_from_deg", "fault_time_s"}
    d = [draw(env, n) for n in range(200)]
    assert {x["fault_rotor"] for x in d} == {1, 2, 3, 4}
    assert 0.5 <= min(x["efficiency"] for x in d) and max(x["efficiency"] for x in d) <= 0.95
    sweep = load_spec(ROOT / "configs" / "campaigns" / "wind_authority.toml")
    assert sweep.grid and sweep.n_cells == 33


# ----------------------------------------------------------------------------- runs
@pytest.fixture(scope="module")
def local_run(tmp_path_factory):
    """A small campaign flown by 2 local worker processes (kernels warmed here first)."""
    if not HAVE["pyarrow"]:
        pytest.skip("pyarrow not installed (pip install '.[campaign]')")
    from pmrac_mav.campaign.execute import prepare_worker

    tmp = tmp_path_factory.mktemp("camp")
    spec_path = small_spec(tmp, extra='wind_turbulence_m_s = { dist = "uniform", lo = 0.0, hi = 0.5 }\n'
                                      'payload_kg = { dist = "choice", values = [0.0, 0.1] }\npayload_time_s = 2.5')
    prepare_worker(load_spec(spec_path))      # compile/load the kernels once for the worker processes
    out = tmp / "out"
    rc = main(["campaign", str(spec_path), "--out", str(out), "--workers", "2", "--chunk", "3"])
    assert rc == 0
    return spec_path, out


@needs_arrow
def test_local_run_writes_one_row_per_flight_with_metrics_and_parameters(local_run):
    from pmrac_mav.campaign.store import read_results, result_files

    spec_path, out = local_run
    t = read_results(out)
    assert t.num_rows == 12 and len(result_files(out)) == 4
    rows = t.to_pylist()
    assert sorted((r["draw"], r["controller"]) for r in rows) == sorted(
        (n, c) for n in range(6) for c in ("baseline", "hierarchical"))
    for key in ("pos_err_peak_m", "pos_err_rms_m", "pos_err_peak_ned_m", "post_event_peak_m", "settle_s",
                "lambda_true_final", "lambda_hat_final", "theta_d_pos_hat_final_n", "motor_saturation_frac",
                "crashed", "crash_reason", "wall_s", "realtime_factor", "efficiency", "fault_rotor",
                "wind_speed_m_s", "wind_from_deg", "seed", "success"):
        assert key in t.column_names, key
    assert len({r["worker"] for r in rows}) == 2                     # both workers flew
    spec = load_spec(spec_path)
    assert {r["payload_kg"] for r in rows} == {0.0, 0.1}
    for r in rows:
        d = draw(spec, r["draw"])
        assert r["efficiency"] == d["efficiency"] and r["seed"] == d["seed"]
        assert r["success"] == (not r["crashed"] and r["pos_err_peak_m"] <= 0.3)
        assert (r["lambda_hat_final"] is None) == (r["controller"] == "baseline")
        assert r["lambda_true_final"][r["fault_rotor"] - 1] == pytest.approx(r["efficiency"])


@needs_arrow
def test_fly_one_draw_reproduces_its_row_and_scenario_file(local_run, tmp_path, capsys):
    from pmrac_mav.campaign.store import read_results
    from pmrac_mav.config.scenario import load_scenario
    from pmrac_mav.sim.runner import simulate

    spec_path, out = local_run
    row = [r for r in read_results(out).to_pylist() if r["draw"] == 4 and r["controller"] == "hierarchical"][0]
    scen = tmp_path / "d4.toml"
    assert main(["campaign", "fly", str(spec_path), "--draw", "4", "--controller", "hierarchical", "--json",
                 "--write-scenario", str(scen)]) == 0
    j = json.loads(capsys.readouterr().out)
    for k in ("pos_err_peak_m", "pos_err_rms_m", "lambda_hat_final", "crashed"):
        assert j[k] == row[k], k
    sc = load_scenario(scen)
    assert {e.type for e in sc.events} >= {"wind", "rotor"}
    assert any(e.type == "wind" and e.turbulence_m_s == row["wind_turbulence_m_s"] > 0 for e in sc.events)
    res = simulate(sc, "hierarchical")
    assert res.metrics["pos_err_peak_m"] == row["pos_err_peak_m"]
    assert main(["campaign", "fly", str(spec_path), "--draw", "6"]) == 2          # only draws 0..5 exist


@needs_arrow
def test_report_summary_and_figures(local_run):
    from pmrac_mav.campaign.report import write_report
    from pmrac_mav.campaign.store import read_results

    spec_path, out = local_run
    md, figs = write_report(out, worst=2)
    assert (out / "report.md").read_text() == md
    assert [f.name for f in figs] == ["success_heatmap.png", "peak_cdf.png", "ratio_vs_efficiency.png"]
    assert all(f.stat().st_size > 10000 for f in figs)
    rows = read_results(out).to_pylist()
    for c in ("baseline", "hierarchical"):
        rate = np.mean([r["success"] for r in rows if r["controller"] == c])
        assert f"| {c} | 6 | {100 * rate:.1f} % |" in md
    b = {r["draw"]: r["pos_err_peak_m"] for r in rows if r["controller"] == "baseline"}
    ratios = [r["pos_err_peak_m"] / b[r["draw"]] for r in rows if r["controller"] == "hierarchical"]
    assert f"| hierarchical | 6 | {np.median(ratios):.3g} |" in md
    worst = max((r for r in rows if r["controller"] == "baseline"), key=lambda r: r["pos_err_peak_m"])
    assert f"pmrac-mav campaign fly {spec_path} --draw {worst['draw']} --controller baseline" in md


@needs_arrow
def test_existing_directory_needs_resume(local_run, capsys):
    spec_path, out = local_run
    assert main(["campaign", str(spec_path), "--out", str(out)]) == 2
    assert "--resume" in capsys.readouterr().err
    assert main(["campaign", str(spec_path), "--out", str(out), "--resume"]) == 0
    assert "already done" in capsys.readouterr().out


def _children(pid):
    kids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                kids.append(int(d.name))
    return kids


def _alive(pid):
    try:
        st = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return st.rsplit(")", 1)[1].split()[0] != "Z"


def _killed_when(spec_path, out, chunk, ready, poll_s=0.01, timeout_s=120.0):
    """Run ``pmrac-mav campaign`` (1 worker, ``--chunk``) in a process and SIGKILL it once ``ready()``;
    returns the child processes it had."""
    proc = subprocess.Popen([sys.executable, "-m", "pmrac_mav.cli", "campaign", str(spec_path), "--out", str(out),
                             "--workers", "1", "--chunk", str(chunk), "--quiet"], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    kids = []
    try:
        t_end = time.monotonic() + timeout_s
        while proc.poll() is None and time.monotonic() < t_end and not ready():
            kids = _children(proc.pid) or kids
            time.sleep(poll_s)
        kids = _children(proc.pid) or kids
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait()
    return kids


@needs_arrow
@pytest.mark.slow
def test_sigkill_mid_run_then_resume_flies_only_what_is_missing(tmp_path, local_run):
    from pmrac_mav.campaign.store import read_results, result_files

    spec_path = small_spec(tmp_path, name="kill", draws=80, duration=8.0, controllers=("baseline",))
    out = tmp_path / "out"
    kids = _killed_when(spec_path, out, 2, lambda: len(result_files(out)) >= 3)
    first = {f.name: f.read_bytes() for f in result_files(out)}
    assert 3 <= len(first) < 40, "the campaign must be killed mid-way"
    t_end = time.monotonic() + 10                               # the worker dies with its parent
    while any(_alive(k) for k in kids) and time.monotonic() < t_end:
        time.sleep(0.05)
    leftover = [k for k in kids if _alive(k)]
    for k in leftover:
        os.kill(k, signal.SIGKILL)
    assert not leftover
    # what a kill (or a damaged disk) can leave: a half-written temporary file, an unreadable file
    (out / "results" / ".tmp-deadbeef.parquet").write_bytes(b"PAR1\x00\x01half")
    (out / "results" / "chunk-000000999-bad.parquet").write_bytes(b"not parquet")
    done_before = {(r["draw"], r["controller"]) for r in read_results(out).to_pylist()}
    assert main(["campaign", str(spec_path), "--out", str(out), "--resume", "--workers", "1", "--quiet"]) == 0
    assert not (out / "results" / ".tmp-deadbeef.parquet").exists()
    assert (out / "corrupt" / "chunk-000000999-bad.parquet").exists()
    for name, data in first.items():                             # the first run's files are kept as they were
        assert (out / "results" / name).read_bytes() == data
    import pyarrow.parquet as pq

    t = pq.read_table(out / "results", columns=["draw", "controller"])    # the directory is one dataset
    seen = list(zip(t.column("draw").to_pylist(), t.column("controller").to_pylist()))
    assert sorted(seen) == [(n, "baseline") for n in range(80)]  # every flight once: none lost, none twice
    assert done_before < set(seen)


def test_guided_chunks_shrink_to_single_flights_and_keep_the_order():
    from pmrac_mav.campaign.execute import GUIDED_SHARE, plan_chunks

    spec = load_spec(ROOT / "configs" / "campaigns" / "thesis_envelope.toml")
    todo = [(n, c) for n in range(40) for c in spec.controllers]
    chunks = plan_chunks(spec, todo, 2)
    sizes = [len(c) for c in chunks]
    assert [f for c in chunks for f in c] == todo                       # every flight once, in order
    assert sizes == sorted(sizes, reverse=True) and sizes[-1] == 1     # big first, one flight last
    assert sizes[0] <= -(-len(todo) // (2 * GUIDED_SHARE))               # 1/(share x workers) of them
    big = plan_chunks(spec, [(n, c) for n in range(3000) for c in spec.controllers], 2)
    assert max(len(c) for c in big) < 60                                 # capped by the compute per chunk
    assert [len(c) for c in plan_chunks(spec, todo, 2, chunk_flights=7)][:3] == [7, 7, 7]


@needs_arrow
def test_journal_skips_a_torn_line_and_compaction_adds_only_missing_rows(tmp_path):
    from pmrac_mav.campaign import store

    spec = _spec()
    store.write_manifest(tmp_path, spec)
    rows = [{"campaign": "c", "identity": spec.identity, "draw": n, "controller": "baseline", "error": None,
             "pos_err_peak_m": 0.1 * n, "lambda_hat_final": None, "finished_unix_s": time.time()} for n in range(4)]
    store.write_chunk(tmp_path, rows[:2])
    j = store.Journal(tmp_path)
    assert all(j.append(r) for r in rows[1:]) and not j.append(rows[3])   # each (draw, controller) once
    j.close()
    with open(j.path, "ab") as fh:                                          # a kill in the middle of a write
        fh.write(b'{"draw": 9, "controller": "baseline", "pos_er')
    assert store.done_flights(tmp_path) == {(n, "baseline") for n in range(4)}
    assert store.read_results(tmp_path).num_rows == 4
    new = store.compact_journals(tmp_path)
    assert new is not None and not store.journal_files(tmp_path)
    import pyarrow.parquet as pq

    assert pq.read_table(new).column("draw").to_pylist() == [2, 3]       # row 1 was in the dataset already
    assert sorted(pq.read_table(tmp_path / "results").column("draw").to_pylist()) == [0, 1, 2, 3]


@needs_arrow
@pytest.mark.slow
def test_each_flight_is_on_disk_when_it_ends_not_when_its_chunk_does(tmp_path, local_run):
    """One chunk of 80 flights, SIGKILL mid-chunk: the flights finished before the kill are in the journal
    (no Parquet file exists yet), at most the one in progress is lost, and --resume flies only the rest."""
    from pmrac_mav.campaign import store

    spec_path = small_spec(tmp_path, name="journal", draws=80, duration=8.0, controllers=("baseline",))
    out = tmp_path / "out"
    _killed_when(spec_path, out, 80, lambda: sum(f.read_bytes().count(b"\n") for f in store.journal_files(out)) >= 5,
                 poll_s=0.005)
    assert not store.result_files(out), "killed before the chunk ended: no Parquet file yet"
    done = store.done_flights(out)
    assert 5 <= len(done) < 80 and done == {(n, "baseline") for n in range(len(done))}
    assert main(["campaign", str(spec_path), "--out", str(out), "--resume", "--workers", "1", "--quiet"]) == 0
    import pyarrow.parquet as pq

    t = pq.read_table(out / "results", columns=["draw", "controller"])
    seen = list(zip(t.column("draw").to_pylist(), t.column("controller").to_pylist()))
    assert sorted(seen) == [(n, "baseline") for n in range(80)]    # every flight once: none lost, none twice
    assert not store.journal_files(out)


@needs_dask
@pytest.mark.slow
def test_dask_cluster_flies_the_same_rows(local_run, capsys):
    from pmrac_mav.campaign.cluster import local_cluster
    from pmrac_mav.campaign.store import read_results

    spec_path, out_local = local_run
    out = out_local.parent / "dask"
    from pmrac_mav.campaign import execute as ex

    with local_cluster(2) as (addr, pids):
        assert len(pids) == 3 and all(_alive(p) for p in pids)
        rc = main(["campaign", str(spec_path), "--out", str(out), "--scheduler", addr, "--chunk", "2", "--quiet"])
        # the rows reach the coordinator flight by flight (worker events), before their chunk's result
        spec = load_spec(spec_path)
        backend = ex.DaskBackend(spec, addr, timeout_s=60.0)
        try:
            ex.store.write_manifest(out_local.parent / "dask2", spec)
            st = ex.run(spec, out_local.parent / "dask2", backend, ex.missing_flights(spec, set()), quiet=True,
                        chunk_flights=6)
        finally:
            backend.close()
    assert rc == 0
    assert st.flights_done == 12 and st.streamed >= 6 and all(0 <= x < 30 for x in st.persist_latency_s)
    assert not any(_alive(p) for p in pids)
    cols = ["draw", "controller", "pos_err_peak_m", "pos_err_rms_m", "crashed", "seed"]
    a = read_results(out_local).select(cols).to_pylist()
    b = read_results(out).select(cols).to_pylist()
    assert a == b
    assert len({r["worker"] for r in read_results(out).to_pylist()}) == 2


@needs_dask
def test_unreachable_scheduler_is_one_line_exit_1(tmp_path, capsys):
    from pmrac_mav.campaign.cluster import free_port

    p = small_spec(tmp_path)
    rc = main(["campaign", str(p), "--out", str(tmp_path / "o"), "--scheduler",
               f"tcp://127.0.0.1:{free_port()}", "--connect-timeout", "1"])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and len(err.splitlines()) == 1 and "cannot reach the Dask scheduler" in err
    assert not (tmp_path / "o").exists()                         # nothing written before connecting
    assert main(["campaign", str(p), "--out", str(tmp_path / "o2"), "--scheduler", "127.0.0.1"]) == 2


@needs_arrow
def test_growing_a_campaign_flies_only_the_new_flights(tmp_path, local_run, capsys):
    from pmrac_mav.campaign.store import read_results

    out = tmp_path / "out"
    p = small_spec(tmp_path, name="grow", draws=2, duration=2.0, controllers=("baseline",))
    assert main(["campaign", str(p), "--out", str(out), "--workers", "1", "--quiet"]) == 0
    first = read_results(out).to_pylist()
    p = small_spec(tmp_path, name="grow", draws=3, duration=2.0, controllers=("baseline", "unified"))
    assert main(["campaign", str(p), "--out", str(out), "--workers", "1", "--quiet", "--resume"]) == 0
    assert "4 to fly (2 already" in capsys.readouterr().err
    rows = read_results(out).to_pylist()
    assert len(rows) == 6 and [r for r in rows if r["controller"] == "baseline" and r["draw"] < 2] == first
    p.write_text(p.read_text().replace("seed = 11", "seed = 12"))          # other draws: not the same campaign
    assert main(["campaign", str(p), "--out", str(out), "--resume"]) == 2
    assert "holds a different campaign" in capsys.readouterr().err


def test_base_events_kept_or_replaced():
    from pmrac_mav.campaign.spec import flight_scenario

    keep = _spec(base_events="keep", params={"payload_kg": 0.3, "payload_time_s": 30.0})
    sc = flight_scenario(keep, draw(keep, 0))
    assert [(e.type, e.t_s) for e in sc.events] == [("wind", 10.0), ("rotor", 25.0), ("payload", 30.0)]
    assert flight_scenario(_spec(), draw(_spec(), 0)).events == ()
    with pytest.raises(ConfigError, match="duration_s: 20 s ends before event 1"):
        _spec(base_events="keep", duration_s=20.0)


@needs_arrow
@pytest.mark.slow
def test_campaign_bench_reports_its_figures(local_run):
    """One round of one draw, local pool only: every figure is there and finite (no thresholds here)."""
    from pmrac_mav.campaign.bench import format_bench, run_bench

    res = run_bench(draws=1, rounds=1, dask=False)
    assert res["flights"] == 3 and res["machine"]["loadavg_start"] and res["machine"]["loadavg_end"]
    for k in ("outside_kernel_ms", "outside_kernel_cpu_ms", "overhead_ms", "flight_ms"):
        assert 0 < res[k]["median"] <= res[k]["max"], k
    assert res["outside_kernel_cpu_ms"]["median"] < res["flight_ms"]["median"]
    lo = res["local"]
    assert lo["rows"] == 3 and 0 <= lo["scheduling_share"] < 1 and set(lo["idle"]) == {"lead_in", "between",
                                                                                         "tail", "unused"}
    assert res["persistence"]["streamed_rows_frac"]["local"] > 0
    assert {"local_efficiency", "outside_kernel_median_ms", "outside_kernel_cpu_median_ms",
            "scheduling_share_local"} <= set(res["targets"])
    text = format_bench(res)
    assert "persistence, local" in text and "targets:" in text
