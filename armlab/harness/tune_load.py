"""The live arm's pace while the Tune tab runs a tune: a benchmark that prints numbers.

    python -m armlab.harness.tune_load [--seconds 8] [--no-browser]

Starts a shared lab (EPC+GSC, one headless Chromium tab when Playwright and Chromium are
there), plays the arm, and measures it before, during and after a tune started from the Tune
tab's panel (4 gains, 3 targets × 2 unknown payloads, 5 s trials); then times a small tune
(2 gains, budget 20, 1 s trials) from start to its result, as the browser test runs it.
"""

from __future__ import annotations

import argparse
import json
import os
import time

from .lab_bench import _browser_client, _measure, _no_client


def _windows(app, seconds: float) -> dict:
    m = _measure(app, seconds)
    return {k: round(v, 3) for k, v in m.items() if k in ("sim_per_wall", "dropped_s", "frames_per_s", "cpu_share")}


def tune_load(seconds: float = 8.0, use_browser: bool = True) -> dict:
    from ..lab.app import LabApp

    app = LabApp(port=0, controller="epc-gsc").start()
    try:
        with _browser_client(app.url) if use_browser else _no_client() as (page, client):
            deadline = time.monotonic() + 30
            while page is not None and not app.server.get_clients() and time.monotonic() < deadline:
                time.sleep(0.05)
            loop, panel = app.loop, app.shared.tune
            loop.set_program("steps", other_deg=30.0, period_s=4.0)  # keep the arm moving
            loop.play()
            time.sleep(1.0)
            idle = _windows(app, seconds)
            for (name, start, stop), (gain, lo, hi) in zip(panel.gain_inputs, (
                    ("gsc.gate_deg", 0, 130), ("gsc.large.kp", 0, 10), ("gsc.large.ki", 0, 10))):
                name.value, start.value, stop.value = gain, lo, hi
            panel.scenario_inputs[1][2].value = "0,0.3"
            panel.duration.value, panel.budget.value = 5.0, 400
            planned = panel.runner.start(panel.problem(), 400)
            time.sleep(3.0)  # past the worker's start
            d0 = panel.runner.state().done
            t0 = time.monotonic()
            busy = _windows(app, seconds)
            trials_per_s = (panel.runner.state().done - d0) / (time.monotonic() - t0)
            panel.runner.cancel()
            while panel.runner.state().running:
                time.sleep(0.1)
            after = _windows(app, seconds)
            # the small tune of the browser test, start to result
            for (name, start, stop), gain in zip(panel.gain_inputs, ("gsc.gate_deg", "gsc.large.ki", None)):
                name.value = gain or "(none)"
            panel.scenario_inputs[1][2].value = "0"
            panel.duration.value, panel.budget.value = 1.0, 20
            t0 = time.monotonic()
            small = panel.runner.start(panel.problem(), 20)
            while panel.runner.state().running:
                time.sleep(0.05)
            small_wall = time.monotonic() - t0
    finally:
        app.stop()
    return {"client": client, "cores": os.cpu_count(), "loadavg_1min": round(os.getloadavg()[0], 2),
            "before_tune": idle, "during_tune": busy, "after_tune": after,
            "tune_trials_per_s": round(trials_per_s, 2), "tune_planned": planned,
            "small_tune_trials": small, "small_tune_wall_s": round(small_wall, 2),
            "seconds_per_window": seconds}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--no-browser", action="store_true")
    args = ap.parse_args()
    print(json.dumps(tune_load(args.seconds, not args.no_browser), indent=1))


if __name__ == "__main__":
    main()
