"""The GSC corrects what the EPC predictor gets wrong (issue 11, DESIGN §3): unknown payloads
up to 0.5 kg and strength errors of ±30 % at targets across the range, batched and single."""

import numpy as np
import pytest

from armlab import params as P
from armlab.batch_control import run_batch
from armlab.metrics import trial_metrics
from armlab.trial import run_trial

DURATION_S = 40.0
STEADY_DEG = 0.3  # the steady-state error after 40 s must be within this
TARGETS_DEG = (30.0, 75.0, 120.0)
ERRORS = ({"model_error.payload_kg": 0.2}, {"model_error.payload_kg": 0.5},
          {"model_error.strength_pct": 30.0}, {"model_error.strength_pct": -30.0})
CASES = [(t, e) for t in TARGETS_DEG for e in ERRORS]
CONTROLLERS = ("epc-gsc", "fepc-freeze-gsc", "fepc-then-gsc")


def _values(target, error):
    return P.resolve({"target_deg": target, **error})


@pytest.fixture(scope="module")
def batched():
    """One batched 40 s run per controller over every case (and EPC alone, for reference)."""
    values = [_values(t, e) for t, e in CASES]
    return {c: run_batch(values, c, DURATION_S) for c in ("epc", *CONTROLLERS)}


def _steady(result):
    return np.array([m["steady_state_error_deg"] for m in result["metrics"]])


def test_epc_alone_is_far_off_in_every_case(batched):
    """What there is to correct: every model error leaves EPC more than 5° from the target."""
    assert np.all(np.abs(_steady(batched["epc"])) > 5.0)


@pytest.mark.parametrize("controller", ["epc-gsc", "fepc-freeze-gsc"])
def test_gsc_removes_the_model_error(batched, controller):
    result = batched[controller]
    assert not result["diverged"].any()
    steady = _steady(result)
    worst = CASES[int(np.argmax(np.abs(steady)))]
    assert np.all(np.abs(steady) <= STEADY_DEG), f"worst {steady[np.argmax(np.abs(steady))]:.3f}° at {worst}"
    assert all(m["settling_time_abs_s"] is not None for m in result["metrics"])  # within 0.5° and stays


@pytest.mark.xfail(strict=True, reason="Table 1's small band (Ki/Kp = 0.048/s) is slow, and scheme 2's live "
                   "FEPC reflex stiffens the joint against it: 0.27-0.38 deg left after 40 s, 0.11-0.17 "
                   "after 70 s (tools/gsc_model_error.py); the paper's gains are kept")
def test_scheme2_removes_the_model_error_within_40_s(batched):
    assert np.all(np.abs(_steady(batched["fepc-then-gsc"])) <= STEADY_DEG)


def test_scheme2_closes_in_on_the_target_in_every_case(batched):
    """What scheme 2 does achieve in 40 s: within 0.5° and still closing, nothing diverged."""
    result = batched["fepc-then-gsc"]
    assert not result["diverged"].any()
    err = np.abs(np.array([t for t, _ in CASES]) - result["angle_deg"])
    k20 = int(np.searchsorted(result["time"], 20.0))
    assert np.all(err[-1] < 0.5) and np.all(err[-1] < err[k20])
    assert all(m["settling_time_abs_s"] is not None for m in result["metrics"])


@pytest.mark.parametrize("controller, case", [
    ("epc-gsc", (75.0, {"model_error.payload_kg": 0.5})),
    ("fepc-freeze-gsc", (120.0, {"model_error.strength_pct": 30.0})),
    ("fepc-then-gsc", (30.0, {"model_error.strength_pct": -30.0})),
])
def test_a_single_trial_corrects_as_the_batch_does(batched, controller, case):
    """The scalar controllers, run alone, give the batch's trajectory; so the cases hold there too."""
    i = CASES.index(case)
    single = run_trial(_values(*case), controller, DURATION_S)
    assert np.max(np.abs(single.angle_deg - batched[controller]["angle_deg"][:, i])) < 1e-9
    m = trial_metrics(single)
    assert not single.diverged and abs(m["steady_state_error_deg"]) < 0.5
    assert single.column("ctrl.gate_open")[-1] == 1


def test_with_the_exact_model_epc_gsc_is_as_good_as_with_the_error_only_gate():
    """75°: overshoot ≤ 3 %, within 0.1° at 30 s, under the new gate as under the old one."""
    for mode in ("settle", "error"):
        tr = run_trial(P.resolve({"gsc.gate_mode": mode}), "epc-gsc", 30.0, record_every=10)
        m = trial_metrics(tr)
        assert m["overshoot_pct"] <= 3.0 and abs(75.0 - tr.final_angle_deg) <= 0.1, mode
