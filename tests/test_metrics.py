"""Step-response metrics on synthetic curves whose answers are known in closed form."""

import json
import math

import numpy as np
import pytest

from armlab import params as P
from armlab.metrics import KEYS, count_oscillations, step_info, trial_metrics

DT = 1e-3
T = np.arange(0.0, 6.0 + DT / 2, DT)


def first_order(initial, target, tau):
    return initial + (target - initial) * (1.0 - np.exp(-T / tau))


def test_first_order_step_has_textbook_times():
    tau = 0.3
    info = step_info(T, first_order(10.0, 70.0, tau), 70.0, 10.0)
    assert set(info) == set(KEYS)
    assert info["rise_time_s"] == pytest.approx(tau * math.log(9.0), abs=2 * DT)
    assert info["settling_time_s"] == pytest.approx(tau * math.log(50.0), abs=2 * DT)
    assert info["settling_time_abs_s"] == pytest.approx(tau * math.log(60.0 / 0.5), abs=2 * DT)
    assert info["overshoot_pct"] == 0.0
    assert info["oscillations"] == 0
    assert info["steady_state_error_deg"] == pytest.approx(0.0, abs=1e-4)
    assert info["final_angle_deg"] == pytest.approx(70.0, abs=1e-4)


def test_downward_step_mirrors_upward_step():
    up = step_info(T, first_order(10.0, 70.0, 0.3), 70.0, 10.0)
    down = step_info(T, first_order(70.0, 10.0, 0.3), 10.0, 70.0)
    for k in ("rise_time_s", "settling_time_s", "settling_time_abs_s", "overshoot_pct", "oscillations"):
        assert down[k] == pytest.approx(up[k], abs=1e-9)


def test_underdamped_second_order_overshoot_and_sign_changes():
    zeta, wn, q0, q1 = 0.3, 8.0, 0.0, 75.0
    wd = wn * math.sqrt(1 - zeta**2)
    step = q1 - q0
    env = np.exp(-zeta * wn * T)
    y = q0 + step * (1 - env * (np.cos(wd * T) + zeta / math.sqrt(1 - zeta**2) * np.sin(wd * T)))
    info = step_info(T, y, q1, q0)

    expected_os = 100 * math.exp(-math.pi * zeta / math.sqrt(1 - zeta**2))
    assert info["overshoot_pct"] == pytest.approx(expected_os, rel=1e-4)
    # |e| peaks at t_k = kπ/ωd with size step·exp(−ζωn·t_k), alternating in sign from k = 0.
    peaks = [k for k in range(100) if step * math.exp(-zeta * wn * k * math.pi / wd) > 0.05]
    assert info["oscillations"] == len(peaks) - 1
    # 2% band: entered after the last peak outside it, before the envelope falls inside it.
    band = 0.02 * step
    last_out = max(k for k in range(100) if step * math.exp(-zeta * wn * k * math.pi / wd) > band)
    t_env = math.log(step / (band * math.sqrt(1 - zeta**2))) / (zeta * wn)
    assert last_out * math.pi / wd < info["settling_time_s"] <= t_env
    assert info["rise_time_s"] < math.pi / wd  # 90% is reached before the first peak


def test_error_integrals_of_a_first_order_step_are_textbook():
    """e = A·exp(−t/τ): IAE = Aτ(1 − exp(−T/τ)), ITAE = Aτ²(1 − (1 + T/τ)·exp(−T/τ))."""
    tau, step, end = 0.3, 60.0, T[-1]
    info = step_info(T, first_order(10.0, 70.0, tau), 70.0, 10.0)
    decay = math.exp(-end / tau)
    assert info["iae_deg_s"] == pytest.approx(step * tau * (1 - decay), rel=1e-4)
    assert info["itae_deg_s2"] == pytest.approx(step * tau**2 * (1 - (1 + end / tau) * decay), rel=1e-4)
    # a constant error of 2 deg for 6 s: IAE = 12 deg·s, ITAE = 2·6²/2 = 36 deg·s²
    flat = step_info(T, np.full_like(T, 73.0), 75.0, 0.0)
    assert flat["iae_deg_s"] == pytest.approx(12.0) and flat["itae_deg_s2"] == pytest.approx(36.0)


def test_curve_that_never_settles_gives_none():
    y = 75.0 + 3.0 * np.cos(2 * math.pi * T)  # ends on a peak, outside every band
    info = step_info(T, y, 75.0, 0.0)
    assert info["settling_time_s"] is None
    assert info["settling_time_abs_s"] is None
    # mean over the last second: one whole period, plus one extra peak sample of 1001 (−3/1001)
    assert info["steady_state_error_deg"] == pytest.approx(-3.0 / 1001, abs=1e-6)
    assert info["oscillations"] == 12  # two sign changes per period for 6 s


def test_curve_that_stops_short_has_no_rise_time():
    y = first_order(0.0, 40.0, 0.2)  # aims at 40 while the target is 75: stops at 53% of the step
    info = step_info(T, y, 75.0, 0.0)
    assert info["rise_time_s"] is None
    assert info["settling_time_s"] is None
    assert info["overshoot_pct"] == 0.0
    assert info["steady_state_error_deg"] == pytest.approx(35.0, abs=1e-3)


def test_zero_step_leaves_relative_metrics_undefined():
    info = step_info(T, np.full_like(T, 75.0), 75.0, 75.0)
    assert info["rise_time_s"] is None and info["overshoot_pct"] is None and info["settling_time_s"] is None
    assert info["settling_time_abs_s"] == 0.0


def test_deadband_hides_sensor_size_wiggles():
    assert count_oscillations(np.array([1.0, 0.04, -0.04, 0.03, -1.0, 0.02, 1.0])) == 2


def test_trial_metrics_of_a_real_run_are_json_clean():
    from armlab.trial import run_trial

    values = P.resolve({"antagonist_activation": 0.1})
    out = trial_metrics(run_trial(values, "epc", 2.0, record_every=20))
    assert out["diverged"] is False
    assert out["feedforward"]["flexor"] == pytest.approx(0.2457, abs=1e-3)
    assert out["feedforward"]["extensor"] == 0.1
    assert out["settling_time_s"] is None  # 2 s of an overdamped EPC rise: not there yet
    text = json.dumps(out, allow_nan=False)  # raises on NaN: missing values must be null
    assert '"settling_time_s": null' in text


def test_diverged_trial_has_no_settling_time():
    from armlab.trial import Trial

    t = np.arange(0.0, 1.0, 0.01)
    angle = np.radians(np.full_like(t, 75.0))  # sits on the target, then the run failed
    tr = Trial("epc", P.resolve({}), ["time", "angle"], np.column_stack([t, angle]), True, "boom", 1)
    out = trial_metrics(tr)
    assert out["diverged"] is True
    assert out["settling_time_s"] is None and out["settling_time_abs_s"] is None
    assert out["iae_deg_s"] is None and out["itae_deg_s2"] is None  # the trial did not finish
    assert "feedforward" not in out  # no EPC signals recorded


def test_cli_json_carries_every_metric(capsys):
    from armlab.cli import main

    assert main(["run", "--controller", "epc-gsc", "--duration", "1", "--every", "10", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for k in (*KEYS, "diverged", "feedforward"):
        assert k in out
    assert out["settling_time_s"] is None  # 1 s is not enough to settle
    assert set(out["feedforward"]) == {"flexor", "extensor"}


def test_disturbance_metrics_measure_the_push_not_the_step():
    from armlab.metrics import disturbance_info

    t = np.arange(0, 3, 0.01)
    # held at 75 deg; pushed down from 1.0 to 1.1 s, back with a first-order decay of 0.2 s
    y = np.where(t < 1.0, 75.0, 75.0 - 8.0 * np.exp(-np.maximum(t - 1.1, 0.0) / 0.2))
    out = disturbance_info(t, y, 1.0, 1.1, 75.0)
    assert out["peak_deviation_deg"] == pytest.approx(8.0)
    # |dev| ≤ 0.5 once 8·exp(-s/0.2) ≤ 0.5: s = 0.2·ln 16 ≈ 0.555 s after the push ends
    assert out["recovery_time_s"] == pytest.approx(0.2 * math.log(16), abs=0.011)
    # not back by the end: no recovery time, still a peak
    cut = t < 1.3
    out = disturbance_info(t[cut], y[cut], 1.0, 1.1, 75.0)
    assert out["recovery_time_s"] is None and out["peak_deviation_deg"] == pytest.approx(8.0)
