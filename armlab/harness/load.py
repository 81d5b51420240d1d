"""Load test: N stand-in tabs on one lab server; what each session and each tab achieved.

    python -m armlab.harness.load --mode sandbox --clients 16 --seconds 30
    python -m armlab.harness.load --mode shared --clients 30 --seconds 30

The server runs in this process; the tabs (:mod:`armlab.harness.wsclient`, viser's wire protocol
without rendering) run in a child process, so the CPU figures are the server's alone. Every
session plays EPC on a step program (the arm keeps moving). Reported: per session the achieved
real-time factor (simulated s per wall s, a backlog still to be simulated counted in); per tab
scene frames/s (also while the arm moves: a still arm sends none), plot refreshes/s and the
websocket bytes received (the first tab's split by what they carry: plot data, scene, text);
server CPU (share of one core; 2.0 = both cores of this machine) in all, by thread, and per
simulated second of one session (comparable on a busy machine), the load average, and
resident memory.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import re
import sys
import threading
import time

from ..lab import ENGINES

WARMUP_S = 3.0
ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the checkout


def rss_mb(pid: int | str = "self") -> float:
    """Resident memory of a process in MB (Linux /proc)."""
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def process_cpu_s(pid: int | None) -> float:
    """CPU seconds (user + system) used so far by process ``pid`` (Linux /proc); 0 when None."""
    if pid is None:
        return 0.0
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def thread_cpu_s() -> dict[str, float]:
    """CPU seconds used so far by this process's Python threads, summed by name (a pool's
    numbered workers, e.g. ThreadPoolExecutor-0_3, as one)."""
    out: dict[str, float] = {}
    for t in threading.enumerate():
        try:
            cpu = time.clock_gettime(time.pthread_getcpuclockid(t.ident))
        except (OSError, AttributeError, TypeError):  # gone meanwhile, or not Linux
            continue
        name = re.sub(r"[-_]?\d+(_\d+)?$", "", t.name) or t.name
        out[name] = out.get(name, 0.0) + cpu
    return out


def moving_rate(times: list[float], gap_s: float = 0.25) -> float:
    """Frames per second while the arm moves: a still arm sends no frames, so the pauses (gaps
    longer than ``gap_s``) are left out of the time."""
    steps = [b - a for a, b in zip(times, times[1:]) if b - a <= gap_s]
    return len(steps) / sum(steps) if steps and sum(steps) > 0 else 0.0


# --- the child process: tabs ------------------------------------------------------------------------
def _tabs_main(url: str, n: int) -> int:
    """Open ``n`` tabs; on stdin 'mark' start counting, on 'report' print rates and exit."""
    from .wsclient import TabPool

    pool = TabPool()
    tabs = [pool.open(url, count_kinds=(i == 0)) for i in range(n)]  # one tab says what the bytes carry
    print("opened", flush=True)
    marks = None
    for line in sys.stdin:
        cmd = line.strip()
        if cmd == "mark":
            marks = (time.perf_counter(), time.process_time(),
                     [(len(t.state.frames), len(t.state.plots), t.state.bytes_in) for t in tabs],
                     dict(tabs[0].state.bytes_by_kind) if tabs else {})
        elif cmd == "report":
            w0, c0, counts, kinds0 = marks
            wall, cpu = time.perf_counter() - w0, time.process_time() - c0
            per = [{"frames_per_s": round((len(t.state.frames) - f) / wall, 1),
                    "moving_frames_per_s": round(moving_rate(t.state.frames[f:]), 1),
                    "plots_per_s": round((len(t.state.plots) - p) / wall, 1),
                    "kbytes_per_s": round((t.state.bytes_in - b) / wall / 1024, 1),
                    "full": bool(t.state.modals)}
                   for t, (f, p, b) in zip(tabs, counts)]
            kinds = {k: round((v - kinds0.get(k, 0)) / wall / 1024, 2)
                     for k, v in (tabs[0].state.bytes_by_kind.items() if tabs else ())}
            kinds = dict(sorted(((k, v) for k, v in kinds.items() if v > 0), key=lambda kv: -kv[1]))
            print(json.dumps({"tabs": per, "client_cpu": round(cpu / wall, 3), "kinds": kinds}), flush=True)
            break
    pool.close_all()
    return 0


# --- the server side ----------------------------------------------------------------------------------
def paced_speed(s0, s1, wall: float) -> float:
    """Simulated s per wall s between two statuses ``wall`` seconds apart. A backlog within
    MAX_LAG_S is simulated on the next ticks, so the pace is the simulated time plus the change
    in backlog; only what was dropped counts against it."""
    return ((s1.snapshot.time - s0.snapshot.time) + (s1.lag_s - s0.lag_s)) / wall


def run_load(mode: str = "sandbox", clients: int = 16, seconds: float = 30.0,
             controller: str = "epc", max_sessions: int | None = None, engine: str = "process") -> dict:
    """Serve, connect ``clients`` tabs, play every session, measure ``seconds``; a report dict."""
    from ..lab.app import LabApp

    rss0 = rss_mb()
    app = LabApp(port=0, controller=controller, mode=mode, engine=engine,
                 max_sessions=max_sessions or max(clients, 1)).start()
    child = subprocess.Popen([sys.executable, "-m", "armlab.harness.load", "--tabs-only", app.url, str(clients)],
                             stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                             cwd=ROOT)
    try:
        child.stdout.readline()  # "opened"
        want = min(clients, app.max_sessions) if mode == "sandbox" else 1
        deadline = time.monotonic() + 60 + clients
        while time.monotonic() < deadline and (
                len(app.sessions()) < want or len(app.server.get_clients()) < clients):
            time.sleep(0.1)
        joined = len(app.server.get_clients())
        sessions = app.sessions()
        for s in sessions.values():
            s.loop.set_program("steps", other_deg=30.0, period_s=4.0)
            s.loop.play()
        time.sleep(WARMUP_S)
        child.stdin.write("mark\n")
        child.stdin.flush()
        st0 = {k: s.loop.status() for k, s in sessions.items()}
        f0 = {k: (s.frames, s.plot_updates) for k, s in sessions.items()}
        loops_pid = getattr(app.group, "pid", None)  # the loop process (engine "process")
        w0, c0, th0, load0 = time.perf_counter(), time.process_time(), thread_cpu_s(), os.getloadavg()
        l0 = process_cpu_s(loops_pid)
        time.sleep(seconds)
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
        loops_cpu = process_cpu_s(loops_pid) - l0
        th1, load1 = thread_cpu_s(), os.getloadavg()
        st1 = {k: s.loop.status() for k, s in sessions.items()}
        child.stdin.write("report\n")
        child.stdin.flush()
        tabs = json.loads(child.stdout.readline())
        rtf = {k: paced_speed(st0[k], st1[k], wall) for k in sessions}
        sent = {k: ((s.frames - f0[k][0]) / wall, (s.plot_updates - f0[k][1]) / wall / 4)
                for k, s in sessions.items()}
        dropped = {k: st1[k].dropped_s - st0[k].dropped_s for k in sessions}
        sim_s = sum(st1[k].snapshot.time - st0[k].snapshot.time for k in sessions)
        rss1 = rss_mb()
        passes = list(app.pump_passes)
    finally:
        if child.poll() is None:
            child.stdin.close()
            child.wait(30)
        app.stop()
    per_tab = tabs["tabs"]
    served = [t for t in per_tab if not t["full"]]

    def spread(xs):
        xs = list(xs)
        return {"min": round(min(xs), 3), "median": round(statistics.median(xs), 3),
                "max": round(max(xs), 3)} if xs else None

    return {
        "mode": mode, "clients": clients, "clients_connected": joined, "sessions": len(sessions),
        "refused_full": app.refused, "seconds": seconds, "controller": controller, "cpus": os.cpu_count(),
        "engine": engine if mode == "sandbox" else "thread",
        "realtime_factor": spread(rtf.values()),
        "realtime_factor_per_session": [round(v, 3) for v in rtf.values()],
        "sessions_at_x1": sum(v >= 0.98 for v in rtf.values()),
        "dropped_sim_s_total": round(sum(dropped.values()), 3),
        "server_frames_per_s_per_session": spread(f for f, _ in sent.values()),
        "server_plot_refreshes_per_s_per_session": spread(p for _, p in sent.values()),
        "tab_frames_per_s": spread(t["frames_per_s"] for t in served),
        "tab_frames_per_s_while_moving": spread(t["moving_frames_per_s"] for t in served),
        "tab_plots_per_s": spread(t["plots_per_s"] for t in served),
        "tab_kbytes_per_s": spread(t["kbytes_per_s"] for t in served),
        "tab_kbytes_per_s_by_kind": tabs.get("kinds", {}),  # the first tab's, split by what they carry
        # the pump's passes over every tab: wall ms and its own CPU ms (the rest it waited)
        "pump_pass_ms": spread(1000 * w for w, _ in passes),
        "pump_pass_cpu_ms": spread(1000 * c for _, c in passes),
        "server_cpu_cores": round(cpu / wall, 3),  # the lab's own process (pages; the arms too unless engine "process")
        "loop_process_cpu_cores": round(loops_cpu / wall, 3),  # engine "process": the arms' process
        "lab_cpu_cores": round((cpu + loops_cpu) / wall, 3),  # both: what the lab costs the machine
        "lab_cpu_ms_per_session_sim_s": round(1000 * (cpu + loops_cpu) / max(sim_s, 1e-9), 2),
        "server_cpu_cores_per_session": round(cpu / wall / max(len(sessions), 1), 4),
        # per simulated second of one session: what a session costs at x1 however busy the machine
        # (a starved run simulates less and draws less; this figure stays comparable)
        "server_cpu_ms_per_session_sim_s": round(1000 * cpu / max(sim_s, 1e-9), 2),
        "server_cpu_ms_per_session_sim_s_by_thread": dict(sorted(
            ((k, round(1000 * (v - th0.get(k, 0.0)) / max(sim_s, 1e-9), 2)) for k, v in th1.items()
             if v - th0.get(k, 0.0) > 0.005 * wall), key=lambda kv: -kv[1])),
        "server_cpu_cores_by_thread": dict(sorted(
            ((k, round((v - th0.get(k, 0.0)) / wall, 3)) for k, v in th1.items() if v - th0.get(k, 0.0) > 0.005 * wall),
            key=lambda kv: -kv[1])),
        "load_average_1min": [round(load0[0], 2), round(load1[0], 2)],
        "client_process_cpu_cores": tabs["client_cpu"],
        "server_rss_mb": round(rss1, 1),
        "server_rss_growth_mb": round(rss1 - rss0, 1),
    }


def format_load(r: dict) -> str:
    def s(d, unit=""):
        return "—" if d is None else f"min {d['min']:g}{unit} · median {d['median']:g}{unit} · max {d['max']:g}{unit}"

    return "\n".join([
        f"lab load: {r['mode']} mode, {r['clients']} tabs ({r['clients_connected']} connected, "
        f"{r['sessions']} sessions, {r['refused_full']} told the lab is full), {r['seconds']:g} s, "
        f"controller {r['controller']}, simulation on {r['engine']}, {r['cpus']} CPUs",
        f"  real-time factor per session  {s(r['realtime_factor'])}  ({r['sessions_at_x1']}/{r['sessions']} at >= 0.98)",
        f"    each session               {' '.join(f'{v:.3f}' for v in r['realtime_factor_per_session'])}",
        f"  simulated time dropped       {r['dropped_sim_s_total']:g} s in all",
        f"  scene frames/s at each tab   {s(r['tab_frames_per_s'])}",
        f"    while the arm moves        {s(r['tab_frames_per_s_while_moving'])}",
        f"  plot refreshes/s at each tab {s(r['tab_plots_per_s'])}",
        f"  data received per tab        {s(r['tab_kbytes_per_s'], ' KB/s')}",
        f"    of which (first tab)       {', '.join(f'{k} {v:g}' for k, v in r['tab_kbytes_per_s_by_kind'].items())} KB/s",
        f"  frames/s sent per session    {s(r['server_frames_per_s_per_session'])}",
        f"  pump pass over every tab     {s(r['pump_pass_ms'], ' ms')} (its CPU {s(r['pump_pass_cpu_ms'], ' ms')})",
        f"  server CPU                   {r['server_cpu_cores']:.2f} cores, {r['server_cpu_cores_per_session']:.4f} per session "
        f"(tabs' process: {r['client_process_cpu_cores']:.2f})",
        f"  loop process CPU             {r['loop_process_cpu_cores']:.2f} cores; the lab in all "
        f"{r['lab_cpu_cores']:.2f} cores, {r['lab_cpu_ms_per_session_sim_s']:g} ms per session-second",
        f"    by thread                  {', '.join(f'{k} {v:g}' for k, v in r['server_cpu_cores_by_thread'].items())}",
        f"  server CPU per session       {r['server_cpu_ms_per_session_sim_s']:g} ms per simulated s "
        f"({', '.join(f'{k} {v:g}' for k, v in r['server_cpu_ms_per_session_sim_s_by_thread'].items())})",
        f"  load average (1 min)         {r['load_average_1min'][0]:g} at the start, {r['load_average_1min'][1]:g} at the end",
        f"  server memory                {r['server_rss_mb']:.0f} MB resident (+{r['server_rss_growth_mb']:.0f} MB)",
    ])


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--tabs-only"]:
        return _tabs_main(argv[1], int(argv[2]))
    ap = argparse.ArgumentParser(prog="python -m armlab.harness.load", description=__doc__.split("\n")[0])
    ap.add_argument("--mode", choices=("shared", "sandbox"), default="sandbox")
    ap.add_argument("--clients", type=int, default=16)
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--controller", default="epc")
    ap.add_argument("--max-sessions", type=int, default=None)
    ap.add_argument("--engine", choices=ENGINES, default="process",
                    help="sandbox: the arms in a loop process of their own (default), on one thread "
                         "of the lab's process, or a thread each")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    r = run_load(a.mode, a.clients, a.seconds, a.controller, a.max_sessions, a.engine)
    print(json.dumps(r, indent=2) if a.json else format_load(r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
