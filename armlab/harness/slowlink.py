"""A tab on a slow network among ordinary ones: is its backlog bounded, do the others keep pace?

    python -m armlab.harness.slowlink --rate 4096 --seconds 15
    python -m armlab.harness.slowlink --witnesses 4 --rate 2048 --seconds 20 --json

The server runs here; the tabs in a child process. ``--witnesses`` ordinary tabs and one
:class:`~armlab.harness.wsclient.SlowTab` connect, every arm plays a step program, then four
phases: a control, the slow tab reading as fast as it can for ``--seconds`` (what the machine's
own load costs the others); it reads ``--rate`` bytes/s for ``--seconds``; it stops reading for
``--seconds``; it reads as fast as it can until its status line shows the arm's current
simulated time again (or ``--seconds`` pass). Reported per phase: the most bytes queued on the server for the slow tab
(asyncio's buffer and the kernel's send queue, :func:`armlab.lab.backlog.unsent_bytes`), the
messages waiting in viser's queue for it, the frames it received; for the ordinary sessions their
paced speed and the simulated time they dropped; the pump rounds dropped for the slow tab; and
how long the slow tab took, once reading again, to show the current heartbeat.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

from .load import ROOT, paced_speed, rss_mb

SAMPLE_S = 0.1
PHASES = ("control", "slow", "stalled", "resumed")
CURRENT_S = 1.0  # a status line this close to the arm's simulated time is current


# --- the child process: tabs ------------------------------------------------------------------------
def _tabs_main(url: str, witnesses: int, rate: float) -> int:
    """Open the tabs, print 'ready'; then obey 'slow', 'pause', 'resume', 'report', 'close' on stdin."""
    from .wsclient import SlowTab, TabPool

    pool = TabPool()
    tabs = [pool.open(url) for _ in range(witnesses)]
    slow = pool.open(url, SlowTab(url, rate=0.0))  # its first page and the control phase at full speed
    end = time.monotonic() + 60
    while time.monotonic() < end and not all(t.working() is not None for t in tabs + [slow]):
        time.sleep(0.05)
    print(json.dumps({"ready": [t.working() for t in tabs + [slow]]}), flush=True)
    for line in sys.stdin:
        cmd = line.strip()
        if cmd == "slow":
            slow.rate = rate
        elif cmd == "pause":
            slow.pause()
        elif cmd == "resume":
            slow.resume(0.0)
        elif cmd == "report":
            print(json.dumps({"frames": len(slow.state.frames), "bytes": slow.state.bytes_in,
                              "shown_t": slow.shown_time(), "closed": slow.state.closed,
                              "witness_frames": [len(t.state.frames) for t in tabs]}), flush=True)
        elif cmd == "close":
            break
    pool.close_all()
    return 0


# --- the server side ----------------------------------------------------------------------------------
def _queued(app, cid: int) -> tuple[int, int]:
    """(bytes on the server not yet taken by the tab, messages in viser's queue for it)."""
    from ..lab.backlog import unsent_bytes

    state = app.server._websock_server._client_state_from_id.get(cid)  # viser 1.1.1, as backlog.py
    return unsent_bytes(app.server, cid), (len(state.message_buffer.message_from_id) if state else 0)


def run_slowlink(witnesses: int = 2, rate: float = 4096.0, seconds: float = 15.0,
                 controller: str = "epc") -> dict:
    """Serve, run the three phases (see the module doc); the report dict."""
    from ..lab.app import LabApp

    load0 = os.getloadavg()
    app = LabApp(port=0, controller=controller, mode="sandbox", max_sessions=witnesses + 1).start()
    child = subprocess.Popen([sys.executable, "-m", "armlab.harness.slowlink", "--tabs-only", app.url,
                              str(witnesses), str(rate)],
                             stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=ROOT)

    def ask(cmd: str):
        child.stdin.write(cmd + "\n")
        child.stdin.flush()
        return json.loads(child.stdout.readline()) if cmd == "report" else None

    phases = {}
    try:
        json.loads(child.stdout.readline())  # ready
        deadline = time.monotonic() + 30
        while len(app.sessions()) < witnesses + 1 and time.monotonic() < deadline:
            time.sleep(0.05)
        sessions = app.sessions()
        slow_id = max(sessions)  # the slow tab connected last
        slow_session = sessions[slow_id]
        others = {k: s for k, s in sessions.items() if k != slow_id}
        for s in sessions.values():
            s.loop.set_program("steps", other_deg=30.0, period_s=4.0)
            s.loop.play()
        time.sleep(1.0)
        rss0 = rss_mb()
        for name in PHASES:
            if name == "slow":
                ask("slow")
            elif name == "stalled":
                ask("pause")
            elif name == "resumed":
                ask("resume")
            st0, w0, c0 = {k: s.loop.status() for k, s in others.items()}, time.perf_counter(), time.process_time()
            tab0, skipped0 = ask("report"), getattr(slow_session, "skipped", 0)
            most_bytes = most_msgs = 0
            caught_up_s = None
            while time.perf_counter() - w0 < seconds:
                time.sleep(SAMPLE_S)
                b, m = _queued(app, slow_id)
                most_bytes, most_msgs = max(most_bytes, b), max(most_msgs, m)
                if name == "resumed":
                    tab = ask("report")
                    now = slow_session.loop.status().snapshot.time
                    if tab["shown_t"] is not None and tab["shown_t"] >= now - CURRENT_S:
                        caught_up_s = time.perf_counter() - w0
                        break
            wall, cpu = time.perf_counter() - w0, time.process_time() - c0
            st1, tab1 = {k: s.loop.status() for k, s in others.items()}, ask("report")
            phases[name] = {
                "seconds": round(wall, 2), "server_cpu_cores": round(cpu / wall, 2),
                "max_queued_kb": round(most_bytes / 1024, 1), "max_queued_messages": most_msgs,
                "slow_tab_frames_per_s": round((tab1["frames"] - tab0["frames"]) / wall, 1),
                "slow_tab_kb_per_s": round((tab1["bytes"] - tab0["bytes"]) / wall / 1024, 1),
                "slow_tab_behind_s": (None if tab1["shown_t"] is None else
                                      round(slow_session.loop.status().snapshot.time - tab1["shown_t"], 2)),
                "rounds_dropped_for_slow_tab": getattr(slow_session, "skipped", 0) - skipped0,
                "others_paced_speed": [round(paced_speed(st0[k], st1[k], wall), 3) for k in others],
                "others_dropped_sim_s": [round(st1[k].dropped_s - st0[k].dropped_s, 3) for k in others],
                "others_kept_playing": all(st1[k].playing and not st1[k].paused_reason for k in others),
                "others_tab_frames_per_s": [round((b - a) / wall, 1) for a, b in
                                            zip(tab0["witness_frames"], tab1["witness_frames"])],
            }
            if name == "resumed":
                phases[name]["caught_up_s"] = None if caught_up_s is None else round(caught_up_s, 2)
        slow_closed = ask("report")["closed"]
        rss1 = rss_mb()
        ask("close")
        child.wait(30)
    finally:
        if child.poll() is None:
            child.kill()
        app.stop()
    return {"witnesses": witnesses, "rate_bytes_per_s": rate, "phase_s": seconds, "controller": controller,
            "cpus": os.cpu_count(), "load_average_before": [round(x, 2) for x in load0],
            "slow_tab_disconnected": slow_closed, "server_rss_growth_mb": round(rss1 - rss0, 1),
            "phases": phases}


def format_slowlink(r: dict) -> str:
    lines = [f"lab slow link: 1 tab reading {r['rate_bytes_per_s']:g} B/s among {r['witnesses']} ordinary "
             f"ones, {r['phase_s']:g} s a phase ({r['cpus']} CPUs, load average before "
             f"{' '.join(f'{x:.2f}' for x in r['load_average_before'])})"]
    for name, p in r["phases"].items():
        lines.append(
            f"  {name:8s} queued for it at most {p['max_queued_kb']:g} KB + {p['max_queued_messages']} messages; "
            f"it got {p['slow_tab_frames_per_s']:g} frames/s ({p['slow_tab_kb_per_s']:g} KB/s), showed the arm "
            f"{p['slow_tab_behind_s']} s behind, {p['rounds_dropped_for_slow_tab']} rounds dropped; "
            f"others {p['others_paced_speed']} x real time, dropped {p['others_dropped_sim_s']} s, "
            f"{p['others_tab_frames_per_s']} frames/s; server CPU {p['server_cpu_cores']:g} cores"
            + (f"; current again after {p['caught_up_s']} s" if "caught_up_s" in p else ""))
    lines.append(f"  slow tab disconnected: {r['slow_tab_disconnected']}; server memory +{r['server_rss_growth_mb']:g} MB")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--tabs-only"]:
        return _tabs_main(argv[1], int(argv[2]), float(argv[3]))
    ap = argparse.ArgumentParser(prog="python -m armlab.harness.slowlink", description=__doc__.split("\n")[0])
    ap.add_argument("--witnesses", type=int, default=2, help="ordinary tabs beside the slow one")
    ap.add_argument("--rate", type=float, default=4096.0, help="bytes/s the slow tab reads")
    ap.add_argument("--seconds", type=float, default=15.0, help="length of each phase")
    ap.add_argument("--controller", default="epc")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    if a.witnesses < 1 or a.rate <= 0 or a.seconds <= 0:
        print("slowlink: --witnesses must be at least 1, --rate and --seconds positive", file=sys.stderr)
        return 2
    r = run_slowlink(a.witnesses, a.rate, a.seconds, a.controller)
    print(json.dumps(r, indent=2) if a.json else format_slowlink(r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
