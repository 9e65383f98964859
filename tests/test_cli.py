"""The command line: JSON schema of `sim`, one-line errors, compare, log and plot round trip."""

import json
import subprocess
import sys

import pytest

from pmrac_mav.cli import main

JSON_KEYS = {
    "scenario", "controller", "duration_s", "wall_s", "crashed", "pos_err_peak_m", "pos_err_rms_m",
    "pos_err_peak_ned_m", "post_event_peak_m", "settle_s", "lambda_true_final", "lambda_hat_final",
    "theta_d_pos_hat_final_n", "motor_saturation_frac",
}


def test_sim_json_has_the_interface_keys(capsys):
    assert main(["sim", "configs/scenarios/hover.toml", "--controller", "baseline", "--json",
                 "--duration", "5"]) == 0
    j = json.loads(capsys.readouterr().out)
    assert JSON_KEYS <= set(j)
    assert j["crashed"] is False
    assert j["controller"] == "baseline" and j["lambda_hat_final"] is None
    assert len(j["pos_err_peak_ned_m"]) == 3 and len(j["lambda_true_final"]) == 4


def test_sim_adaptive_json_reports_estimates(capsys):
    assert main(["sim", "configs/scenarios/thesis_rotor3_severe.toml", "--json", "--duration", "15"]) == 0
    j = json.loads(capsys.readouterr().out)
    assert j["controller"] == "hierarchical"
    assert len(j["lambda_hat_final"]) == 4 and len(j["theta_d_pos_hat_final_n"]) == 3
    assert j["post_event_peak_m"] is not None


def test_human_summary(capsys):
    assert main(["sim", "configs/scenarios/hover.toml", "--duration", "2"]) == 0
    out = capsys.readouterr().out
    assert "position error peak" in out and "crashed" in out


@pytest.mark.parametrize("body,needle", [
    ('duration_s = 10\nvehicle = "../../configs/vehicles/px4_sih_quadx.toml"\nbogus = 1\n', "bogus"),
    ('duration_s = -1\nvehicle = "VEH"\n[reference]\nkind = "hover"\nposition_ned_m = [0, 0, -2]\n',
     "duration_s"),
    ('duration_s = 10\nvehicle = "VEH"\n[initial]\nposition_ned_m = [0, 0, -2]\n[reference]\nkind = "hover"\n'
     'position_ned_m = [0, 0, -2]\n[[events]]\nt_s = 1\ntype = "rotor"\nmotor = 5\nefficiency = 0.5\n',
     "events[0].motor"),
    ("duration_s = [\n", "malformed TOML"),
])
def test_malformed_scenario_is_one_line_error(tmp_path, capsys, body, needle):
    veh = (tmp_path / "v.toml")
    veh.write_text(open("configs/vehicles/px4_sih_quadx.toml").read())
    f = tmp_path / "bad.toml"
    f.write_text(body.replace("VEH", str(veh)))
    assert main(["sim", str(f), "--json"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0
    assert str(f) in err and needle in err
    assert "Traceback" not in err


def test_malformed_vehicle_names_file_key_and_range(tmp_path, capsys):
    veh = tmp_path / "v.toml"
    veh.write_text(open("configs/vehicles/px4_sih_quadx.toml").read().replace("mass_kg = 1.0", "mass_kg = 500.0"))
    sc = tmp_path / "s.toml"
    sc.write_text(f'duration_s = 5\nvehicle = "{veh}"\n[initial]\nposition_ned_m = [0, 0, -2]\n'
                  '[reference]\nkind = "hover"\nposition_ned_m = [0, 0, -2]\n')
    assert main(["sim", str(sc)]) == 2
    err = capsys.readouterr().err
    assert "mass_kg" in err and "[0.05, 100] kg" in err and str(veh) in err


def test_missing_file_is_an_error(capsys):
    assert main(["sim", "no/such/file.toml"]) == 2
    assert "no such file" in capsys.readouterr().err


def test_compare_table_and_plots(tmp_path, capsys):
    assert main(["compare", "configs/scenarios/thesis_rotor3_severe.toml", "--duration", "14",
                 "--adaptive", "hierarchical", "--plot", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "hierarchical/baseline" in out and "post_event_peak_m" in out
    pngs = sorted(p.name for p in tmp_path.glob("*.png"))
    assert pngs == ["thesis_rotor3_severe_lambda.png", "thesis_rotor3_severe_position.png",
                    "thesis_rotor3_severe_theta_d_pos.png", "thesis_rotor3_severe_thrust.png"]


@pytest.mark.parametrize("suffix", [".csv", ".npz"])
def test_log_round_trip_and_plot(tmp_path, capsys, suffix):
    log = tmp_path / f"flight{suffix}"
    assert main(["sim", "configs/scenarios/thesis_rotor3_severe.toml", "--duration", "12",
                 "--log", str(log)]) == 0
    from pmrac_mav.sim.log import LOG_COLUMNS, FlightLog

    back = FlightLog.load(log)
    assert back.columns == tuple(c for c, _ in LOG_COLUMNS)
    assert back.meta["controller"] == "hierarchical"
    assert back.t[-1] == pytest.approx(12.0)
    capsys.readouterr()
    assert main(["plot", str(log), "-o", str(tmp_path / "figs")]) == 0
    assert len(list((tmp_path / "figs").glob("*.png"))) == 4


def test_plot_rejects_a_file_that_is_not_a_log(tmp_path, capsys):
    f = tmp_path / "x.csv"
    f.write_text("a,b\n1,2\n")
    assert main(["plot", str(f), "-o", str(tmp_path)]) == 2
    assert "not a pmrac-mav flight log" in capsys.readouterr().err


def test_console_script_help():
    out = subprocess.run([sys.executable, "-m", "pmrac_mav.cli", "sim", "--help"], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0 and "--controller" in out.stdout


@pytest.mark.parametrize("extra,needle", [
    (["--duration", "-5"], "duration must be > 0"),
    (["--duration", "nan"], "duration must be > 0"),
    (["--seed", "-1"], "--seed must be >= 0"),
    (["--log", "/proc/no/such/dir/x.csv"], "cannot write"),
    (["--log", "flight.txt"], "must end in .csv, .npz or .ulg"),
    (["--plot", "/proc/no/such/dir"], "cannot write"),
])
def test_bad_arguments_are_one_line_errors_before_flying(capsys, extra, needle):
    assert main(["sim", "configs/scenarios/hover.toml", *extra]) == 2
    err = capsys.readouterr().err
    assert needle in err and err.count("\n") == 1 and "Traceback" not in err


def test_step_scenario_reports_its_step_response(capsys):
    assert main(["sim", "configs/scenarios/step_north.toml", "--controller", "baseline", "--json"]) == 0
    sr = json.loads(capsys.readouterr().out)["step_response"]
    assert sr["axis"] == "N"
    assert 0.0 <= sr["overshoot_frac"] <= 0.10 and 0.0 < sr["settle_2pct_s"] <= 3.0


@pytest.mark.parametrize("args,needle", [
    (["inject", "motor", "5", "--efficiency", "0.5"], "motor must be 1..4"),
    (["inject", "motor", "1", "--efficiency", "2"], "--efficiency must be in [0, 1]"),
    (["inject", "wind", "--speed", "-3", "--from", "270"], "--speed must be in"),
    (["inject", "wind", "--speed", "3", "--from", "nan"], "--from must be in"),
])
def test_inject_refuses_bad_values_before_connecting(capsys, args, needle):
    assert main(args) == 2  # no vehicle is listening: the value check must come first
    err = capsys.readouterr().err
    assert needle in err and err.count("\n") == 1


# ------------------------------------------------------------ packaging-facing behaviour
def _cli(*args, cwd=None, **kw):
    return subprocess.run([sys.executable, "-m", "pmrac_mav.cli", *args], capture_output=True, text=True,
                          timeout=300, cwd=cwd, **kw)


def test_version():
    from pmrac_mav import __version__

    r = _cli("--version")
    assert r.returncode == 0 and r.stdout.strip() == f"pmrac-mav {__version__}"
    assert __version__ and __version__[0].isdigit()


def test_bundled_scenario_by_name_from_any_directory(tmp_path):
    """`sim hover` from an empty directory finds the bundled scenario; the repo-style path too."""
    r = _cli("sim", "hover", "--duration", "0.5", "--json", "-q", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["scenario"] == "hover" and r.stderr == ""
    r = _cli("sim", "configs/scenarios/hover.toml", "--duration", "0.5", "--json", "-q", cwd=tmp_path)
    assert r.returncode == 0, r.stderr


def test_unknown_name_lists_the_bundled_scenarios(capsys):
    assert main(["sim", "hoover"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no such file" in err and "hover" in err and "thesis_rotor3_wind" in err


def test_config_search_path(tmp_path, monkeypatch, capsys):
    """$PMRAC_MAV_CONFIG/scenarios/NAME.toml is found by name, before the bundled file of that name."""
    from pmrac_mav.resources import find_scenario

    d = tmp_path / "cfg" / "scenarios"
    d.mkdir(parents=True)
    text = open("configs/scenarios/hover.toml").read().replace('name = "hover"', 'name = "my_hover"')
    (d / "hover.toml").write_text(text.replace("../vehicles/px4_sih_quadx.toml", "px4_sih_quadx"))
    monkeypatch.setenv("PMRAC_MAV_CONFIG", str(tmp_path / "cfg"))
    assert find_scenario("hover") == (d / "hover.toml").resolve()
    assert main(["sim", "hover", "--duration", "0.2", "--json", "-q"]) == 0
    assert json.loads(capsys.readouterr().out)["scenario"] == "my_hover"  # its vehicle found by name


def test_deeply_nested_toml_is_one_line_error(tmp_path, capsys):
    f = tmp_path / "deep.toml"
    f.write_text("a = " + "[" * 5000 + "]" * 5000 + "\n")
    assert main(["sim", str(f)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "nested too deeply" in err


def test_broken_pipe_is_quiet():
    """`pmrac-mav ... | head -1`: no '[Errno 32] Broken pipe', no traceback."""
    p = subprocess.Popen([sys.executable, "-m", "pmrac_mav.cli", "compare", "hover", "--duration", "0.3", "-q"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    p.stdout.close()  # the reader is gone before anything is written
    err = p.stderr.read().decode()
    assert p.wait(timeout=300) == 0
    assert "Broken pipe" not in err and "Traceback" not in err


def test_compare_progress_lines(capsys):
    assert main(["compare", "hover", "--duration", "0.5", "--adaptive", "hierarchical"]) == 0
    err = capsys.readouterr().err.splitlines()
    runs = [line for line in err if "] " in line and "simulated in" in line]
    assert len(runs) == 2 and "[1/2] baseline" in runs[0] and "x real time" in runs[1]


def test_kernel_cache_key_covers_every_source(tmp_path):
    """Editing a module without kernels (core/layout.py: offsets the kernels read) changes the cache dir."""
    import shutil

    from pmrac_mav import jit

    root = tmp_path / "src"
    for pkg in ("pmrac_mav", "sitl"):
        shutil.copytree(jit._source_root() / pkg, root / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    layout = root / "pmrac_mav" / "core" / "layout.py"
    assert b"@kernel" not in layout.read_bytes()
    before = jit.cache_dir(root)
    layout.write_text(layout.read_text() + "\n# edited\n")
    after = jit.cache_dir(root)
    assert before != after and before.parent == after.parent
    assert jit.source_hash(root) == jit.source_hash(root)  # deterministic


def test_figure_helpers_truth_marks_and_legends(tmp_path):
    """True disturbance (wind drag + payload weight), event labels, companion state marks."""
    import numpy as np

    from pmrac_mav.config.scenario import load_scenario
    from pmrac_mav.sim.log import COLUMN_NAMES, FlightLog
    from pmrac_mav.sim.plot import _line, disturbance_truth, event_marks, log_marks

    n = 5
    data = np.zeros((n, len(COLUMN_NAMES)))
    log = FlightLog(data, {"drag_lin_n_s_m": "0.5 0.5 1", "payload_kg": "0.2:0.3"})
    log.data[:, log._idx["t_s"]] = np.arange(n) * 0.1
    log.data[:, log._idx["wind_e"]] = 4.0
    log.data[:, log._idx["yaw"]] = 0.7  # yaw does not change a horizontal force with equal x/y drag
    f = disturbance_truth(log)
    np.testing.assert_allclose(f[:, :2], [[0.0, 2.0]] * n, atol=1e-12)
    np.testing.assert_allclose(f[:, 2], [0, 0, 0.3 * 9.80665, 0.3 * 9.80665, 0.3 * 9.80665])
    marks = event_marks(load_scenario("thesis_all_wind").events)
    assert marks == [(10.0, "wind 5 m/s"), (25.0, "rotors 1,2,3,4 λ=0.8")]
    comp = FlightLog(np.array([[0, 0, 0], [1, 1, 0], [2, 1, 1], [3, 0, 1]], float), {},
                     ["t_s", "armed", "safety_hold"])
    assert log_marks(comp) == [(1.0, "armed"), (2.0, "safety hold"), (3.0, "disarmed")]
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots()
    assert not _line(ax, [0, 1], [np.nan, np.nan], label="empty")
    assert ax.get_legend_handles_labels()[1] == []
    plt.close(fig)
