"""The lab's Sweep tab: a small grid in the background, its heat map, and one-click loading.

Builds on :class:`BackgroundSweep` (no viser there). The trials run in a worker process, so the
live arm keeps real time; a row loads into the live arm through the loop's ``set_params``, the
same command path as a preset.
"""

from __future__ import annotations

import math
import threading

import numpy as np
import viser

from .. import params as P
from ..controllers import parameter_matters
from ..sweep import Axis
from ..sweep_file import METRIC_COLUMNS, draw_results
from .notify import tell
from .loop import LabLoop
from .sweep_runner import MAX_TRIALS, BackgroundSweep

NONE = "(none)"
METRICS = tuple(m for m in METRIC_COLUMNS if m not in ("diverged", "final_angle_deg"))


def _names(controller: str) -> tuple[str, ...]:
    return tuple(p.name for p in P.PARAMS if parameter_matters(p.name, controller))


def _row_text(axes: list[Axis], metric: str, row: list) -> str:
    point = ", ".join(f"{a.name}={v:g}" for a, v in zip(axes, row))
    value = row[len(axes) + METRIC_COLUMNS.index(metric)]
    shown = "none" if value is None else f"{value:.4g}"
    return f"{point} → {metric} {shown}"


class SweepPanel:
    """Controls, progress and result of the lab's sweep, inside the current GUI container."""

    def __init__(self, server: viser.ViserServer | viser.ClientHandle, loop: LabLoop):
        self.server, self.loop = server, loop
        self.runner = BackgroundSweep()
        self._controller: str | None = None  # the controller the current sweep ran
        self._shown_rows = -1
        # the pump's sync and the metric dropdown's callback refresh from different threads: one
        # at a time, so a refresh that returns early has found the result already drawn
        self._refresh_lock = threading.RLock()
        gui = server.gui
        self._names_for = loop.status().controller  # the controller the name lists are for
        names = _names(self._names_for)
        first = "fepc.k_l" if "fepc.k_l" in names else "friction_loss"
        gui.add_markdown(f"Run the current controller over a grid (at most {MAX_TRIALS} trials) "
                         "while the arm keeps running; then load the best setting. Only parameters "
                         "the controller or the plant use are offered.")
        self.axis_inputs = []
        for k, (default, lo, hi, n) in enumerate(((first, 0.0, 2.0, 5), (NONE, 0.0, 1.0, 1))):
            with gui.add_folder(f"Parameter {k + 1}"):
                name = gui.add_dropdown("Name", (NONE, *names) if k else names,
                                        initial_value=default if default in names or default == NONE else names[0])
                start = gui.add_number("From", lo, step=0.001)
                stop = gui.add_number("To", hi, step=0.001)
                count = gui.add_number("Points", n, min=1, max=MAX_TRIALS, step=1)
            self.axis_inputs.append((name, start, stop, count))
            name.on_update(lambda e: self._warn())
        self.warning = gui.add_markdown("")
        self.duration = gui.add_number("Trial length (s)", 5.0, min=0.1, max=30.0, step=0.1)
        self.metric = gui.add_dropdown("Rank by", METRICS, initial_value="settling_time_s")
        buttons = gui.add_button_group("Sweep", ("Run sweep", "Cancel"))
        buttons.on_click(lambda e: self._on_button(e))
        self.progress = gui.add_progress_bar(0.0)
        self.status = gui.add_markdown("")
        self.image = gui.add_image(np.full((48, 64, 3), 255, np.uint8), label="Result", visible=False)
        self.best = gui.add_dropdown("Result rows (best first)", ("(no results yet)",))
        load = gui.add_button("Load into the live arm", icon=viser.Icon.ARROW_BIG_DOWN_LINES)
        load.on_click(lambda e: self._on_load(e))
        self.metric.on_update(lambda e: self._refresh(force=True))

    def _idle(self) -> list[str]:
        """The chosen parameters that cannot change a run of the current controller."""
        controller = self.loop.status().controller
        return [n.value for n, *_ in self.axis_inputs
                if n.value in P.BY_NAME and not parameter_matters(n.value, controller)]

    def _warn(self) -> str:
        idle = self._idle()
        text = (f"⚠ **{', '.join(idle)}** has no effect on `{self.loop.status().controller}`: "
                "every point of the sweep would be the same run." if idle else "")
        if self.warning.content != text:
            self.warning.content = text
        return text

    def _follow_controller(self) -> None:
        """Offer the parameters of the controller now in use (kept: a choice that no longer applies)."""
        controller = self.loop.status().controller
        if controller == self._names_for:
            return
        self._names_for = controller
        names = _names(controller)
        for k, (name, *_) in enumerate(self.axis_inputs):
            keep = () if name.value in names or name.value == NONE else (name.value,)
            name.options = ((NONE,) if k else ()) + keep + names
        self._warn()

    def _axes(self) -> list[Axis]:
        axes = []
        for name, start, stop, count in self.axis_inputs:
            if name.value == NONE:
                continue
            n = min(max(1, int(count.value)), MAX_TRIALS + 1)  # a crafted count must not size an array
            p = P.BY_NAME.get(name.value)
            if p is None:
                raise P.ParamError(f"unknown parameter '{str(name.value)[:40]}'")
            lo, hi = P.check_value(p.name, start.value), P.check_value(p.name, stop.value)
            axes.append(Axis(p.name, tuple(float(x) for x in np.linspace(lo, hi, n))))
        if len({a.name for a in axes}) != len(axes):
            raise P.ParamError("sweep two different parameters")
        return axes

    def _on_button(self, event) -> None:
        if event.target.value == "Cancel":
            self.runner.cancel()
            return
        try:
            s = self.loop.status()
            self.runner.start(s.controller, self._axes(), s.values, float(self.duration.value))
            self._controller = s.controller
            warning = self._warn()
            if warning:
                tell(event.client, "Sweep started, but", warning.replace("**", "").replace("`", "").lstrip("⚠ "),
                     "yellow")
        except P.ParamError as exc:
            tell(event.client, "Sweep not started", str(exc), "yellow")
            return
        self._shown_rows = -1

    def _on_load(self, event) -> None:
        state = self.runner.state()
        rows = self.runner.ranked(self.metric.value, state)
        texts = [_row_text(state.axes, self.metric.value, r) for r in rows]
        if self.best.value not in texts:
            return
        row = rows[texts.index(self.best.value)]
        chosen = {a.name: v for a, v in zip(state.axes, row)}
        try:
            self.loop.set_params({**self.loop.status().values, **chosen}, self._controller)
        except P.ParamError as exc:
            tell(event.client, "Not loaded", str(exc), "red")

    def sync(self) -> None:
        """Called from the app's pump thread: progress and, when rows change, the result."""
        with self._refresh_lock:  # the tests' sync and the pump's, one at a time
            self._follow_controller()
        self._refresh()

    def _refresh(self, force: bool = False) -> None:
        with self._refresh_lock:
            self._refresh_locked(force)

    def _refresh_locked(self, force: bool) -> None:
        s = self.runner.state()
        if s.total:
            self.progress.value = 100.0 * s.done / s.total
        text = (f"Running: {s.done}/{s.total} trials…" if s.running else
                f"{s.done}/{s.total} trials" + (f" in {s.wall_s:.1f} s" if s.wall_s else "")
                + (f" — {s.error}" if s.error else "") if s.total else "")
        if self.status.content != text:
            self.status.content = text
        if s.done == self._shown_rows and not force:
            return
        self._shown_rows = s.done
        if not s.rows:
            return
        metric = self.metric.value
        ranked = self.runner.ranked(metric, s)
        options = tuple(_row_text(s.axes, metric, r) for r in ranked[:50])
        self.best.options = options
        self.best.value = options[0]
        if len(s.axes) <= 2:
            header = [a.name for a in s.axes] + METRIC_COLUMNS
            data = np.array([[math.nan if x is None else float(x) for x in r[: len(header)]] for r in s.rows],
                            dtype=float)
            fig = draw_results(s.axes, header, data, metric)
            fig.canvas.draw()
            self.image.image = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
            self.image.visible = True

    def close(self) -> None:
        self.runner.close()
