"""Step-response metrics, one definition used everywhere (DESIGN §4).

Names follow python-control's ``step_info``. Times are measured from the first sample. A value
that does not exist (a curve that never settles, a step of zero) is ``None``, never a sentinel.
Pure numpy functions, cheap enough for the lab's rolling window.
"""

from __future__ import annotations

import math

import numpy as np

SETTLING_FRACTION = 0.02  # settling band: 2% of the step
SETTLING_ABS_DEG = 0.5  # absolute settling band
RISE_LOW, RISE_HIGH = 0.1, 0.9  # rise time: 10% → 90% of the step
OSCILLATION_DEADBAND_DEG = 0.05  # sign changes of e inside ±this don't count
STEADY_WINDOW_S = 1.0  # steady-state error: mean e over the last second
TIME_DIGITS = 9  # simulated time accumulates float noise (1.8999999999999015 s); 1 ns is plenty

KEYS = (
    "rise_time_s",
    "settling_time_s",
    "settling_time_abs_s",
    "overshoot_pct",
    "oscillations",
    "steady_state_error_deg",
    "final_angle_deg",
    "iae_deg_s",
    "itae_deg_s2",
)


def settling_time(t: np.ndarray, err: np.ndarray, band: float) -> float | None:
    """Time (from t[0]) after which |err| stays ≤ band; None if the last sample is outside."""
    outside = np.flatnonzero(np.abs(err) > band)
    if outside.size == 0:
        return 0.0
    last = outside[-1]
    if last == len(t) - 1:
        return None
    return round(float(t[last + 1] - t[0]), TIME_DIGITS)


def integrated_errors(t: np.ndarray, err_deg: np.ndarray) -> tuple[float, float]:
    """(IAE = ∫|e| dt in deg·s, ITAE = ∫(t − t[0])·|e| dt in deg·s²) over the whole record,
    by the trapezoidal rule on the samples; t (n,) s, err_deg (n,) deg."""
    if t.size < 2:
        return 0.0, 0.0
    a = np.abs(err_deg)
    return float(np.trapezoid(a, t)), float(np.trapezoid((t - t[0]) * a, t))


def _first_reach(progress: np.ndarray, level: float) -> int | None:
    hit = np.flatnonzero(progress >= level)
    return int(hit[0]) if hit.size else None


def count_oscillations(err_deg: np.ndarray, deadband_deg: float = OSCILLATION_DEADBAND_DEG) -> int:
    """Sign changes of the error, ignoring samples inside ±deadband."""
    s = np.sign(err_deg) * (np.abs(err_deg) > deadband_deg)
    s = s[s != 0]
    return int(np.count_nonzero(s[1:] != s[:-1]))


def step_info(time_s, angle_deg, target_deg: float, initial_deg: float) -> dict:
    """Metrics of a step from ``initial_deg`` to ``target_deg``; time_s, angle_deg shape (n,).

    e = target − angle. Returns the :data:`KEYS`: rise time 10–90% of the step (s), settling
    time into 2% of the step and into 0.5° (s), overshoot past the target in % of the step,
    oscillations (sign changes of e outside ±0.05°), steady-state error (mean e over the last
    1 s, deg), the final angle (deg), and the integrated absolute error IAE = ∫|e| dt (deg·s)
    and time-weighted ITAE = ∫t·|e| dt (deg·s², t from the first sample), both over the record.
    """
    t = np.asarray(time_s, dtype=float)
    y = np.asarray(angle_deg, dtype=float)
    out: dict = dict.fromkeys(KEYS)
    if t.size == 0 or not np.all(np.isfinite(y)):
        if t.size and np.isfinite(y[-1]):
            out["final_angle_deg"] = float(y[-1])
        return out
    err = target_deg - y
    step = target_deg - initial_deg
    out["final_angle_deg"] = float(y[-1])
    out["oscillations"] = count_oscillations(err)
    out["steady_state_error_deg"] = float(np.mean(err[t >= t[-1] - STEADY_WINDOW_S]))
    out["settling_time_abs_s"] = settling_time(t, err, SETTLING_ABS_DEG)
    out["iae_deg_s"], out["itae_deg_s2"] = integrated_errors(t, err)
    if step == 0.0:
        return out  # no step: rise, 2% band and overshoot are undefined
    out["settling_time_s"] = settling_time(t, err, SETTLING_FRACTION * abs(step))
    progress = (y - initial_deg) / step  # 0 at the start, 1 on the target, either direction
    lo, hi = _first_reach(progress, RISE_LOW), _first_reach(progress, RISE_HIGH)
    if lo is not None and hi is not None:
        out["rise_time_s"] = round(float(t[hi] - t[lo]), TIME_DIGITS)
    out["overshoot_pct"] = float(max(0.0, np.max(progress) - 1.0) * 100.0)
    return out


def _finite_or_none(v):
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def response_metrics(time_s, angle_deg, target_deg: float, initial_deg: float, diverged: bool) -> dict:
    """:func:`step_info` of a trial's response up to its last good step, plus ``diverged``;
    non-finite values become None. One definition for single and batched trials."""
    out = step_info(time_s, angle_deg, target_deg, initial_deg)
    if diverged:  # a run that failed has not settled, whatever its last samples say, and
        # its error integrals would cover only the part before it failed
        for k in ("settling_time_s", "settling_time_abs_s", "iae_deg_s", "itae_deg_s2"):
            out[k] = None
    out["diverged"] = bool(diverged)
    return {k: _finite_or_none(x) for k, x in out.items()}


def trial_metrics(trial) -> dict:
    """:func:`response_metrics` of a :class:`armlab.trial.Trial` and, for the EPC family,
    ``feedforward`` = {"flexor": a*, "extensor": a_ant} and ``epc_reachable``."""
    v = trial.values
    t, q = (trial.response[:, 0], trial.response[:, 1]) if len(trial.response) else (trial.time, trial.angle_deg)
    out = response_metrics(t, q, v["target_deg"], v["initial_deg"], trial.diverged)
    if "ctrl.feedforward.flexor" in trial.columns and len(trial.data):
        out["feedforward"] = {
            m: float(trial.column(f"ctrl.feedforward.{m}")[-1]) for m in ("flexor", "extensor")
        }
    if "ctrl.reachable" in trial.columns and len(trial.data):  # EPC's solve balanced the target
        out["epc_reachable"] = bool(trial.column("ctrl.reachable")[-1] > 0.5)
    return {k: _finite_or_none(x) for k, x in out.items()}


def disturbance_info(time_s, angle_deg, start_s: float, end_s: float, reference_deg: float,
                     band_deg: float = SETTLING_ABS_DEG) -> dict:
    """Rejection of a push applied from ``start_s`` to ``end_s``; time_s, angle_deg shape (n,).

    ``peak_deviation_deg``: largest |angle − reference| from the push on (reference: the angle
    when it began); ``recovery_time_s``: from the end of the push until |angle − reference| stays
    within ``band_deg`` (0 if it never left; None if not back by the last sample).
    """
    t = np.asarray(time_s, dtype=float)
    y = np.asarray(angle_deg, dtype=float)
    after = t >= start_s
    out = {"peak_deviation_deg": None, "recovery_time_s": None}
    if not after.any() or not np.all(np.isfinite(y[after])):
        return out
    dev = y[after] - reference_deg
    out["peak_deviation_deg"] = float(np.max(np.abs(dev)))
    tail = t >= end_s
    if tail.any():
        settled = settling_time(t[tail], y[tail] - reference_deg, band_deg)
        out["recovery_time_s"] = settled if settled is None else round(settled + float(t[tail][0] - end_s), TIME_DIGITS)
    return out
