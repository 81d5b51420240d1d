"""The default step agrees with its own fine-step limit: whole trajectories, not one metric.

The old scheme (fiber advanced with the start-of-step musculotendon length) passed every
single-point test while its trajectories sat 6° (arm26) to 30° (the less damped plant) off
the fine-step run; these tests compare every 1 ms row.
"""

import json
import math

import numpy as np
import pytest

from armlab import params as P
from armlab.cli import main
from armlab.convergence import (MAX_ANGLE_DIFF_DEG, MAX_OVERSHOOT_DIFF_PP, MAX_TIME_DIFF_FRACTION,
                                compare_to_fine_step)
from armlab.metrics import trial_metrics
from armlab.plant import ModelError
from armlab.presets import preset_values
from armlab.sim import ArmSim
from armlab.trial import run_trial

FINE_DT = 5e-5  # 20x below the model's 1 ms


def _pair(preset, controller, duration):
    values = P.resolve(preset_values(preset))
    return run_trial(values, controller, duration), run_trial(values, controller, duration, physics_dt=FINE_DT)


@pytest.mark.parametrize("preset,controller", [
    ("arm26", "epc"),  # slow: overdamped by the muscles' force-velocity damping
    ("arm26", "fepc"),
    ("fig6", "epc"),  # fast: the less damped plant without friction, EPC swings twice
    ("fig11", "fepc"),
])
def test_trajectory_agrees_with_the_fine_step_run(preset, controller):
    coarse, fine = _pair(preset, controller, 3.0)
    assert not coarse.diverged and not fine.diverged
    assert np.allclose(coarse.time, fine.time, rtol=0, atol=1e-9)  # both recorded every 1 ms
    assert np.abs(coarse.angle_deg - fine.angle_deg).max() < MAX_ANGLE_DIFF_DEG
    for name in ("tendon_force.flexor", "tendon_force.extensor"):  # the muscles too, not only the angle
        scale = np.abs(fine.column(name)).max()
        assert np.abs(coarse.column(name) - fine.column(name)).max() < 0.02 * scale
    m, f = trial_metrics(coarse), trial_metrics(fine)
    assert abs(m["overshoot_pct"] - f["overshoot_pct"]) <= MAX_OVERSHOOT_DIFF_PP
    for key in ("rise_time_s", "settling_time_s"):
        assert (m[key] is None) == (f[key] is None)
        if f[key] is not None:
            assert abs(m[key] - f[key]) <= MAX_TIME_DIFF_FRACTION * f[key]


def test_the_less_damped_plant_really_swings_at_the_fine_step():
    """The figure plants are judged at converged numerics: EPC's swing is not an artefact."""
    coarse, fine = _pair("fig6", "epc", 3.0)
    for t in (coarse, fine):
        m = trial_metrics(t)
        assert m["overshoot_pct"] > 10.0 and m["oscillations"] >= 2


def test_batch_convergence_check_agrees_and_reports():
    values = P.resolve(preset_values("fig11"))
    (row,) = compare_to_fine_step([("fig11", values)], "epc", 2.0)
    assert row.fine_dt_ms == pytest.approx(0.05) and row.physics_dt_ms == pytest.approx(1.0)
    assert row.failures() == [] and row.max_angle_diff_deg < MAX_ANGLE_DIFF_DEG
    # the batch engine's coarse run is the single arm's, to rounding
    single = trial_metrics(run_trial(values, "epc", 2.0))
    assert row.metrics["overshoot_pct"] == pytest.approx(single["overshoot_pct"], abs=1e-6)


def test_controller_keeps_its_1khz_period_with_physics_substeps():
    values = P.resolve({"constant.flexor": 0.3})
    sim = ArmSim(P.resolve({}), physics_dt=2.5e-4)
    assert sim.substeps == 4 and sim.dt == pytest.approx(1e-3)
    trial = run_trial(values, "constant", 0.2, sim=sim)
    assert np.allclose(np.diff(trial.time), 1e-3)
    assert len(trial.time) == 201


def test_a_timestep_that_does_not_divide_1ms_is_refused_in_one_line():
    with pytest.raises(ModelError) as exc:
        ArmSim(P.resolve({}), physics_dt=3e-4)
    assert "must divide" in str(exc.value) and "\n" not in str(exc.value)


def test_cli_converge_prints_a_table_and_json(capsys):
    args = ["converge", "--preset", "arm26", "--controller", "epc", "--duration", "1"]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "| arm26 | epc |" in out and "1 of 1 runs converged" in out
    assert main(args + ["--json"]) == 0
    (row,) = json.loads(capsys.readouterr().out)
    assert row["failures"] == [] and math.isfinite(row["max_angle_diff_deg"])
