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
                    "thesis_rotor3_severe_theta_d_pos.png"]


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
    (["--log", "flight.txt"], "must end in .csv or .npz"),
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
