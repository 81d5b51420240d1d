"""Soak test: tabs joining and leaving, controls changing every second, for minutes.

    python -m armlab.harness.soak --minutes 10 --clients 8            # sandbox mode (default)
    python -m armlab.harness.soak --minutes 10 --clients 8 --mode shared

The server runs here; a child process keeps ``clients`` stand-in tabs open
(:mod:`armlab.harness.wsclient`), and every second one tab moves a random slider to a random value
in its range (or plays, resets, runs a short trial, downloads the run), while every few seconds a
tab closes and a new one opens. Reported: tracebacks printed by the server (callbacks, loops,
redraws), resident memory after warm-up and at the end, and what is left once every tab has gone
(sessions, loop threads in the group, lab threads).
"""

from __future__ import annotations

import argparse
import io
import json
import random
import statistics
import subprocess
import sys
import threading
import time

from .load import ROOT, rss_mb

ACTIONS_PER_S = 1.0
CHURN_EVERY_S = 3.0  # a tab leaves and another joins


# --- the child process: churning tabs ------------------------------------------------------------
def _tabs_main(url: str, clients: int, seconds: float, seed: int) -> int:
    from .wsclient import TabPool

    rng = random.Random(seed)
    pool = TabPool()
    tabs = [pool.open(url) for _ in range(clients)]
    counts = {"opened": clients, "closed": 0, "actions": 0, "failed_actions": 0}
    end = time.monotonic() + seconds
    next_churn = time.monotonic() + CHURN_EVERY_S
    while time.monotonic() < end:
        time.sleep(1.0 / ACTIONS_PER_S)
        ready = [t for t in tabs if t.find("Play") or t.find("Pause")]  # the arm runs on arrival
        if ready:
            try:
                pool.call(_act(rng.choice(ready), rng), timeout=10)
                counts["actions"] += 1
            except Exception:  # a tab the server dropped, or a page still arriving
                counts["failed_actions"] += 1
        if time.monotonic() >= next_churn:
            next_churn += CHURN_EVERY_S
            leaving = tabs.pop(rng.randrange(len(tabs)))
            pool.close(leaving)
            counts["closed"] += 1
            tabs.append(pool.open(url))
            counts["opened"] += 1
    for t in tabs:
        pool.close(t)
        counts["closed"] += 1
    pool.close_all()
    print(json.dumps(counts), flush=True)
    return 0


async def _act(tab, rng: random.Random) -> None:
    """One thing a student does: mostly a slider, sometimes a button."""
    roll = rng.random()
    if roll < 0.1:
        await tab.click("Play" if tab.find("Play") else "Pause")
    elif roll < 0.15:
        await tab.click("Step · reset", "Reset")
    elif roll < 0.18:
        await tab.click("Run trial")
    elif roll < 0.2:
        await tab.click("Download run (CSV)")
    else:
        sliders = [g for g in list(tab.state.gui.values()) if g.kind == "GuiSliderMessage"]
        g = rng.choice(sliders)
        lo, hi = float(g.props["min"]), float(g.props["max"])
        await tab.set_value(g.props["label"], round(rng.uniform(lo, hi), 3), "GuiSliderMessage")


# --- the server side ----------------------------------------------------------------------------------
class _TracebackCounter(io.TextIOBase):
    """Passes text to the real stderr, counting tracebacks (what viser and the loop print)."""

    def __init__(self, inner):
        self.inner, self.count, self.first = inner, 0, ""
        self._lock = threading.Lock()

    def write(self, text: str) -> int:
        with self._lock:
            if "Traceback (most recent call last)" in text:
                self.count += 1
            if self.count and len(self.first) < 4000:
                self.first += text
        return self.inner.write(text)

    def flush(self) -> None:
        self.inner.flush()


def _lab_threads() -> list[str]:
    return sorted(t.name for t in threading.enumerate() if t.name.startswith("armlab-"))


def lab_rss_mb(app) -> float:
    """Resident memory of the lab: its process and, with sandbox engine "process", the loop process."""
    pid = getattr(app.group, "pid", None)
    try:
        return rss_mb() + (rss_mb(pid) if pid is not None else 0.0)
    except OSError:  # the loop process has ended
        return rss_mb()


def run_soak(seconds: float = 600.0, clients: int = 8, mode: str = "sandbox", seed: int = 1,
             warmup_s: float | None = None, sample_s: float = 5.0) -> dict:
    """Serve, churn ``clients`` tabs for ``seconds``; the report dict (see the module doc)."""
    from ..lab.app import LabApp

    warmup = warmup_s if warmup_s is not None else min(120.0, 0.25 * seconds)
    threads_before = _lab_threads()
    counter = _TracebackCounter(sys.stderr)
    sys.stderr = counter
    rss = []  # (seconds since start, MB)
    try:
        app = LabApp(port=0, controller="epc", mode=mode, max_sessions=max(40, 2 * clients)).start()
        t0 = time.monotonic()
        child = subprocess.Popen([sys.executable, "-m", "armlab.harness.soak", "--tabs-only", app.url, str(clients),
                                  str(seconds), str(seed)], stdout=subprocess.PIPE, text=True, cwd=ROOT)
        peak_sessions = 0
        while child.poll() is None:
            time.sleep(sample_s if seconds > 30 else 1.0)
            rss.append((time.monotonic() - t0, lab_rss_mb(app)))
            peak_sessions = max(peak_sessions, len(app.sessions()))
        tabs = json.loads(child.stdout.read().strip().splitlines()[-1])
        drained = _wait(lambda: len(app.sessions()) == (1 if mode == "shared" else 0), 20)
        left = {"sessions": len(app.sessions()) - (1 if mode == "shared" else 0),
                "group_loops": len(app.group) if app.group is not None else 0}
        rss_end_connected = rss[-1][1] if rss else lab_rss_mb(app)
        from ..lab.memory import release_freed_memory
        release_freed_memory()
        time.sleep(2.0)  # the loop process hands back its own a second after the last arm left
        rss_idle = lab_rss_mb(app)  # every tab gone: what the churn left in the process
        app.stop()
        left["lab_threads"] = [n for n in _wait_threads(threads_before)]
    finally:
        sys.stderr = counter.inner
    after_warmup = [mb for t, mb in rss if t >= warmup] or [rss_mb()]
    # The trend, not the swing: sessions come and go, so single samples swing by a session's
    # worth; compare the median of the first and the last minute after warm-up.
    window = max(1, int(60.0 / (sample_s if seconds > 30 else 1.0)))
    trend = statistics.median(after_warmup[-window:]) - statistics.median(after_warmup[:window])
    return {
        "mode": mode, "clients": clients, "seconds": seconds, "warmup_s": warmup, "tabs": tabs,
        "peak_sessions": peak_sessions, "drained": drained,
        "tracebacks": counter.count, "first_traceback": counter.first[:2000],
        "rss_mb_at_warmup": round(after_warmup[0], 1), "rss_mb_max_after_warmup": round(max(after_warmup), 1),
        "rss_mb_end": round(rss_end_connected, 1),
        "rss_mb_idle_after": round(rss_idle, 1),
        "rss_growth_after_warmup_mb": round(max(after_warmup) - after_warmup[0], 1),
        "rss_trend_mb": round(trend, 1),
        "left_behind": left,
    }


def _wait(pred, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end and not pred():
        time.sleep(0.1)
    return pred()


def _wait_threads(before: list[str], timeout: float = 10.0) -> list[str]:
    """Lab threads still running that were not there before (given time to end)."""
    def extra():
        now = _lab_threads()
        for n in before:
            if n in now:
                now.remove(n)
        return now
    _wait(lambda: not extra(), timeout)
    return extra()


def format_soak(r: dict) -> str:
    t = r["tabs"]
    left = r["left_behind"]
    return "\n".join([
        f"lab soak: {r['mode']} mode, {r['clients']} tabs for {r['seconds'] / 60:g} min "
        f"({t['opened']} opened, {t['closed']} closed, {t['actions']} actions, "
        f"{t['failed_actions']} not delivered), peak {r['peak_sessions']} sessions",
        f"  tracebacks printed by the server   {r['tracebacks']}",
        f"  resident memory                    {r['rss_mb_at_warmup']} MB after {r['warmup_s']:g} s warm-up, "
        f"max {r['rss_mb_max_after_warmup']} MB after, {r['rss_mb_end']} MB at the end, "
        f"{r['rss_mb_idle_after']} MB once every tab had gone",
        f"  growth after warm-up               {r['rss_trend_mb']} MB, median of the last minute minus the "
        f"first (target <= 20); highest sample {r['rss_growth_after_warmup_mb']} MB above the first",
        f"  left behind once all tabs closed   {left['sessions']} sessions, {left['group_loops']} loops "
        f"in the group, threads {left['lab_threads'] or 'none'}",
    ] + ([f"  first traceback:\n{r['first_traceback']}"] if r["tracebacks"] else []))


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--tabs-only"]:
        return _tabs_main(argv[1], int(argv[2]), float(argv[3]), int(argv[4]))
    ap = argparse.ArgumentParser(prog="python -m armlab.harness.soak", description=__doc__.split("\n")[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--clients", type=int, default=8)
    ap.add_argument("--mode", choices=("shared", "sandbox"), default="sandbox")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    r = run_soak(60.0 * a.minutes, a.clients, a.mode, a.seed)
    print(json.dumps(r, indent=2) if a.json else format_soak(r))
    ok = not r["tracebacks"] and not any(r["left_behind"].values())
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
