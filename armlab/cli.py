"""``armlab`` command line. Each subcommand is a function ``cmd_NAME(args) -> exit code``."""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import sys
import time

from . import params as P
from .controllers import CONTROLLERS
from .lab import ENGINES
from .plant import ModelError

EXIT_USAGE = 2


def _fail(message: str) -> int:
    print(f"armlab: {message}", file=sys.stderr)
    return EXIT_USAGE


def emit_json(args, doc) -> None:
    """The one JSON document a ``--json`` command prints: to the real stdout, which ``main``
    keeps for it while everything else the command prints goes to stderr."""
    print(json.dumps(doc), file=getattr(args, "json_stdout", None) or sys.stdout, flush=True)


@contextlib.contextmanager
def _stdout_for_json_only(args):
    """With ``--json``, stdout carries only the document: prints, banners and logs of the command
    (and of anything it calls) go to stderr, so ``armlab ... --json | jq .`` always parses."""
    if not getattr(args, "json", False):
        yield
        return
    args.json_stdout = sys.stdout
    with contextlib.redirect_stdout(sys.stderr):
        yield


def _add_values_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", help="named parameter set (see `armlab presets`)")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="NAME=VALUE",
                   help="override one parameter (repeatable; see `armlab params`)")
    p.add_argument("--model", help="MJCF path (default: models/elbow.xml)")


def resolve_values(args) -> dict[str, float]:
    """Defaults, then the preset, then each --set; raises ParamError with a one-line message."""
    layers = []
    if getattr(args, "preset", None):
        from .presets import preset_values

        layers.append(preset_values(args.preset))
    layers.append(dict(P.parse_assignment(s) for s in args.sets))
    return P.resolve(*layers)


def preset_controller(name: str | None) -> str | None:
    if not name:
        return None
    from .presets import PRESETS

    preset = PRESETS.get(name)
    return preset.controller if preset else None


def cmd_params(args) -> int:
    print(P.table())
    return 0


def cmd_run(args) -> int:
    from .trial import run_trial

    if args.controller is None:  # the preset's figure shows a controller; else the baseline
        args.controller = preset_controller(args.preset) or "constant"
    if args.controller not in CONTROLLERS:
        return _fail(f"unknown controller '{args.controller}'; choose from {', '.join(CONTROLLERS)}")
    if not (args.duration > 0 and math.isfinite(args.duration)):
        return _fail(f"--duration must be a positive number of seconds, got {args.duration}")
    values = resolve_values(args)
    out = open(args.csv, "w", newline="") if args.csv else None  # fail before, not after, the run
    t0 = time.perf_counter()
    trial = run_trial(values, args.controller, args.duration, args.model, record_every=args.every)
    wall = time.perf_counter() - t0
    if out:
        with out:
            trial.write_csv(out)
    summary = run_summary(trial)
    summary["wall_time_s"] = round(wall, 4)
    if args.json:
        emit_json(args, summary)
    else:
        for k, v in summary.items():
            if k != "parameters":
                print(f"{k}: {v}")
    return 0


def run_summary(trial) -> dict:
    """What ``armlab run --json`` prints: controller, parameters, outcome and metrics."""
    out = {
        "controller": trial.controller,
        "parameters": trial.values,
        "final_angle_deg": trial.final_angle_deg,
        "diverged": trial.diverged,
        "message": trial.message,
    }
    from .metrics import trial_metrics

    out.update(trial_metrics(trial))
    if out.get("epc_reachable") is False and not out["message"]:
        out["message"] = (f"EPC cannot balance {trial.values['target_deg']:g} deg with an activation in "
                          f"[0.01, 1]: the feedforward saturated at {out['feedforward']['flexor']:.2f}")
    return out


def cmd_bench(args) -> int:
    from .bench import run_bench

    return run_bench(args)


def _positive_int(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not a whole number") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"a batch needs at least one arm, not {n}")
    return n


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="armlab", description="muscle-driven robotic arm lab")
    sub = ap.add_subparsers(dest="command", required=True)

    sub.add_parser("params", help="list every tunable parameter").set_defaults(func=cmd_params)

    run = sub.add_parser("run", help="run one headless trial")
    run.add_argument("--controller", help=f"one of: {', '.join(CONTROLLERS)} "
                     "(default: the preset's, else constant)")
    run.add_argument("--duration", type=float, default=5.0, help="simulated seconds (default 5)")
    _add_values_args(run)
    run.add_argument("--csv", help="write the trace here, one row per --every steps")
    run.add_argument("--every", type=int, default=1, help="record every N steps (default 1)")
    run.add_argument("--json", action="store_true", help="print one JSON object")
    run.set_defaults(func=cmd_run)

    bench = sub.add_parser("bench", help="time armlab's step against MuJoCo's native muscle")
    bench.add_argument("--steps", type=int, default=20000, help="steps per timed block")
    bench.add_argument("--rounds", type=int, default=7, help="interleaved rounds")
    bench.add_argument("--json", action="store_true")
    bench.add_argument("--lab", action="store_true", help="also measure the browser lab (one client)")
    bench.add_argument("--batch", type=_positive_int, nargs="*", metavar="N",
                       help="per-arm cost of the batch engine for these batch sizes (default: 1 16 256)")
    bench.add_argument("--clients", type=int, metavar="N",
                       help="load the browser lab with N websocket tabs (see python -m armlab.harness.load)")
    bench.add_argument("--mode", choices=("shared", "sandbox"), default="shared",
                       help="with --clients: one shared arm, or a session per tab")
    bench.add_argument("--engine", choices=ENGINES, default="process",
                       help="with --clients --mode sandbox: the arms in a loop process (default), on "
                            "one thread of the lab's process, or a thread each")
    bench.add_argument("--seconds", type=float, default=None,
                       help="measured wall seconds: with --clients in all (default 20), with --lab per speed (default 3)")
    bench.set_defaults(func=cmd_bench)

    for register in _extensions():
        register(sub)
    return ap


def _extensions():
    """Subcommands defined beside their feature; an import error here is a bug, not optional."""
    from . import convergence, presets, reproduce, sweep, tune_cli, validate
    from .lab import cli as lab_cli

    return [presets.register_cli, reproduce.register_cli, lab_cli.register_cli, sweep.register_cli,
            convergence.register_cli, validate.register_cli, tune_cli.register_cli]


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    if getattr(args, "every", 1) < 1:
        return _fail("--every must be at least 1")
    try:
        with _stdout_for_json_only(args):
            return args.func(args)
    except (P.ParamError, ModelError) as exc:
        return _fail(str(exc))
    except OSError as exc:  # an output path that cannot be written
        return _fail(f"{exc.filename or ''}: {exc.strerror or exc}".lstrip(": "))


if __name__ == "__main__":
    sys.exit(main())
