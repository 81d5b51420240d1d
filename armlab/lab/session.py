"""One lab session: a simulation and the page that shows it (scene, plots, controls, metrics).

A session is built on a *target*: the server (shared mode — every browser sees and controls the
same arm) or one client (sandbox mode — that tab only). It owns its :class:`LabLoop`; ``draw_*``
are called by the app's pump thread and read only snapshots and the run record.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import viser

from ..plant import plant_values
from . import page_hook
from .gui import LabControls
from .loop import LabLoop
from .plots import MAX_POINTS, LivePlots
from .runs import RunShelf
from .scene import MujocoScene
from .sweep_tab import SweepPanel
from .tune_tab import TunePanel

LIVE_WINDOW_S = 10.0  # rolling plot window while the arm runs live
BEAT_S = 1.0  # wall seconds between heartbeats to the page (it reports a silence of 3 s)
TRY_FIRST = ("**Try this first:** drag *Target angle* (Run → Target) and watch the arm and the "
             "angle plot follow; then *Push the arm* (Run → Disturbance).")


NOT_SETTLED = ("— : not settled within the run so far (or undefined: no step, no rise). "
               "Bands: 2 % of the step, ±0.5°.")


def _shown(m: dict, key: str, unit: str = "", digits: int = 2) -> str:
    v = m.get(key)
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "—"
    return f"{v:.{digits}f}{unit}" if isinstance(v, float) else f"{v}{unit}"


def _metrics_row(name: str, m: dict | None, push: dict | None, pushes: bool) -> str:
    m = m or {}
    cells = [_shown(m, "rise_time_s", " s"), _shown(m, "settling_time_s", " s"),
             _shown(m, "settling_time_abs_s", " s"), _shown(m, "overshoot_pct", " %", 1),
             _shown(m, "oscillations"), _shown(m, "steady_state_error_deg", "°")]
    if pushes:
        cells += ([_shown(push, "peak_deviation_deg", "°"), _shown(push, "recovery_time_s", " s")]
                  if push is not None else ["", ""])
    return f"| {name.replace('|', '/')} | " + " | ".join(cells) + " |"


def format_metrics(m: dict | None, push: dict | None = None, runs=()) -> str:
    """The metrics table: a row per kept run, then the live run (its step measured up to a push,
    if one came; the push measured on its own)."""
    if m is None and push is None and not runs:
        return "*Step-response metrics appear once the arm answers a step (not for the sine program).*"
    pushes = push is not None or any(r.push is not None for r in runs)  # push columns only then
    text = ("| run | rise 10–90 % | settle 2 % | settle ±0.5° | overshoot | oscillations | steady error "
            + ("| push peak | push recovery " if pushes else "") + "|\n|" + "---|" * (9 if pushes else 7) + "\n")
    text += "\n".join([_metrics_row(r.name, r.metrics, r.push, pushes) for r in runs]
                      + [_metrics_row("**live**", m, push, pushes)])
    if "—" in text:
        text += f"\n\n*{NOT_SETTLED}*"
    if push is not None:
        text += "\n\n*A push is measured on its own: the step columns stop where it began.*"
    return text


class LabSession:
    """A loop and its page on ``target`` (a ViserServer or a ClientHandle); ``close()`` frees it."""

    def __init__(self, target, loop: LabLoop, model, index, static_dir: Path, camera=None,
                 plot_points: int = MAX_POINTS, room=None, defaults: tuple[dict | None, str] | None = None):
        # ``room``, ``defaults``: a shared arm's who-changed-what notices and its Reset to defaults
        self.target, self.loop, self.room = target, loop, room
        self.scene = MujocoScene(target, model, index, camera=camera)
        gui = target.gui
        gui.add_html(page_hook.hook_html())
        self._beat = 0
        self._beat_at = 0.0
        self.beat_html = gui.add_html(page_hook.beat_html(0))
        gui.add_markdown("**armlab** · a muscle-driven elbow")
        gui.add_markdown(TRY_FIRST)
        self.runs = RunShelf()
        self.controls = LabControls(target, loop, static_dir, self.runs, room=room, defaults=defaults)
        panel = gui.add_panel()
        with panel.add_tab("Plots", viser.Icon.CHART_LINE) as plots_tab:
            self.metrics_md = gui.add_markdown(format_metrics(None))
            self.plots = LivePlots(target, max_points=plot_points, initial=loop.record.table(),
                                   container=plots_tab)
        with panel.add_tab("Sweep", viser.Icon.GRID_DOTS):
            self.sweep = SweepPanel(target, loop)
        with panel.add_tab("Tune", viser.Icon.WAND):
            self.tune = TunePanel(target, loop, self.runs)
        panel.dock_left()
        panel.set_width(520)
        self.frames = 0  # scene frames sent
        self.plot_updates = 0
        self.skipped = 0  # pump rounds not drawn: the tab had not taken the last ones (app, backlog)
        self.owed = False  # a round was skipped: the next one draws plots and text too
        self._last_version = -1  # status version of the last scene frame
        self._plotted = (-1, -1)  # (status version, kept runs' version) last plotted
        self._live_rows = int(LIVE_WINDOW_S / (loop.dt * loop.record_every)) + 1
        self.closed = False
        self._grab_offset: dict[int, float] = {}  # client id → pointer angle − arm angle at grab
        self.scene.on_drag(self._on_drag)

    def _on_drag(self, event) -> None:
        """Pointer held on the arm: pull it toward the pointer (the loop applies the torque)."""
        try:
            if event.phase == "end":
                self._grab_offset.pop(event.client_id, None)
                self.loop.drag(None)
                return
            if event.phase == "start":
                grabbed = self.scene.angle_of(event.start_position)
                self._grab_offset[event.client_id] = grabbed - self.loop.status().snapshot.angle
            offset = self._grab_offset.get(event.client_id)
            if offset is not None:
                self.loop.drag(self.scene.angle_of(event.end_position) - offset)
        except Exception as exc:  # a gesture must not take the page down
            print(f"armlab lab: drag not applied: {type(exc).__name__}: {exc}")

    # --- the pump thread ---------------------------------------------------------------------------
    def draw_scene(self) -> None:
        """Send a scene frame if the simulation published something new since the last one."""
        s = self.loop.status()
        if s.version == self._last_version:
            return
        self._last_version = s.version
        payload = plant_values(s.values)["payload_kg"]  # what the simulated hand carries
        if self.scene.update(s.snapshot.angle, math.radians(s.target_deg), s.snapshot.activation, payload > 0,
                             payload_unknown=s.values.get("model_error.payload_kg", 0.0) > 0):
            self.frames += 1  # the arm moved (a still arm sends nothing)

    def draw_plots(self) -> None:
        s = self.loop.status()
        key = (s.version, self.runs.version)  # the loop publishes a new version whenever the run changes
        if key == self._plotted:
            return  # nothing new to show
        self._plotted = key
        last = None if s.whole_run or s.trial_running else self._live_rows
        columns, rows = self.loop.record.table(last)
        self.plots.show(columns, rows, [r for r in self.runs.runs() if r.visible], live=last is not None)
        self.plot_updates += 1

    def draw_text(self) -> None:
        """Status line, metrics, sweep and tune progress and the loop's events (as notifications)."""
        now = time.monotonic()
        if now - self._beat_at >= BEAT_S:
            self._beat_at, self._beat = now, self._beat + 1
            self.beat_html.content = page_hook.beat_html(self._beat)
        self.controls.sync(self.loop.status())
        metrics = format_metrics(self.loop.step_metrics(), self.loop.disturbance_metrics(), self.runs.runs())
        if metrics != self.metrics_md.content:
            self.metrics_md.content = metrics
        self.sweep.sync()
        self.tune.sync()
        for ev in self.loop.pop_events():
            self.controls.notify_all(ev.title, ev.message, ev.kind)
        if self.room is not None:
            self.room.tick()

    # --- lifecycle ---------------------------------------------------------------------------------
    def close(self) -> None:
        """Stop the simulation thread, the sweep and the tune; safe to call twice.

        The page's handles die with a client's connection (viser drops a disconnected client's
        GUI and scene); for a server target they stay until the server stops.
        """
        if self.closed:
            return
        self.closed = True
        self.controls.close()
        self.sweep.close()
        self.tune.close()
        self.loop.stop()
