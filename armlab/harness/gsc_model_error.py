"""Measure the GSC under model error: final error and time to within 0.5° / 0.3° per case.

    python -m armlab.harness.gsc_model_error [--duration 40] [--set NAME=VALUE ...]

A measuring harness (issue 11), not part of the product: for epc (for comparison), epc-gsc,
fepc-freeze-gsc and fepc-then-gsc, targets 30/75/120°, the exact model, unknown payloads 0.2
and 0.5 kg and strength errors ±30 %, one batched run per controller (``armlab.batch``).
"Final error" is the steady-state error of DESIGN §4 (mean e over the last second).
"""

from __future__ import annotations

import argparse
import sys
import time


from armlab import params as P
from armlab.batch_control import run_batch
from armlab.metrics import settling_time

CONTROLLERS = ("epc", "epc-gsc", "fepc-freeze-gsc", "fepc-then-gsc")
TARGETS_DEG = (30.0, 75.0, 120.0)
ERRORS = (
    ("exact", {}),
    ("+0.2 kg", {"model_error.payload_kg": 0.2}),
    ("+0.5 kg", {"model_error.payload_kg": 0.5}),
    ("strength +30%", {"model_error.strength_pct": 30.0}),
    ("strength -30%", {"model_error.strength_pct": -30.0}),
)


def cases(overrides: dict[str, float]) -> list[tuple[float, str, dict[str, float]]]:
    return [(t, label, P.resolve({"target_deg": t, **err}, overrides))
            for t in TARGETS_DEG for label, err in ERRORS]


def measure(controller: str, grid, duration_s: float) -> list[dict]:
    result = run_batch([v for _, _, v in grid], controller, duration_s)
    rows = []
    for i, ((target, label, _), m) in enumerate(zip(grid, result["metrics"])):
        err = target - result["angle_deg"][:, i]
        div = bool(result["diverged"][i])
        rows.append({
            "controller": controller, "target": target, "error": label, "diverged": div,
            "final": m["steady_state_error_deg"],
            "t05": m["settling_time_abs_s"],  # the absolute 0.5° settling band (None if diverged)
            "t03": None if div else settling_time(result["time"], err, 0.3),
            "overshoot": m["overshoot_pct"],
        })
    return rows


def fmt(x, unit="", digits=2) -> str:
    return "—" if x is None else f"{x:.{digits}f}{unit}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=40.0, help="simulated seconds per case (default 40)")
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", help="a parameter for every case")
    ap.add_argument("--controllers", default=",".join(CONTROLLERS))
    args = ap.parse_args(argv)
    try:
        overrides = dict(P.parse_assignment(a) for a in args.set)
    except P.ParamError as exc:
        print(f"gsc_model_error: {exc}", file=sys.stderr)
        return 2
    grid = cases(overrides)
    print(f"{args.duration:g} s per case; final = mean error over the last 1 s; t<0.5°, t<0.3° = from when"
          f" |e| stays within; overrides: {overrides or 'none'}")
    print("| controller | target | model error | final error | t < 0.5° | t < 0.3° | overshoot |")
    print("|---|---|---|---|---|---|---|")
    t0 = time.perf_counter()
    for c in args.controllers.split(","):
        for r in measure(c, grid, args.duration):
            final = "diverged" if r["diverged"] else fmt(r["final"], "°", 3)
            print(f"| {c} | {r['target']:g}° | {r['error']} | {final} | {fmt(r['t05'], ' s', 1)} | "
                  f"{fmt(r['t03'], ' s', 1)} | {fmt(r['overshoot'], ' %', 1)} |")
    print(f"({time.perf_counter() - t0:.0f} s wall)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
