"""``armlab params / run / bench``: derived from the declarations, one-line errors, exit code 2."""

import csv
import json
import shutil
import subprocess
import sys

import pytest

from armlab import params as P
from armlab.cli import main
from armlab.sim import Snapshot

REQUIRED = [
    "target_deg", "initial_deg", "antagonist_activation", "friction_loss", "payload_kg",
    "tau_act_s", "tau_deact_s",
] + [f"{m}.{n}" for m in ("flexor", "extensor") for n in (
    "max_isometric_force", "optimal_fiber_length", "tendon_slack_length", "pennation_angle_deg",
    "max_contraction_velocity", "tendon_strain_at_max_force")]


def test_params_table_lists_every_declaration(capsys):
    assert main(["params"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].split()[:4] == ["name", "unit", "default", "range"]
    names = [line.split()[0] for line in out[1:]]
    assert names == [p.name for p in P.PARAMS]
    assert set(REQUIRED) <= set(names)
    row = next(line for line in out if line.startswith("extensor.pennation_angle_deg "))
    assert "deg" in row and "11.99" in row and "[0, 60]" in row


@pytest.mark.parametrize("bad, expect", [
    (["--set", "nope=1"], "unknown parameter 'nope'"),
    (["--set", "target_deg=500"], "target_deg=500 is outside the allowed range [0, 130] deg"),
    (["--set", "flexor.max_isometric_force=-3"], "flexor.max_isometric_force=-3 is outside the allowed range [0, 5000] N"),
    (["--set", "target_deg"], "malformed --set 'target_deg'"),
    (["--set", "target_deg=abc"], "target_deg: 'abc' is not a number; allowed [0, 130] deg"),
    (["--set", "payload_kg=nan"], "payload_kg=nan is outside the allowed range"),
    (["--model", "/no/such/model.xml"], "model file not found: /no/such/model.xml"),
    (["--controller", "pid9000"], "unknown controller 'pid9000'"),
])
def test_bad_input_fails_with_one_line_and_exit_2(capsys, bad, expect):
    assert main(["run", "--duration", "0.1", *bad]) == 2
    err = capsys.readouterr().err
    assert expect in err
    assert err.count("\n") == 1


def test_run_json_and_csv(tmp_path, capsys):
    path = tmp_path / "trace.csv"
    argv = ["run", "--controller", "constant", "--duration", "0.5", "--set", "constant.flexor=0.3",
            "--csv", str(path), "--every", "10", "--json"]
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["controller"] == "constant"
    assert out["parameters"]["constant.flexor"] == 0.3
    assert out["parameters"]["target_deg"] == 75.0
    assert out["diverged"] is False and out["message"] == ""
    with open(path) as fh:
        rows = list(csv.reader(fh))
    assert rows[0][: len(Snapshot.columns())] == Snapshot.columns()
    assert len(rows) == 1 + 51  # t = 0 and every 10th of 500 steps
    assert float(rows[-1][0]) == pytest.approx(0.5)
    assert float(rows[-1][rows[0].index("angle")]) == pytest.approx(
        out["final_angle_deg"] * 3.141592653589793 / 180, rel=1e-9)


def test_diverged_run_is_reported_not_raised(capsys, monkeypatch):
    import armlab.sim as sim_module

    monkeypatch.setattr(sim_module, "RANGE_MARGIN_RAD", -1.0)  # any pose counts as out of range
    assert main(["run", "--duration", "0.2", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["diverged"] is True and "left its range" in out["message"]


def test_bench_json_keys(capsys):
    assert main(["bench", "--steps", "300", "--rounds", "1", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert {"native_us", "armlab_us", "ratio", "armlab_ms_per_sim_s", "native_ms_per_sim_s"} <= set(out)
    assert out["ratio"] == pytest.approx(out["armlab_us"] / out["native_us"], rel=1e-2)
    # one step is one 1 ms control period, so a simulated second is 1000 of them
    assert out["armlab_ms_per_sim_s"] == pytest.approx(out["armlab_us"], rel=1e-3)
    assert out["substeps"] == 1 and out["physics_dt_ms"] == pytest.approx(1.0)


def test_bench_batch_reports_every_size_beside_the_native_floor(capsys):
    assert main(["bench", "--batch", "2", "4", "--steps", "200", "--rounds", "1", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out["batch"]) == {"2", "4"} and out["largest"] == 4
    for entry in (*out["batch"].values(), out["mujoco_only"], out["controlled"]):
        assert entry["per_arm_us"] > 0
        assert entry["ratio"] == pytest.approx(entry["per_arm_us"] / out["native_us"], rel=1e-2)
    assert out["controlled"]["controller"] == "fepc"


@pytest.mark.parametrize("size", ["0", "-3", "many"])
def test_bench_batch_refuses_a_size_that_is_no_arm_count(size, capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["bench", "--batch", size])
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "--batch" in err and size in err


def test_console_script_runs():
    exe = shutil.which("armlab")
    cmd = [exe] if exe else [sys.executable, "-m", "armlab.cli"]
    done = subprocess.run([*cmd, "run", "--duration", "0.2", "--set", "target_deg=999"],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2
    assert done.stderr.strip() == "armlab: target_deg=999 is outside the allowed range [0, 130] deg"


def test_preset_brings_its_controller_unless_one_is_given(capsys):
    assert main(["run", "--preset", "fig11", "--duration", "0.2", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["controller"] == "fepc"
    assert main(["run", "--preset", "fig11", "--controller", "epc", "--duration", "0.2", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["controller"] == "epc"
    assert main(["run", "--preset", "fig99", "--duration", "0.2"]) == 2
    assert "fig99" in capsys.readouterr().err
