"""The batch engine: many arms together agree with single runs of the same trials."""

import math

import numpy as np
import pytest

from armlab import params as P
from armlab.batch import BatchSim
from armlab.batch_control import run_batch
from armlab.metrics import trial_metrics
from armlab.sim import ArmSim
from armlab.trial import run_trial


def _varied_values():
    """Arms that differ in plant and muscle parameters, so nothing is shared by accident."""
    out = []
    for i, (fric, payload, f0, vmax, penn) in enumerate([
        (0.1, 0.0, 987.26, 10.0, 0.0), (0.0, 0.5, 900.0, 14.0, 5.0),
        (0.3, 1.0, 1200.0, 8.0, 0.0), (0.05, 0.2, 987.26, 20.0, 10.0),
    ]):
        out.append(P.resolve({
            "friction_loss": fric, "payload_kg": payload, "flexor.max_isometric_force": f0,
            "flexor.max_contraction_velocity": vmax, "flexor.pennation_angle_deg": penn,
            "initial_deg": 20.0 + 10 * i, "antagonist_activation": 0.05 + 0.05 * i,
        }))
    return out


def test_batched_and_single_steps_agree_in_every_state():
    values = _varied_values()
    u = np.array([[0.25, 0.1], [0.3, 0.2], [0.5, 0.1], [0.2, 0.15]])
    batch = BatchSim(values)
    batch.reset([v["initial_deg"] for v in values], u)
    singles = [ArmSim(v) for v in values]
    for s, v, ui in zip(singles, values, u):
        s.reset(v["initial_deg"], tuple(ui))
    for k in range(1500):
        uk = u * (1.0 + 0.3 * math.sin(k / 100))  # excitations that keep changing
        batch.step(uk)
        for s, ui in zip(singles, uk):
            s.step(*ui)
    for i, s in enumerate(singles):
        assert batch.angle[i] == pytest.approx(s.angle, abs=1e-9)
        assert batch.velocity[i] == pytest.approx(float(s.data.qvel[0]), abs=1e-9)
        assert batch.act[i] == pytest.approx(s.act, abs=1e-9)
        assert batch.lm[i] == pytest.approx(s.lm, abs=1e-9)
        snap = s.snapshot()
        assert batch.eval[0][i] == pytest.approx(snap.tendon_force, abs=1e-7)
        assert batch.eval[1][i] == pytest.approx(snap.fiber_velocity, abs=1e-9)


@pytest.mark.parametrize("controller", ["constant", "epc", "fepc", "epc-gsc"])
def test_batched_trials_agree_with_run_trial(controller):
    values = _varied_values()[:3]
    result = run_batch(values, controller, 1.5)
    for i, v in enumerate(values):
        single = run_trial(v, controller, 1.5)
        assert np.max(np.abs(result["angle_deg"][:, i] - single.angle_deg)) < 1e-9
        m = trial_metrics(single)
        for key, value in result["metrics"][i].items():
            if value is None or isinstance(value, bool):
                assert m[key] == value, key
            else:
                assert value == pytest.approx(m[key], abs=1e-9), key


def test_one_diverging_arm_leaves_the_others_running():
    values = [P.defaults()] * 3
    batch = BatchSim(values)
    batch.reset([75.0] * 3, np.tile([0.25, 0.1], (3, 1)))
    ref = ArmSim(values[0])
    ref.reset(75.0, (0.25, 0.1))
    for k in range(300):
        if k == 100:
            batch.datas[1].qvel[0] = np.nan
        batch.step(np.tile([0.25, 0.1], (3, 1)))
        ref.step(0.25, 0.1)
    assert batch.diverged.tolist() == [False, True, False]
    assert "arm 1 diverged" in batch.message[1]
    assert batch.angle[0] == pytest.approx(ref.angle, abs=1e-12)
    assert batch.angle[2] == pytest.approx(ref.angle, abs=1e-12)


def test_vectorised_muscle_math_equals_the_scalar_one():
    """Random states, the pennation cap and slack tendons included, for both muscles."""
    from armlab.batch import BatchMuscles
    from armlab.plant import muscle_models

    rng = np.random.default_rng(11)
    values = _varied_values()
    models = [muscle_models(v) for v in values]
    batch = BatchMuscles(models)
    for _ in range(50):
        a = rng.uniform(0.01, 1.0, (len(values), 2))
        frac = rng.uniform(0.0, 1.0, (len(values), 2))
        lm = np.array([[m.min_fiber_length + f * (1.7 * m.l0 - m.min_fiber_length)
                        for m, f in zip(pair, fr)] for pair, fr in zip(models, frac)])
        lmt = lm + np.array([[m.ls for m in pair] for pair in models]) * rng.uniform(0.9, 1.06, lm.shape)
        got = batch.evaluate(a, lm, lmt)
        for i, pair in enumerate(models):
            for j, m in enumerate(pair):
                want = m.evaluate(a[i, j], lm[i, j], lmt[i, j])
                for k in range(5):
                    assert got[k][i, j] == pytest.approx(want[k], rel=1e-11, abs=1e-12), (k, i, j)


def test_a_diverging_trial_has_the_same_metrics_batched_and_single():
    v = P.resolve({"flexor.max_isometric_force": 5000.0, "constant.flexor": 1.0, "constant.extensor": 0.0})
    single = run_trial(v, "constant", 1.0)
    assert single.diverged
    result = run_batch([v, P.resolve({})], "constant", 1.0)
    assert result["diverged"].tolist() == [True, False]
    m = trial_metrics(single)
    for key, value in result["metrics"][0].items():
        if value is None or isinstance(value, bool):
            assert m[key] == value, key
        else:
            assert value == pytest.approx(m[key], abs=1e-9), key
