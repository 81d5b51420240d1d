"""Arrival storm: a class opening the lab at once while some arms already run.

    python -m armlab.harness.storm --tabs 30 --within 5
    python -m armlab.harness.storm --tabs 30 --within 5 --running 2 --max-sessions 40 --json

The server runs in this process; the tabs (:mod:`armlab.harness.wsclient`) in a child process, so
they do not share the server's interpreter lock. First ``--running`` tabs open and their arms play
a step program; then ``--tabs`` tabs open, spread evenly over ``--within`` seconds. Reported: for
each storm tab the time from starting to connect until its lab *worked* (the controls, a scene
frame and a plot refresh had all arrived: :meth:`VirtualTab.working`), slowest and median; how
many were told the lab is full; and for the running sessions over the storm: their paced speed
(simulated s per wall s), the simulated time they dropped, whether they kept playing, and the
worst pace over any one-second stretch.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import threading
import time

from .load import ROOT, paced_speed

SAMPLE_S = 0.25  # the running sessions' status is read this often during the storm
WORST_OVER_S = 1.0  # the worst pace is taken over stretches this long
STEADY_S = 3.0  # after the storm, the running sessions' pace with every new arm playing too


# --- the child process: tabs ------------------------------------------------------------------------
def _wait_all(tabs, timeout: float) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end and not all(t.working() is not None or t.refused for t in tabs):
        time.sleep(0.02)


def _tabs_main(url: str, running: int, tabs: int, within: float, timeout: float) -> int:
    """Open ``running`` tabs, print 'ready'; on 'go' open the storm; print its report; on 'close' exit."""
    from .wsclient import TabPool

    pool = TabPool()
    first = [pool.open(url) for _ in range(running)]
    _wait_all(first, 60.0)
    print(json.dumps({"ready": [t.working() for t in first]}), flush=True)
    sys.stdin.readline()  # "go"
    t0 = time.perf_counter()
    frames0 = [len(t.state.frames) for t in first]
    storm = []
    for i in range(tabs):
        due = t0 + (i * within / (tabs - 1) if tabs > 1 else 0.0)
        time.sleep(max(0.0, due - time.perf_counter()))
        storm.append(pool.open(url))
    _wait_all(storm, timeout)
    wall = time.perf_counter() - t0
    report = {
        "storm_s": wall,
        "tabs": [{"working_s": t.working(), "refused": t.refused, "working_kb": t.state.working_bytes / 1024,
                  "connected_s": (t.state.connected_at - t.state.opened_at) if t.state.connected_at else None,
                  "opened_s": t.state.opened_at - t0}
                 for t in storm],
        "running_tab_frames_per_s": [(len(t.state.frames) - f) / wall for t, f in zip(first, frames0)],
    }
    print(json.dumps(report), flush=True)
    sys.stdin.readline()  # "close"
    pool.close_all()
    return 0


# --- the server side ----------------------------------------------------------------------------------
class _Sampler(threading.Thread):
    """Reads the running sessions' status every SAMPLE_S until stopped."""

    def __init__(self, sessions: dict):
        super().__init__(name="storm-sampler", daemon=True)
        self.sessions, self.samples = sessions, []  # (wall, {id: status})
        self._stop_ev = threading.Event()

    def run(self) -> None:
        while not self._stop_ev.is_set():
            self.samples.append((time.perf_counter(), {k: s.loop.status() for k, s in self.sessions.items()}))
            self._stop_ev.wait(SAMPLE_S)

    def stop(self) -> list:
        self._stop_ev.set()
        self.join(5.0)
        return self.samples


def worst_pace(samples: list, over_s: float = WORST_OVER_S) -> dict:
    """Per session, the lowest paced speed over any stretch of at least ``over_s`` between samples."""
    worst: dict = {}
    for i, (w0, st0) in enumerate(samples):
        j = next((j for j in range(i + 1, len(samples)) if samples[j][0] - w0 >= over_s), None)
        if j is None:
            break
        w1, st1 = samples[j]
        for k in st0:
            worst[k] = min(worst.get(k, float("inf")), paced_speed(st0[k], st1[k], w1 - w0))
    return worst


def run_storm(tabs: int = 30, within: float = 5.0, running: int = 2, max_sessions: int | None = None,
              controller: str = "epc", timeout: float = 60.0, arrivals_play: bool = True) -> dict:
    """Serve, open ``running`` tabs and play them, then the storm of ``tabs``; the report dict.

    ``arrivals_play=False``: the new arms arrive paused, so the running ones feel the cost of the
    arrivals alone, not that of more arms playing (the machine's capacity: ``armlab bench``)."""
    from ..lab.app import LabApp

    load0 = os.getloadavg()
    app = LabApp(port=0, controller=controller, mode="sandbox", autoplay=arrivals_play,
                 max_sessions=max_sessions or (tabs + running)).start()
    child = subprocess.Popen([sys.executable, "-m", "armlab.harness.storm", "--tabs-only", app.url,
                              str(running), str(tabs), str(within), str(timeout)],
                             stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        ready = json.loads(child.stdout.readline())["ready"]
        sessions = app.sessions()
        for s in sessions.values():
            s.loop.set_program("steps", other_deg=30.0, period_s=4.0)
            s.loop.play()
        time.sleep(1.0)
        sampler = _Sampler(sessions)
        sampler.start()
        time.sleep(2 * SAMPLE_S)
        st0, w0, c0 = {k: s.loop.status() for k, s in sessions.items()}, time.perf_counter(), time.process_time()
        child.stdin.write("go\n")
        child.stdin.flush()
        storm = json.loads(child.stdout.readline())
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
        st1 = {k: s.loop.status() for k, s in sessions.items()}
        time.sleep(STEADY_S)  # every arm now plays: the pace the same sessions keep without arrivals
        w2, st2 = time.perf_counter(), {k: s.loop.status() for k, s in sessions.items()}
        samples = sampler.stop()
        built = len(app.sessions())
        child.stdin.write("close\n")
        child.stdin.flush()
        child.wait(60)
    finally:
        if child.poll() is None:
            child.kill()
        app.stop()
    per = storm["tabs"]
    times = [t["working_s"] for t in per if t["working_s"] is not None]
    during = [st for w, st in samples if w0 <= w <= w0 + wall]
    samples = [(w, st) for w, st in samples if w <= w0 + wall]  # the worst 1 s: during the storm
    return {
        "tabs": tabs, "within_s": within, "running": running, "max_sessions": app.max_sessions,
        "controller": controller, "arrivals_play": arrivals_play, "cpus": os.cpu_count(),
        "load_average_before": [round(x, 2) for x in load0],
        "load_average_after": [round(x, 2) for x in os.getloadavg()],
        "running_ready_s": [round(x, 2) if x is not None else None for x in ready],
        "working": len(times), "refused": sum(t["refused"] for t in per), "server_refused": app.refused,
        "never_working": sum(t["working_s"] is None and not t["refused"] for t in per),
        "time_to_working_s": ({"min": round(min(times), 2), "median": round(statistics.median(times), 2),
                               "max": round(max(times), 2)} if times else None),
        "time_to_working_each_s": [None if t["working_s"] is None else round(t["working_s"], 2) for t in per],
        "first_page_kb": round(statistics.median(t["working_kb"] for t in per), 1),
        "storm_wall_s": round(wall, 2), "sessions_at_end": built,
        "server_cpu_cores": round(cpu / wall, 2),
        "running_paced_speed": [round(paced_speed(st0[k], st1[k], wall), 3) for k in st0],
        "running_worst_1s_pace": [round(v, 3) for v in worst_pace(samples).values()],
        "running_dropped_sim_s": [round(st1[k].dropped_s - st0[k].dropped_s, 3) for k in st0],
        "running_paced_speed_after": [round(paced_speed(st1[k], st2[k], w2 - w0 - wall), 3) for k in st0],
        "running_dropped_sim_s_after": [round(st2[k].dropped_s - st1[k].dropped_s, 3) for k in st0],
        "running_kept_playing": all(st[k].playing and not st[k].paused_reason for st in during + [st1] for k in st),
        "running_tab_frames_per_s": [round(x, 1) for x in storm["running_tab_frames_per_s"]],
    }


def format_storm(r: dict) -> str:
    t = r["time_to_working_s"]
    shown = "—" if t is None else f"slowest {t['max']:.2f} s · median {t['median']:.2f} s · fastest {t['min']:.2f} s"
    return "\n".join([
        f"lab storm: {r['tabs']} tabs opening within {r['within_s']:g} s "
        f"({'playing' if r['arrivals_play'] else 'paused'} on arrival) while {r['running']} arms run "
        f"(max {r['max_sessions']} sessions, {r['cpus']} CPUs, load average before "
        f"{' '.join(f'{x:.2f}' for x in r['load_average_before'])})",
        f"  time to a working lab   {shown}",
        f"  worked / refused / never  {r['working']} / {r['refused']} / {r['never_working']}"
        f"  (each tab received {r['first_page_kb']:g} KB until its lab worked)",
        f"  running sessions        paced speed {r['running_paced_speed']}, worst 1 s {r['running_worst_1s_pace']}, "
        f"dropped {r['running_dropped_sim_s']} s, kept playing: {r['running_kept_playing']}",
        f"  ... the {STEADY_S:g} s after   paced speed {r['running_paced_speed_after']}, dropped "
        f"{r['running_dropped_sim_s_after']} s (no arrivals: "
        f"{'every arm playing, the machine' if r['arrivals_play'] else 'the new arms paused, the running'}'s pace)",
        f"  running tabs' frames/s  {r['running_tab_frames_per_s']}",
        f"  server CPU              {r['server_cpu_cores']:.2f} cores over {r['storm_wall_s']:g} s",
    ])


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--tabs-only"]:
        return _tabs_main(argv[1], int(argv[2]), int(argv[3]), float(argv[4]), float(argv[5]))
    ap = argparse.ArgumentParser(prog="python -m armlab.harness.storm", description=__doc__.split("\n")[0])
    ap.add_argument("--tabs", type=int, default=30)
    ap.add_argument("--within", type=float, default=5.0, help="seconds over which the tabs open")
    ap.add_argument("--running", type=int, default=2, help="arms already playing before the storm")
    ap.add_argument("--max-sessions", type=int, default=None, help="default: tabs + running")
    ap.add_argument("--controller", default="epc")
    ap.add_argument("--timeout", type=float, default=60.0, help="seconds to wait after the last tab opened")
    ap.add_argument("--arrivals-paused", action="store_true",
                    help="new arms arrive paused: the cost of arriving alone, not of more arms playing")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    if a.tabs < 1 or a.within < 0 or a.running < 0:
        print("storm: --tabs must be at least 1, --within and --running not negative", file=sys.stderr)
        return 2
    r = run_storm(a.tabs, a.within, a.running, a.max_sessions, a.controller, a.timeout, not a.arrivals_paused)
    print(json.dumps(r, indent=2) if a.json else format_storm(r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
