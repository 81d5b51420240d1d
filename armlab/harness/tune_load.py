"""The live arm's pace while the Tune tab runs a tune: a benchmark that prints numbers.

    python -m armlab.harness.tune_load [--seconds 8] [--rounds 3] [--no-browser]

Starts a shared lab (EPC+GSC, one headless Chromium tab when Playwright and Chromium are
there), plays the arm, and measures it in windows side by side (the machine's other load
changes): alone, then while a tune started from the Tune tab's panel runs (3 gains, 3 targets ×
2 unknown payloads, 5 s trials), ``--rounds`` times; then times a small tune (2 gains, budget 20,
1 s trials) from start to its result, as the browser test runs it.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

from .lab_bench import _browser_client, _measure, _no_client


def _windows(app, seconds: float) -> dict:
    m = _measure(app, seconds)
    return {k: round(v, 3) for k, v in m.items() if k in ("sim_per_wall", "dropped_s", "frames_per_s", "cpu_share")}


def _set_gains(panel, gains) -> None:
    for (name, start, stop), gain in zip(panel.gain_inputs, (*gains, (None, 0, 0), (None, 0, 0))):
        if gain[0] is None:
            name.value = "(none)"
        else:
            name.value, start.value, stop.value = gain


def tune_load(seconds: float = 8.0, use_browser: bool = True, rounds: int = 3) -> dict:
    """``rounds`` pairs of windows side by side: the arm alone, then with a tune running."""
    from ..lab.app import LabApp

    app = LabApp(port=0, controller="epc-gsc").start()
    windows = {"alone": [], "tune": []}
    rates = []
    try:
        with _browser_client(app.url) if use_browser else _no_client() as (page, client):
            deadline = time.monotonic() + 30
            while page is not None and not app.server.get_clients() and time.monotonic() < deadline:
                time.sleep(0.05)
            loop, panel = app.loop, app.shared.tune
            loop.set_program("steps", other_deg=30.0, period_s=4.0)  # keep the arm moving
            loop.play()
            time.sleep(1.0)
            _set_gains(panel, (("gsc.gate_deg", 0, 130), ("gsc.large.kp", 0, 10), ("gsc.large.ki", 0, 10)))
            panel.scenario_inputs[1][2].value = "0,0.3"
            panel.duration.value, panel.budget.value = 5.0, 400
            for _ in range(rounds):
                windows["alone"].append(_windows(app, seconds))
                planned = panel.runner.start(panel.problem(), 400)
                time.sleep(3.0)  # past the worker's start
                d0, t0 = panel.runner.state().done, time.monotonic()
                windows["tune"].append(_windows(app, seconds))
                rates.append((panel.runner.state().done - d0) / (time.monotonic() - t0))
                panel.runner.cancel()
                while panel.runner.state().running:
                    time.sleep(0.1)
            # the small tune of the browser test, start to result
            _set_gains(panel, (("gsc.gate_deg", 0, 130), ("gsc.large.ki", 0, 10)))
            panel.scenario_inputs[1][2].value = "0"
            panel.duration.value, panel.budget.value = 1.0, 20
            t0 = time.monotonic()
            small = panel.runner.start(panel.problem(), 20)
            while panel.runner.state().running:
                time.sleep(0.05)
            small_wall = time.monotonic() - t0
    finally:
        app.stop()
    med = {side: {k: round(statistics.median(w[k] for w in ws), 3) for k in ws[0]} for side, ws in windows.items()}
    return {"client": client, "cores": os.cpu_count(), "loadavg_1min": round(os.getloadavg()[0], 2),
            "median_alone": med["alone"], "median_during_tune": med["tune"], "windows": windows,
            "tune_trials_per_s": [round(r, 2) for r in rates], "tune_planned": planned,
            "small_tune_trials": small, "small_tune_wall_s": round(small_wall, 2),
            "seconds_per_window": seconds}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--no-browser", action="store_true")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--nice", type=int, help="the tune worker's nice value (default: the lab's)")
    args = ap.parse_args()
    if args.nice is not None:
        from ..lab import tune_runner

        tune_runner.WORKER_NICE = args.nice
    print(json.dumps(tune_load(args.seconds, not args.no_browser, args.rounds), indent=1))


if __name__ == "__main__":
    main()
