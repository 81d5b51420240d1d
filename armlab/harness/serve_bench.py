"""CPU of *serving* sandbox sessions, without their physics: per scene frame, plot refresh, text update.

    python -m armlab.harness.serve_bench [--sessions 40] [--seconds 5] [--rounds 2] [--against DIR] [--json]
    python -m armlab.harness.serve_bench --profile /tmp/serve   # cProfile of the pump and viser's thread

What stays in the lab process once the physics runs elsewhere: the pump thread
(``LabSession.draw_scene / draw_plots / draw_text``) and viser's event-loop thread, which
serializes each window of messages and writes it to the tab's websocket. Every tree is served
by a worker process of its own (:mod:`armlab.harness.serve_worker`) with SESSIONS sandbox
sessions and as many headless tabs (:mod:`armlab.harness.wsclient`, in a child process);
every session is fed a recorded moving arm (EPC on a step program) at real time, its own
loop paused, so no physics is timed. Phases: ``scene``, ``plots``, ``text`` — one kind drawn
alone at the app's sandbox rate for it — and ``app``, the app's own pump drawing all three.

Reported per phase and tree: thread CPU (ms) of the pump and of viser's event loop per item
drawn (a frame that moved the arm, a refresh of the four charts, a text update), what the tabs
received (frames/s, plot refreshes/s, KB/s), and, from the per-item figures, the cores that
SESSIONS sessions would take at 16 frames/s, 8 plot refreshes/s and the app's text rate.
``--against DIR`` serves another source tree the same way (e.g. a ``git worktree`` of the
commit before a change), its phases interleaved with this tree's, so the two are compared
under the same machine load.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

THIS_TREE = Path(__file__).resolve().parents[2]
PHASES = ("scene", "plots", "text", "app")
GOAL_FPS, GOAL_PLOTS_PER_S = 16.0, 8.0  # issue 13: >= 15 frames/s and >= 8 plot refreshes/s per tab
PER = {"scene": "frames", "plots": "plot_updates", "text": "text_updates"}


# --- the child process: tabs ------------------------------------------------------------------------
def _tabs_main(url: str, n: int) -> int:
    """Open ``n`` tabs; on stdin 'mark' start counting, 'report' print rates since, 'quit' exit."""
    from .load import moving_rate
    from .wsclient import TabPool

    pool = TabPool()
    tabs = [pool.open(url) for _ in range(n)]
    print("opened", flush=True)
    marks = None
    for line in sys.stdin:
        cmd = line.strip()
        if cmd == "mark":
            marks = time.perf_counter(), [(len(t.state.frames), len(t.state.plots), t.state.bytes_in) for t in tabs]
        elif cmd == "report":
            w0, counts = marks
            wall = time.perf_counter() - w0
            per = [{"frames_per_s": (len(t.state.frames) - f) / wall,
                    "moving_frames_per_s": moving_rate(t.state.frames[f:]),
                    "plots_per_s": (len(t.state.plots) - p) / wall,
                    "kbytes_per_s": (t.state.bytes_in - b) / wall / 1024}
                   for t, (f, p, b) in zip(tabs, counts)]
            print(json.dumps(per), flush=True)
        elif cmd == "quit":
            break
    pool.close_all()
    return 0


# --- one tree: its worker and its tabs ------------------------------------------------------------------
class Tree:
    def __init__(self, tree: Path, sessions: int, controller: str):
        self.tree = tree
        worker = THIS_TREE / "armlab" / "harness" / "serve_worker.py"
        self.worker = subprocess.Popen([sys.executable, str(worker), str(tree), str(sessions), controller],
                                       stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=tree)
        hello = self._read()
        if not str(hello.get("armlab", "")).startswith(str(tree)):
            self.close()
            raise SystemExit(f"serve_bench: {tree} did not import its own armlab ({hello})")
        self.tabs = subprocess.Popen([sys.executable, "-m", "armlab.harness.serve_bench", "--tabs-only",
                                      hello["url"], str(sessions)],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=THIS_TREE)
        self.tabs.stdout.readline()  # "opened"
        built = self._ask({"ready": sessions})
        if built["sessions"] < sessions:
            self.close()
            raise SystemExit(f"serve_bench: {tree} built {built['sessions']} of {sessions} sessions")

    def _read(self) -> dict:
        line = self.worker.stdout.readline()
        if not line:
            raise SystemExit(f"serve_bench: the worker for {self.tree} stopped (see its traceback above)")
        return json.loads(line)

    def _ask(self, cmd: dict) -> dict:
        self.worker.stdin.write(json.dumps(cmd) + "\n")
        self.worker.stdin.flush()
        return self._read()

    def _tabs(self, cmd: str) -> None:
        self.tabs.stdin.write(cmd + "\n")
        self.tabs.stdin.flush()

    def phase(self, kind: str, seconds: float, profile: str | None = None) -> dict:
        self.worker.stdin.write(json.dumps({"phase": kind, "seconds": seconds, "profile": profile}) + "\n")
        self.worker.stdin.flush()
        self._read()  # {"mark": true}: the measured span starts
        self._tabs("mark")
        out = self._read()
        self._tabs("report")
        out["tabs"] = json.loads(self.tabs.stdout.readline())
        return out

    def close(self) -> None:
        for proc, last in ((getattr(self, "tabs", None), "quit\n"), (self.worker, None)):
            if proc is None or proc.poll() is not None:
                continue
            try:
                if last:
                    proc.stdin.write(last)
                proc.stdin.close()
                proc.wait(30)
            except (OSError, subprocess.TimeoutExpired):
                proc.kill()


def measure(trees: list[Path], sessions: int = 40, seconds: float = 5.0, rounds: int = 2,
            phases=PHASES, controller: str = "epc", profile: str | None = None) -> dict:
    """Each tree's phases, interleaved tree by tree, ``rounds`` times; medians over the rounds."""
    opened: list[Tree] = []
    try:
        for t in trees:
            opened.append(Tree(t, sessions, controller))
        samples: dict[tuple[int, str], list[dict]] = {(i, k): [] for i in range(len(trees)) for k in phases}
        for r in range(rounds):
            for k in phases:
                for i, t in enumerate(opened):
                    prof = f"{profile}.{i}.{k}" if profile and r == rounds - 1 else None
                    samples[i, k].append(t.phase(k, seconds, prof))
    finally:
        for t in opened:
            t.close()
    return {"trees": [str(t) for t in trees], "sessions": sessions, "seconds_per_phase": seconds,
            "rounds": rounds, "controller": controller,
            "phases": {k: [summary(samples[i, k]) for i in range(len(trees))] for k in phases}}


def summary(runs: list[dict]) -> dict:
    """One tree's phase over its rounds: medians of the per-item CPU, tab rates and bytes."""
    med = statistics.median
    kind = runs[0]["phase"]
    out = {"sessions": runs[0]["sessions"]}
    for name in ("frames", "plot_updates", "text_updates"):
        out[f"{name}_per_session_s"] = med(r[name] / r["wall_s"] / r["sessions"] for r in runs)
    for thread in ("pump", "viser"):
        out[f"{thread}_cores"] = med(r[f"{thread}_cpu_s"] / r["wall_s"] for r in runs)
        out[f"{thread}_ms_per_session_s"] = med(1000 * r[f"{thread}_cpu_s"] / r["wall_s"] / r["sessions"] for r in runs)
        if kind in PER:
            out[f"{thread}_ms_per_item"] = med(1000 * r[f"{thread}_cpu_s"] / max(r[PER[kind]], 1) for r in runs)
    tabs = [t for r in runs for t in r["tabs"]]
    for key in ("frames_per_s", "moving_frames_per_s", "plots_per_s", "kbytes_per_s"):
        xs = [t[key] for t in tabs]
        out[f"tab_{key}"] = {"min": min(xs), "median": med(xs)} if xs else None
    out["skipped_per_session_s"] = med(r["skipped"] / r["wall_s"] / r["sessions"] for r in runs)
    return out


def projected_cores(result: dict, i: int) -> float | None:
    """Pump + viser cores for the sessions at GOAL_FPS, GOAL_PLOTS_PER_S and the text rate the
    text phase drew, from the per-item CPU of the scene, plots and text phases."""
    ph = result["phases"]
    if not all(k in ph for k in PER):
        return None
    per_s = {"scene": GOAL_FPS, "plots": GOAL_PLOTS_PER_S, "text": ph["text"][i]["text_updates_per_session_s"]}
    ms = sum(rate * (ph[k][i]["pump_ms_per_item"] + ph[k][i]["viser_ms_per_item"]) for k, rate in per_s.items())
    return result["sessions"] * ms / 1000


def format_result(result: dict) -> str:
    trees, n = result["trees"], len(result["trees"])
    lines = [f"Serving CPU of {result['sessions']} sandbox sessions, no physics (thread CPU; median of "
             f"{result['rounds']} rounds of {result['seconds_per_phase']:g} s per phase, trees interleaved)"]
    lines += [f"  [{i}] {t}" for i, t in enumerate(trees)]
    cols = "".join(f"{f'[{i}]':>10}" for i in range(n)) + ("   [0]/[1]" if n == 2 else "")

    def row(label, values, fmt="{:10.3f}"):
        text = f"  {label:<34}" + "".join(fmt.format(v) for v in values)
        if n == 2 and values[1]:
            text += f"{values[0] / values[1]:10.2f}"
        return text

    for kind, per_tree in result["phases"].items():
        unit = {"scene": "per frame", "plots": "per plot refresh (4 charts)", "text": "per text update"}.get(kind)
        lines.append(f"{kind} ({'drawn alone' if unit else 'the app pump: scene, plots and text'})" + cols)
        if unit:
            for th in ("pump", "viser"):
                lines.append(row(f"{th} ms {unit}", [p[f"{th}_ms_per_item"] for p in per_tree]))
            lines.append(row(f"pump+viser ms {unit}",
                             [p["pump_ms_per_item"] + p["viser_ms_per_item"] for p in per_tree]))
        for th in ("pump", "viser"):
            lines.append(row(f"{th} ms per session-second", [p[f"{th}_ms_per_session_s"] for p in per_tree]))
        lines.append(row("pump+viser cores", [p["pump_cores"] + p["viser_cores"] for p in per_tree]))
        for key, label in (("frames_per_s", "tab frames/s (median)"), ("moving_frames_per_s", "  while moving"),
                           ("plots_per_s", "tab plot refreshes/s (median)"), ("kbytes_per_s", "tab KB/s (median)")):
            lines.append(row(label, [p[f"tab_{key}"]["median"] for p in per_tree], "{:10.1f}"))
        lines.append(row("tab frames/s (slowest tab)", [p["tab_frames_per_s"]["min"] for p in per_tree], "{:10.1f}"))
        lines.append(row("drawn: frames/session-s", [p["frames_per_session_s"] for p in per_tree], "{:10.1f}"))
        lines.append(row("drawn: plot refreshes/session-s", [p["plot_updates_per_session_s"] for p in per_tree], "{:10.1f}"))
        lines.append(row("skipped (tab behind)/session-s", [p["skipped_per_session_s"] for p in per_tree], "{:10.2f}"))
    proj = [projected_cores(result, i) for i in range(n)]
    if proj[0] is not None:
        lines.append(f"projected: {result['sessions']} sessions at {GOAL_FPS:g} frames/s, {GOAL_PLOTS_PER_S:g} "
                     "plot refreshes/s and the text rate above" + cols)
        lines.append(row("pump+viser cores", proj))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--tabs-only"]:
        return _tabs_main(argv[1], int(argv[2]))
    ap = argparse.ArgumentParser(prog="python -m armlab.harness.serve_bench", description=__doc__.split("\n")[0])
    ap.add_argument("--against", type=Path, action="append", default=[],
                    help="another armlab source tree to serve beside this one (repeatable)")
    ap.add_argument("--sessions", type=int, default=40)
    ap.add_argument("--seconds", type=float, default=5.0, help="measured wall seconds per phase")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--phase", action="append", choices=PHASES, help=f"repeatable; default: {' '.join(PHASES)}")
    ap.add_argument("--controller", default="epc")
    ap.add_argument("--profile", metavar="PREFIX",
                    help="cProfile the pump and viser's thread in the last round: PREFIX.<tree>.<phase>.pump/.viser")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    if a.sessions < 1 or a.seconds <= 0 or a.rounds < 1:
        print("serve_bench: --sessions and --rounds must be >= 1, --seconds > 0", file=sys.stderr)
        return 2
    for t in a.against:
        if not (t / "armlab" / "lab" / "session.py").is_file():
            print(f"serve_bench: {t} is not an armlab source tree (no armlab/lab/session.py)", file=sys.stderr)
            return 2
    result = measure([THIS_TREE, *(t.resolve() for t in a.against)], a.sessions, a.seconds, a.rounds,
                     tuple(a.phase or PHASES), a.controller, a.profile)
    print(json.dumps(result, indent=2) if a.json else format_result(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
