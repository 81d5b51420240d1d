"""CPU per step of a lab session's stepping: ``LabLoop._advance``, unpaced, per controller.

    python -m armlab.harness.loop_bench [--against DIR] [--steps N] [--rounds R] [--json]
    python -m armlab.harness.loop_bench --sessions 40 --turn 5 --steps 2000 [--against DIR]

What a sandbox session costs the server for its physics: target program, push/drag torque,
``controller.compute``, ``ArmSim.step``, the snapshot and a recorded row every 10 steps — all of
``_advance``, no serving. Timed as the stepping thread's CPU time (``time.thread_time``), not
wall time, so other processes on a loaded machine do not count.

``--against DIR`` times another source tree too (e.g. a ``git worktree`` of the commit before a
change), in interleaved blocks with this one, each tree in a worker process of its own, so the
two figures are side by side from one run under the same machine load. The worker uses only
``LabLoop(values, controller)``, ``_reset_run``, ``_advance`` and ``_publish``, which older
trees have too.

``--sessions N --turn K``: N sessions of the controller stepped K steps each in turn, each turn
ending in a published status, as a sandbox server's ``LoopGroup`` steps them (at ×1 and its
5 ms tick, about 5 steps a turn). Slower per step than one session's long block: every session's
data is cold in the CPU caches when its turn comes, and each turn pays for a status.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path

from ..controllers import CONTROLLERS as ALL_CONTROLLERS

CONTROLLERS = ("constant", "epc", "fepc", "epc-gsc")  # epc-gsc is what `armlab serve` starts with
THIS_TREE = Path(__file__).resolve().parents[2]

# Runs in a worker process with the tree under test first on sys.path; reads "controller steps"
# lines, answers each with the thread CPU µs per step of one block.
WORKER = r"""
import json, sys, time
sys.path.insert(0, sys.argv[1])
from armlab import params as P
from armlab.lab.loop import LabLoop
from armlab.lab.program import TargetProgram
values = P.resolve({})
loops = {}
print(json.dumps({"ready": sys.modules["armlab"].__file__}), flush=True)
for line in sys.stdin:
    name, steps, program, sessions, turn = line.split()
    steps, sessions, turn = int(steps), int(sessions), int(turn)
    group = loops.get((name, sessions))
    if group is None:
        group = loops[name, sessions] = [LabLoop(values, controller=name) for _ in range(sessions)]
    for loop in group:
        loop._program = TargetProgram(program, 30.0, 4.0)
        loop._reset_run()  # not timed: a controller's reset solves its equilibrium
    t0 = time.thread_time()
    if sessions == 1 and turn == 0:
        group[0]._advance(steps)
    else:  # as a LoopGroup serves sandboxes: each session a few steps and a publish in turn
        for _ in range(steps // turn):
            for loop in group:
                loop._advance(turn)
                loop._publish()
    us = (time.thread_time() - t0) / (steps * sessions if turn == 0 else steps // turn * turn * sessions) * 1e6
    print(json.dumps({"us": us, "diverged": any(l.sim.diverged for l in group)}), flush=True)
"""


class Worker:
    """One tree's worker process, timing one block at a time on request."""

    def __init__(self, tree: Path):
        self.tree = tree
        self.proc = subprocess.Popen([sys.executable, "-c", WORKER, str(tree)], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True, cwd=tree)
        ready = self._read()
        if not str(ready.get("ready", "")).startswith(str(tree)):
            self.close()
            raise SystemExit(f"loop_bench: {tree} did not import its own armlab ({ready})")

    def _read(self) -> dict:
        line = self.proc.stdout.readline()
        if not line:
            raise SystemExit(f"loop_bench: the worker for {self.tree} stopped (see its traceback above)")
        return json.loads(line)

    def block(self, controller: str, steps: int, program: str, sessions: int = 1, turn: int = 0) -> float:
        self.proc.stdin.write(f"{controller} {steps} {program} {sessions} {turn}\n")
        self.proc.stdin.flush()
        out = self._read()
        if out["diverged"]:
            raise SystemExit(f"loop_bench: the arm diverged under {controller} in {self.tree}")
        return out["us"]

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait(10)


def measure(trees: list[Path], controllers=CONTROLLERS, steps: int = 10000, rounds: int = 5,
            program: str = "hold", sessions: int = 1, turn: int = 0) -> dict:
    """Median thread-CPU µs per session-step of ``_advance`` for each tree and controller: one
    session stepped ``steps`` at once (``turn`` 0), or ``sessions`` stepped ``turn`` steps each
    in turn, with a status published after each turn, for ``steps`` steps each."""
    workers = [Worker(t) for t in trees]
    try:
        for w in workers:  # warm-up: models loaded, caches filled
            for c in controllers:
                w.block(c, min(steps, 1000), program, sessions, turn)
        samples = {(i, c): [] for i in range(len(trees)) for c in controllers}
        for _ in range(rounds):
            for c in controllers:
                for i, w in enumerate(workers):  # interleaved: the same load hits each tree
                    samples[i, c].append(w.block(c, steps, program, sessions, turn))
    finally:
        for w in workers:
            w.close()
    return {
        "trees": [str(t) for t in trees],
        "program": program, "steps_per_block": steps, "rounds": rounds,
        "sessions": sessions, "turn_steps": turn,
        "us_per_step": {c: [round(statistics.median(samples[i, c]), 3) for i in range(len(trees))]
                        for c in controllers},
    }


def format_result(result: dict) -> str:
    trees = result["trees"]
    how = (f"{result['sessions']} session(s) in turn, {result['turn_steps']} steps and a publish each"
           if result["turn_steps"] else "one session, a block at once")
    lines = [f"CPU µs per 1 ms step of LabLoop._advance (program {result['program']}; {how}; thread "
             f"time, median of {result['rounds']} interleaved blocks of {result['steps_per_block']} steps)"]
    for i, t in enumerate(trees):
        lines.append(f"  [{i}] {t}")
    head = "".join(f"{f'[{i}]':>10}" for i in range(len(trees)))
    lines.append(f"{'controller':<16}{head}" + ("   [0]/[1]" if len(trees) == 2 else ""))
    for c, us in result["us_per_step"].items():
        row = "".join(f"{u:10.2f}" for u in us)
        if len(us) == 2:
            row += f"{us[0] / us[1]:10.2f}"
        lines.append(f"{c:<16}{row}")
    lines.append("(µs per step = ms of CPU per simulated second)")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m armlab.harness.loop_bench", description=__doc__.split("\n")[0])
    ap.add_argument("--against", type=Path, action="append", default=[],
                    help="another armlab source tree to time beside this one (repeatable)")
    ap.add_argument("--controller", action="append", choices=sorted(ALL_CONTROLLERS),
                    help=f"repeatable; default: {' '.join(CONTROLLERS)}")
    ap.add_argument("--program", default="hold", choices=("hold", "steps", "sine"))
    ap.add_argument("--steps", type=int, default=10000, help="steps per timed block (default 10000 = 10 s)")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--sessions", type=int, default=1,
                    help="with --turn: sessions stepped in turn, as a sandbox server's LoopGroup does")
    ap.add_argument("--turn", type=int, default=0, metavar="STEPS",
                    help="steps per session per turn, each turn ending in a publish (0: one block at once)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.sessions < 1 or args.turn < 0 or (args.sessions > 1 and not args.turn):
        print("loop_bench: --sessions N needs --turn STEPS (N >= 1, STEPS >= 1)", file=sys.stderr)
        return 2
    for t in args.against:
        if not (t / "armlab" / "lab" / "loop.py").is_file():
            print(f"loop_bench: {t} is not an armlab source tree (no armlab/lab/loop.py)", file=sys.stderr)
            return 2
    result = measure([THIS_TREE, *(t.resolve() for t in args.against)], args.controller or CONTROLLERS,
                     args.steps, args.rounds, args.program, args.sessions, args.turn)
    print(json.dumps(result) if args.json else format_result(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
