"""armlab against OpenSim 4.6 (``armlab validate``): geometry, the start state and one case.

Skips without the ``[validate]`` extra (opensim), except under CI, where that is a failure:
.ci/run installs ``.[test]``, which includes it.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from armlab import params as P
from armlab.cli import main
from armlab.plant import plant_values
from armlab.validate import case_by_name, geometry_check, run_case

# Issue 10, criterion 1: a run agrees with its dt -> 0 limit to 0.5 deg at every instant.
# OpenSim's error-controlled integration (accuracy 1e-9) is that limit: tightening it to 1e-11
# moves the angle by 2e-6 deg.
ANGLE_DEG = 0.5
# The tendon-force counterpart of 0.5 deg on this arm: the force error of a run follows its angle
# error at about 1.5 N per degree (at 1 ms and at 0.05 ms alike), so 0.5 deg is ~0.75 N.
FORCE_N = 1.0
CASE, DURATION_S = "constant-0", 1.0  # the largest difference of this case falls in its first second


ROOT = Path(__file__).resolve().parent.parent


def _need_opensim():
    try:
        import opensim  # noqa: F401
    except ImportError as exc:
        reason = f"opensim is not installed (pip install -e '.[validate]'): {exc}"
        if os.environ.get("CI"):
            pytest.fail(f"{reason} (required when CI is set)")
        pytest.skip(reason)


@pytest.fixture(scope="module")
def case():
    _need_opensim()
    return run_case(case_by_name(CASE), DURATION_S)


def test_geometry_and_body_match_mujoco_at_every_angle():
    _need_opensim()
    # Both sides compute the same tangent-arc-tangent path, gravity torque and joint inertia in
    # closed form (measured: 6e-17 m, 2e-15 N m, 6e-17 kg m^2), so anything above rounding is a
    # modelling difference; 1e-9 is far above rounding and far below anything the dynamics feel.
    inertia = {}
    for payload in (0.0, 1.0):
        g = geometry_check(plant_values(P.resolve({"payload_kg": payload, "friction_loss": 0.0})))
        assert len(g["rows"]) == 27 and g["rows"][-1]["angle_deg"] == 130
        assert g["max_length_diff_m"] < 1e-9
        assert g["max_moment_arm_diff_m"] < 1e-9
        assert g["max_gravity_torque_diff_Nm"] < 1e-9
        assert g["max_inertia_diff_kgm2"] < 1e-9
        # not a vacuous match: the lengths change over the range, the moment arms are 2 cm, and
        # gravity pulls hardest with the forearm horizontal
        flexor = [r["length_m.flexor"] for r in g["rows"]]
        assert flexor[0] - flexor[-1] > 0.04
        assert all(abs(r["moment_arm_m.flexor"] - 0.02) < 1e-9 for r in g["rows"])
        torque = [r["gravity_torque_Nm"] for r in g["rows"]]
        assert max(torque) == torque[18] > 0  # 90 deg
        inertia[payload] = g["inertia_kgm2"]
    # a 1 kg payload 33 cm from the joint is in OpenSim's body too (it matched above)
    assert inertia[1.0] - inertia[0.0] > 0.1


def test_both_start_from_the_same_static_equilibrium(case):
    # OpenSim's equilibrateMuscles against armlab's brentq solve (measured 1e-11 m, 1e-6 N);
    # bounds at the solvers' tolerances, three orders below the dynamics differences
    assert case["start"]["activation"] == {"flexor": 0.01, "extensor": 0.01}
    assert case["start"]["fiber_length_diff_m"] < 1e-8
    assert case["start"]["tendon_force_diff_N"] < 1e-3


def test_armlab_at_a_fine_step_tracks_opensim(case):
    fine, default = case["armlab_fine"], case["armlab"]
    assert fine["dt_s"] < default["dt_s"]
    assert not fine["diverged"]
    assert fine["angle_range_deg"][1] > 30  # the arm moved: the comparison is not of two rests
    assert fine["max_angle_diff_deg"] < ANGLE_DEG
    assert max(fine["max_tendon_force_diff_N"].values()) < FORCE_N
    # converging: the finer step is the closer one
    assert fine["max_angle_diff_deg"] < default["max_angle_diff_deg"]


def test_armlab_at_the_default_step_tracks_opensim(case):
    default = case["armlab"]
    assert default["dt_s"] == pytest.approx(1e-3)
    assert default["max_angle_diff_deg"] < ANGLE_DEG
    assert max(default["max_tendon_force_diff_N"].values()) < FORCE_N


def test_cli_prints_one_json_document(capfd):
    _need_opensim()
    # capfd, not redirect_stdout: OpenSim's log writes to file descriptor 1 from C++
    rc = main(["validate", "--json", "--case", "epc-fig6", "--duration", "0.05", "--fine-dt", "0"])
    out = capfd.readouterr().out
    assert rc == 0
    doc = json.loads(out)  # fails on any stray line around the document
    assert doc["integrator"]["accuracy"] <= 1e-9
    assert "frictionloss" in doc["note"]
    (c,) = doc["cases"]
    assert c["case"] == "epc-fig6" and "armlab_fine" not in c
    # EPC's step (a*, a_ant) was replayed in OpenSim: a* balances the payload on top of arm26 at 75 deg
    assert c["excitation"]["extensor"] == pytest.approx(0.1) and c["excitation"]["flexor"] > 0.3
    assert np.isfinite(c["armlab"]["max_angle_diff_deg"])


def test_cli_report_is_not_buried_in_opensim_log(tmp_path):
    _need_opensim()
    # a fresh process: OpenSim's log level and file sink are global, and other tests change them
    run = subprocess.run([sys.executable, "-m", "armlab.cli", "validate", "--case", "constant-0",
                          "--duration", "0.05", "--fine-dt", "0"],
                         cwd=tmp_path, capture_output=True, text=True, timeout=120,
                         env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert run.returncode == 0, run.stderr
    assert "[info]" not in run.stdout  # at OpenSim's default level the Manager logs a block per integrate()
    assert "constant-0" in run.stdout and "largest |difference|" in run.stdout
    assert list(tmp_path.iterdir()) == []  # no opensim.log left in the working directory


def test_cli_refuses_an_unknown_case(capsys):
    assert main(["validate", "--case", "nope"]) == 2
    assert "unknown case 'nope'" in capsys.readouterr().err
