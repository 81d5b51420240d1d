"""The lab server: a viser page showing the arm (centre), plots (left) and controls (right).

:class:`LabApp` wires a :class:`LabLoop` to the scene, plots and controls. A pump thread reads
the loop's published status and redraws: the scene at 40 Hz, plots at 13 Hz, text at 5 Hz.
It never touches the simulation — only snapshots and the run record.
"""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path

import viser

from ..plant import load_model
from .gui import LabControls
from .loop import LabLoop
from .plots import LivePlots
from .scene import MujocoScene

SCENE_HZ = 40.0  # aim above the 30 Hz promise: a busy machine delays some frames
PLOT_EVERY = 3  # scene frames per plot update (13 Hz)
TEXT_EVERY = 8  # scene frames per status/metrics text update (5 Hz)
LIVE_WINDOW_S = 10.0  # rolling plot window while the arm runs live
STATIC_DIR = Path(__file__).resolve().parents[2] / "static"


def format_metrics(m: dict | None) -> str:
    if m is None:
        return "*Step-response metrics appear once the arm answers a step (not for the sine program).*"

    def f(key, unit="", digits=2):
        v = m.get(key)
        return "—" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.{digits}f}{unit}"

    return (
        "| rise 10–90 % | settle 2 % | settle ±0.5° | overshoot | oscillations | steady error |\n"
        "|---|---|---|---|---|---|\n"
        f"| {f('rise_time_s', ' s')} | {f('settling_time_s', ' s')} | {f('settling_time_abs_s', ' s')} "
        f"| {f('overshoot_pct', ' %', 1)} | {m.get('oscillations', '—')} | {f('steady_state_error_deg', '°')} |"
    )


def _sweep_panel(server: viser.ViserServer, loop: LabLoop, panel):
    """The Sweep tab beside the plots, when this build has it (``armlab.lab.sweep_tab``)."""
    try:
        from .sweep_tab import SweepPanel
    except ImportError:
        return None
    with panel.add_tab("Sweep", viser.Icon.GRID_DOTS):
        return SweepPanel(server, loop)


class LabApp:
    """One lab server. ``start()`` then ``url``; ``stop()`` ends every thread it started."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8080, values: dict | None = None,
                 controller: str = "constant", model_path: str | Path | None = None):
        self.loop = LabLoop(values, controller, model_path)
        self.server = viser.ViserServer(host=host, port=port, label="armlab", verbose=False)
        try:
            self.server.gui.configure_theme(control_width="large", show_share_button=False,
                                            brand_color=(217, 72, 15))
            self.server.gui.main_panel.dock_right()
            self.server.gui.main_panel.set_width(400)  # the tab strip fits on one line
            model, index = load_model(model_path)  # the scene's own copy: kinematics only
            self.scene = MujocoScene(self.server, model, index)
            self.server.gui.add_markdown("**armlab** · a muscle-driven elbow")
            self.controls = LabControls(self.server, self.loop, STATIC_DIR)
            panel = self.server.gui.add_panel()
            with panel.add_tab("Plots", viser.Icon.CHART_LINE):
                self.metrics_md = self.server.gui.add_markdown(format_metrics(None))
                self.plots = LivePlots(self.server)
            self.sweep = _sweep_panel(self.server, self.loop, panel)
            panel.dock_left()
            panel.set_width(520)
        except BaseException:  # don't leave a listening server behind a failed start
            self.server.stop()
            raise
        self.frames = 0  # scene frames sent
        self.plot_updates = 0
        self._stop = threading.Event()
        self._pump = threading.Thread(target=self._run, name="armlab-pump", daemon=True)
        self._drawn = (-1, -1, None)  # (status version, record length, baseline) last plotted

    @property
    def port(self) -> int:
        return self.server.get_port()

    @property
    def url(self) -> str:
        host = self.server.get_host()
        shown = "127.0.0.1" if host in ("0.0.0.0", "", "localhost") else host
        return f"http://{shown}:{self.port}"

    def start(self) -> "LabApp":
        self.loop.start()
        self._pump.start()
        return self

    def stop(self) -> None:
        """Stop the pump, the simulation and the server; safe to call twice."""
        self._stop.set()
        if self._pump.is_alive():
            self._pump.join(5.0)
        if self.sweep is not None:
            self.sweep.close()
        self.loop.stop()
        self.server.stop()

    # --- the pump thread ---------------------------------------------------------------------------
    def _run(self) -> None:
        period = 1.0 / SCENE_HZ
        next_t = time.perf_counter()
        last_version = -1
        n = 0
        while not self._stop.is_set():
            try:
                status = self.loop.status()
                if status.version != last_version:
                    last_version = status.version
                    self._draw_scene(status)
                if n % PLOT_EVERY == 0:
                    self._draw_plots(status)
                if n % TEXT_EVERY == 0:
                    self.controls.sync(status)
                    metrics = format_metrics(self.loop.step_metrics())
                    if metrics != self.metrics_md.content:
                        self.metrics_md.content = metrics
                    if self.sweep is not None:
                        self.sweep.sync()
                    for ev in self.loop.pop_events():
                        self.controls.notify_all(ev.title, ev.message, ev.kind)
            except Exception as exc:  # a drawing problem must not stop the lab
                print(f"armlab lab: redraw failed: {type(exc).__name__}: {exc}")
            n += 1
            next_t += period
            delay = next_t - time.perf_counter()
            if delay < -period:  # fell behind (busy machine): skip, don't burst
                next_t = time.perf_counter()
            self._stop.wait(max(delay, 0.0))

    def _draw_scene(self, s) -> None:
        v = s.values
        payload = v.get("payload_kg", 0.0) + v.get("model_error.payload_kg", 0.0)
        self.scene.update(s.snapshot.angle, math.radians(s.target_deg), s.snapshot.activation, payload > 0)
        self.frames += 1

    def _draw_plots(self, s) -> None:
        baseline = self.loop.baseline()
        key = (s.version, len(self.loop.record), id(baseline))
        if key[1:] == self._drawn[1:]:
            return  # nothing new to show
        self._drawn = key
        last = None if s.whole_run or s.trial_running else int(
            LIVE_WINDOW_S / (self.loop.dt * self.loop.record_every)) + 1
        columns, rows = self.loop.record.table(last)
        self.plots.show(columns, rows, baseline)
        self.plot_updates += 1
