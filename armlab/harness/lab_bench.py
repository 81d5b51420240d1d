"""The lab's own figures with one client connected: pace, frame and plot rates, CPU share.

``lab_bench()`` starts a lab on a free port, connects headless Chromium to it when Playwright
and Chromium are present (else it measures with no browser and says so), plays the arm at
several speeds and reports what it achieved. CPU share is this process's CPU time over wall
time (the simulation, the redraw pump and viser; the browser is another process).
"""

from __future__ import annotations

import os
import statistics
import time
from contextlib import contextmanager
from pathlib import Path

from .load import paced_speed

CHROMIUM = os.environ.get("ARMLAB_CHROMIUM", "/usr/bin/chromium")
FLAGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--no-first-run"]
KEEPS_PACE = 0.98  # achieved / asked speed counted as keeping pace


@contextmanager
def _browser_client(url: str):
    """A headless Chromium tab on ``url``; yields a short description, or why there is none."""
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        yield None, "no client (playwright not installed)"
        return
    if not Path(CHROMIUM).exists():
        yield None, f"no client (no Chromium at {CHROMIUM})"
        return
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
        page = browser.new_page(viewport={"width": 1600, "height": 950})
        page.armlab_bytes_in = 0  # websocket bytes the page received (counted as they arrive)

        def count(frame) -> None:
            page.armlab_bytes_in += len(frame if isinstance(frame, (bytes, bytearray)) else frame.encode())

        page.on("websocket", lambda ws: ws.on("framereceived", count))
        page.goto(url)
        try:
            yield page, "headless Chromium (software WebGL)"
        finally:
            browser.close()


def _measure(app, seconds: float, page=None) -> dict:
    """Play for ``seconds`` of wall time; what the loop and the pump did meanwhile (and the
    bytes the browser ``page`` received: Playwright counts them only while it is waited on)."""
    loop = app.loop
    if page is not None:
        page.wait_for_timeout(1)  # count what arrived before the start
    st0, f0, p0 = loop.status(), app.frames, app.plot_updates
    b0 = getattr(page, "armlab_bytes_in", 0)
    w0, c0 = time.perf_counter(), time.process_time()
    if page is not None:
        page.wait_for_timeout(1000 * seconds)
    else:
        time.sleep(seconds)
    w1, c1 = time.perf_counter(), time.process_time()
    st1 = loop.status()
    wall = w1 - w0
    tab_kb = (page.armlab_bytes_in - b0) / wall / 1024 if page is not None else None
    return {
        "tab_kbytes_per_s": round(tab_kb, 1) if tab_kb is not None else None,
        "sim_per_wall": paced_speed(st0, st1, wall),
        "raw_sim_per_wall": (st1.snapshot.time - st0.snapshot.time) / wall,
        "dropped_s": st1.dropped_s - st0.dropped_s,
        "frames_per_s": (app.frames - f0) / wall,
        "plot_updates_per_s": (app.plot_updates - p0) / wall,
        "cpu_share": (c1 - c0) / wall,
    }


def _param_latency_ms(loop, samples: int = 40) -> list[float]:
    """Wall time from a GUI-style set_param call until the loop thread has applied it."""
    loop.flush()
    loop.latencies_ms.clear()
    for i in range(samples):
        loop.set_param("target_deg", 60.0 + (i % 2) * 10.0 + i * 0.01)
        time.sleep(0.05)  # the browser sends at most one update per 50 ms per control
    loop.flush()
    return list(loop.latencies_ms)[:samples]


def lab_bench(seconds: float = 3.0, speeds: tuple[float, ...] = (1.0, 2.0, 5.0, 10.0),
              controller: str = "epc", use_browser: bool = True) -> dict:
    """Measure the lab with one client: real-time factor at ×1, highest speed that keeps pace,
    scene frames/s, plot updates/s, server CPU share, parameter-change latency."""
    from ..lab.app import LabApp

    app = LabApp(port=0, controller=controller).start()
    try:
        with (_browser_client(app.url) if use_browser else _no_client()) as (page, client):
            if page is not None:
                deadline = time.monotonic() + 30
                while not app.server.get_clients() and time.monotonic() < deadline:
                    time.sleep(0.05)
            loop = app.loop
            loop.set_program("steps", other_deg=30.0, period_s=4.0)  # keep the arm moving
            loop.play()
            per_speed = {}
            for speed in speeds:
                loop.set_speed(speed)
                loop.flush()
                time.sleep(0.3)  # let the pace settle after the change
                m = _measure(app, seconds, page)
                m["achieved_speed"] = m.pop("sim_per_wall")
                m["keeps_pace"] = m["achieved_speed"] >= KEEPS_PACE * speed
                per_speed[speed] = m
            loop.set_speed(1.0)
            latency = _param_latency_ms(loop)
            capacity = _full_speed(loop)
            browser_fps = None
            if page is not None:
                browser_fps = page.evaluate(
                    "() => new Promise(r => { let n = 0; const t0 = performance.now();"
                    " const f = () => { n++; if (performance.now() - t0 < 2000) requestAnimationFrame(f);"
                    " else r(n / ((performance.now() - t0) / 1000)); }; requestAnimationFrame(f); })")
            clients = len(app.server.get_clients())
    finally:
        app.stop()
    at1 = per_speed.get(1.0) or next(iter(per_speed.values()))
    kept = [s for s, m in per_speed.items() if m["keeps_pace"]]
    return {
        "client": client,
        "clients_connected": clients,
        "controller": controller,
        "seconds_per_speed": seconds,
        "realtime_factor_x1": round(at1["achieved_speed"], 4),
        "highest_speed_keeping_pace": max(kept) if kept else None,
        "scene_frames_per_s": round(at1["frames_per_s"], 1),
        "plot_updates_per_s": round(at1["plot_updates_per_s"], 1),
        "browser_kbytes_per_s_x1": at1["tab_kbytes_per_s"],  # websocket bytes the Chromium tab received
        "server_cpu_share_x1": round(at1["cpu_share"], 3),
        "browser_render_fps": round(browser_fps, 1) if browser_fps else None,
        "full_speed_trial_x": round(capacity, 1),
        "param_latency_ms_median": round(statistics.median(latency), 2),
        "param_latency_ms_p95": round(sorted(latency)[int(0.95 * (len(latency) - 1))], 2),
        "param_latency_ms_max": round(max(latency), 2),
        "per_speed": {f"x{s:g}": {k: (round(v, 3) if isinstance(v, float) else v) for k, v in m.items()}
                      for s, m in per_speed.items()},
    }


def _full_speed(loop, seconds: float = 5.0) -> float:
    """Simulated seconds per wall second of Run trial (no pacing): the loop's headroom."""
    loop.flush()
    t0 = time.perf_counter()
    loop.run_trial(seconds)
    loop.flush(timeout=120.0)
    return seconds / (time.perf_counter() - t0)


@contextmanager
def _no_client():
    yield None, "no client (browser not requested)"


def format_lab_bench(r: dict) -> str:
    lines = [
        f"lab bench ({r['client']}, {r['clients_connected']} client(s), controller {r['controller']})",
        f"  real-time factor at x1       {r['realtime_factor_x1']:.4f}  (target >= 0.99)",
        f"  highest speed keeping pace   x{r['highest_speed_keeping_pace']} (the slider's maximum is x10)",
        f"  Run trial (unpaced)          x{r['full_speed_trial_x']} real time",
        f"  scene frames/s               {r['scene_frames_per_s']}",
        f"  plot updates/s               {r['plot_updates_per_s']}",
        *([f"  data received by the browser {r['browser_kbytes_per_s_x1']} KB/s at x1 (websocket bytes)"]
          if r.get("browser_kbytes_per_s_x1") is not None else []),
        f"  server CPU share at x1       {100 * r['server_cpu_share_x1']:.1f} % of one core",
        f"  parameter change -> loop     median {r['param_latency_ms_median']} ms, "
        f"95 % {r['param_latency_ms_p95']} ms, max {r['param_latency_ms_max']} ms",
    ]
    if r.get("browser_render_fps"):
        lines.append(f"  browser render fps           {r['browser_render_fps']}")
    for s, m in r["per_speed"].items():
        lines.append(f"  {s:>5}: achieved x{m['achieved_speed']:.3f}, {m['frames_per_s']} frames/s, "
                     f"{m['plot_updates_per_s']} plots/s, CPU {100 * m['cpu_share']:.0f} %"
                     f"{'' if m['keeps_pace'] else '  (falls behind)'}")
    return "\n".join(lines)


if __name__ == "__main__":
    import json
    import sys

    result = lab_bench()
    print(json.dumps(result, indent=2) if "--json" in sys.argv else format_lab_bench(result))
