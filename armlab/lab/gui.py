"""The lab's control panel, generated from the parameter declarations.

Every slider comes from ``armlab.params.PARAMS`` (label with unit, range as marks, description
as hint). Callbacks only validate and queue commands on the :class:`LabLoop`; the panel learns
what happened from the loop's status (see :meth:`LabControls.sync`).
"""

from __future__ import annotations

import html
import math
import re
import threading
import time
from pathlib import Path

import viser

from .. import params as P
from ..controllers import CONTROLLERS, in_plant_groups
from ..controllers.gsc import BANDS
from . import exchange, page_hook
from .loop import SPEED_RANGE, TRIAL_RANGE_S, LabLoop, LabStatus
from .program import PROGRAMS
from .runs import RunShelf, csv_name, table_csv
from .notify import audience, send_download, tell
from .runs_panel import KeptRunsPanel

# Friendlier labels for the two parameters a newcomer touches first.
LABELS = {"target_deg": "Target angle", "initial_deg": "Initial angle"}
GROUP_TITLES = {
    "target": "Target",
    "plant": "Plant",
    "model_error": "EPC model error (what EPC is not told)",
    "activation": "Activation (both muscles)",
    "muscle.flexor": "Flexor (brachialis)",
    "muscle.extensor": "Extensor (triceps long head)",
    "constant": "Constant excitations",
    "epc": "EPC",
    "gsc": "GSC gain bands",
    "fepc": "FEPC length feedback",
    "scheme": "Segmented scheme",
}
UNIT_SUFFIXES = ("_deg", "_s", "_kg", "_pct", "_deg_s")
NO_PRESET = "(choose a preset)"


def param_label(p: P.Param) -> str:
    """'Target angle (deg)', 'max isometric force (N)': the name after its group prefix, with unit."""
    text = LABELS.get(p.name)
    if text is None:
        text = p.name.split(".", 1)[1] if "." in p.name else p.name
        for suffix in sorted(UNIT_SUFFIXES, key=len, reverse=True):
            if text.endswith(suffix):
                text = text[: -len(suffix)]
                break
        if not ("_" in text and len(text) <= 5):  # a short name is a symbol (k_l, e_fix): keep it
            text = text.replace(".", " ").replace("_", " ")
            text = text[:1].upper() + text[1:]
    return text if p.unit == "-" else f"{text} ({p.unit})"


def group_home(group: str) -> str:
    """Which tab a parameter group lives in."""
    if group == "target":
        return "run"
    if group in ("plant", "model_error"):
        return "plant"
    if group == "activation" or group.startswith("muscle."):
        return "muscles"
    return "controller"


def load_help(static_dir: Path) -> str:
    path = static_dir / "help.md"
    return path.read_text() if path.is_file() else f"(help text not found: {path})"


class LabControls:
    """Builds the control panel and keeps it in step with the loop."""

    def __init__(self, server: viser.ViserServer | viser.ClientHandle, loop: LabLoop, static_dir: Path,
                 runs: RunShelf | None = None, room=None, defaults: tuple[dict | None, str] | None = None):
        # ``server``: where the panel is built — the server's GUI (shared by every browser) or
        # one client's (that tab only). ``runs``: the session's kept runs. ``room`` (shared arm):
        # told who changed what (:class:`armlab.lab.roles.Room`). ``defaults`` (values,
        # controller): the server's starting setting, which *Reset to defaults* brings back.
        self.server, self.loop = server, loop
        self.room, self.defaults = room, defaults
        self.runs = runs if runs is not None else RunShelf()
        self._closing = threading.Event()
        # the preset picked: name, values, controller, and the loop's setting count before it applied
        self._preset_applied: tuple[str, dict, str, int] | None = None
        status = loop.status()
        self.shown: dict[str, float] = dict(status.values)  # what the sliders say
        self._lock = threading.RLock()  # reverting a refused value re-enters _on_param
        self._setting = status.setting
        self.params: dict[str, viser.GuiInputHandle] = {}
        self.folders: dict[str, viser.GuiFolderHandle] = {}
        gui = server.gui

        # html, not markdown: the page script marks it "disconnected" when the server is gone
        self.status_md = gui.add_html("")
        tabs = gui.add_tab_group()
        with tabs.add_tab("Run", viser.Icon.PLAYER_PLAY):
            self._build_run()
        with tabs.add_tab("Controller", viser.Icon.ADJUSTMENTS):
            self._build_controller(status.controller)
        with tabs.add_tab("Arm", viser.Icon.BARBELL):
            with gui.add_folder("Muscles"):
                self._build_groups("muscles")
            with gui.add_folder("Plant"):
                self._build_groups("plant")
        with tabs.add_tab("Presets", viser.Icon.FILE):
            self._build_presets()
            self._build_lessons()
            self._build_files()
        with tabs.add_tab("Help", viser.Icon.HELP):
            gui.add_markdown(load_help(static_dir))
        self._show_controller_groups(status.controller)

    # --- building ------------------------------------------------------------------------------
    def _build_run(self) -> None:
        gui = self.server.gui
        self.play_btn = gui.add_button("Play", icon=viser.Icon.PLAYER_PLAY, color="green")
        self.play_btn.on_click(lambda _: self._toggle_play())
        row = gui.add_button_group("Step · reset", ("Step 1 ms", "Reset"))
        row.on_click(lambda e: self.loop.step(1) if e.target.value == "Step 1 ms" else self.loop.reset())
        if self.defaults is not None:  # a shared arm: a newcomer finds the last person's edits
            restore = gui.add_button("Reset to defaults", icon=viser.Icon.RESTORE,
                                     hint="everyone's arm back to the server's starting values and controller")
            restore.on_click(lambda e: self._restore_defaults(e))
        lo, hi = SPEED_RANGE
        self.speed = speed = gui.add_slider("Speed (× real time)", min=lo, max=hi, step=0.1, initial_value=1.0,
                               marks=((lo, f"{lo:g}"), (1.0, "1"), (5.0, "5"), (hi, f"{hi:g}")),
                               hint="simulated seconds per wall-clock second")
        speed.on_update(lambda e: self._guard(e, self.loop.set_speed, speed.value))
        lo, hi = TRIAL_RANGE_S
        self.trial_len = gui.add_number("Trial length (s)", 5.0, min=lo, max=hi, step=0.1)
        self._kept_trial_len = 5.0
        self.trial_len.on_update(lambda e: self._on_trial_len(e))
        trial = gui.add_button("Run trial", icon=viser.Icon.PLAYER_TRACK_NEXT,
                               hint="reset, simulate the whole trial at full speed, show all of it")
        trial.on_click(lambda e: self._guard(e, self.loop.run_trial, self.trial_len.value))
        self.kept = KeptRunsPanel(self.server, self.loop, self.runs)

        with gui.add_folder("Target"):
            self._build_groups("run")
            self.program = gui.add_dropdown("Program", PROGRAMS, initial_value="hold",
                                            hint="hold the target; step to the other angle and back; or a slow sine")
            self.other = gui.add_slider("Other angle (deg)", min=0.0, max=130.0, step=0.1, initial_value=30.0,
                                        hint="steps and sine go between the target and this angle")
            self.period = gui.add_slider("Period (s)", min=0.5, max=30.0, step=0.1, initial_value=6.0)
            for h in (self.program, self.other, self.period):
                h.on_update(lambda e: self._guard(e, self.loop.set_program, self.program.value,
                                                  self.other.value, self.period.value))
        with gui.add_folder("Disturbance", expand_by_default=False):
            torque = gui.add_slider("Pulse torque (N·m)", min=-20.0, max=20.0, step=0.1, initial_value=-3.0,
                                    hint="positive flexes the elbow, negative pushes it down")
            length = gui.add_slider("Pulse length (s)", min=0.01, max=2.0, step=0.01, initial_value=0.1)
            push = gui.add_button("Push the arm", icon=viser.Icon.HAND_STOP)
            push.on_click(lambda e: self._guard(e, self.loop.pulse, torque.value, length.value))

    def _build_controller(self, current: str) -> None:
        gui = self.server.gui
        self.controller = gui.add_dropdown("Controller", tuple(CONTROLLERS), initial_value=current,
                                           hint="switching restarts the run from the initial angle")
        self.summary_md = gui.add_markdown("")
        self.controller.on_update(lambda e: self._on_controller(e))
        self._build_groups("controller")

    def _build_groups(self, home: str) -> None:
        for group in dict.fromkeys(p.group for p in P.PARAMS if group_home(p.group) == home):
            if home == "run":  # already inside the Target folder
                self._add_params(group)
                continue
            title = GROUP_TITLES.get(group, group.replace(".", " ").replace("_", " ").capitalize())
            with self.server.gui.add_folder(title) as folder:
                self._add_params(group)
            self.folders[group] = folder

    def _add_params(self, group: str) -> None:
        for p in P.in_groups([group]):
            self._add_param(p)

    def _add_param(self, p: P.Param) -> None:
        step = p.resolution
        value = self.shown.get(p.name, p.default)
        h = self.server.gui.add_slider(
            labelled_value(p, value), min=p.lo, max=p.hi, step=step, initial_value=value,
            # a choice's stops are named (gate mode: settle, error, ungated)
            marks=tuple(enumerate(p.choices)) if p.choices else ((p.lo, f"{p.lo:g}"), (p.hi, f"{p.hi:g}")),
            hint=f"{p.name}: {p.description}. Range {p.range_text} {p.unit}.",
        )
        h.on_update(lambda e, name=p.name: self._on_param(e, name))
        self.params[p.name] = h

    def _build_presets(self) -> None:
        gui = self.server.gui
        presets = _presets()
        with gui.add_folder("Presets"):
            names = (NO_PRESET, *presets) if presets else ("(no presets in this build)",)
            self.preset = gui.add_dropdown("Preset", names, initial_value=names[0],
                                           hint="the paper's figures: applies all values and restarts")
            self.preset_md = gui.add_markdown("Pick a preset to load a figure's setting.")
            self.preset.on_update(lambda e: self._on_preset(e, presets))

    def _build_lessons(self) -> None:
        from .lessons import LESSONS

        gui = self.server.gui
        with gui.add_folder("Lessons"):
            names = tuple(lesson.name for lesson in LESSONS)
            self.lesson = gui.add_dropdown("Lesson", names, initial_value=names[0],
                                           hint="runs each side as a full-speed trial and keeps it as a named run")
            self.lesson_md = gui.add_markdown("")
            go = gui.add_button("Run lesson", icon=viser.Icon.BOOK)
            self.lesson.on_update(lambda e: self._show_lesson())
            self._show_lesson()
            go.on_click(lambda e: self._start_lesson(e))
        self._lesson_thread: threading.Thread | None = None

    def _show_lesson(self) -> None:
        from .lessons import BY_NAME

        lesson = BY_NAME.get(self.lesson.value)
        if lesson is not None:
            sides = " vs ".join(side.label for side in lesson.sides)
            self.lesson_md.content = f"**{sides}** ({lesson.duration_s:g} s each). Look at: *{lesson.look_at}*"

    def _start_lesson(self, event) -> None:
        from .lessons import BY_NAME, run_lesson

        lesson = BY_NAME.get(self.lesson.value)
        if lesson is None:
            return
        with self._lock:
            if self._lesson_thread is not None and self._lesson_thread.is_alive():
                tell(event.client, "Lesson running", "wait for it to finish", "yellow")
                return

            def work(client=event.client):
                try:
                    kept = run_lesson(lesson, self.loop, self.runs, stop=self._closing)
                except P.ParamError as exc:
                    tell(client, "Lesson stopped", str(exc), "red")
                    return
                if kept:
                    tell(client, lesson.name, f"kept {', '.join(kept)}. Look at: {lesson.look_at}", "green")

            self._lesson_thread = threading.Thread(target=work, name="armlab-lesson", daemon=True)
            self._lesson_thread.start()
        tell(event.client, lesson.name, f"running {len(lesson.sides)} trials at full speed…", "blue")

    def close(self) -> None:
        """Stop a running lesson before its next side (the session is closing)."""
        self._closing.set()

    def _build_files(self) -> None:
        gui = self.server.gui
        with gui.add_folder("Export / import"):
            csv_btn = gui.add_button("Download run (CSV)", icon=viser.Icon.DOWNLOAD,
                                     hint="the current run, one row per 10 ms, columns as `armlab run --csv`")
            csv_btn.on_click(lambda e: self._download_csv(e))
            json_btn = gui.add_button("Download parameters (JSON)", icon=viser.Icon.DOWNLOAD)
            json_btn.on_click(lambda e: self._download_json(e))
            if self.room is not None:  # a viewer in present mode may take the run home too
                self.room.open_to_viewers(csv_btn, json_btn)
            up = gui.add_upload_button("Upload parameters (JSON)", icon=viser.Icon.UPLOAD,
                                       mime_type="application/json")
            up.on_upload(lambda e: self._upload(e))

    # --- callbacks (viser's thread pool) ------------------------------------------------------------
    def _guard(self, event, command, *args) -> None:
        """Run a loop command; a refused value becomes a notification for whoever sent it."""
        try:
            command(*args)
        except P.ParamError as exc:
            tell(event.client, "Not applied", str(exc), "yellow")

    def _on_param(self, event, name: str) -> None:
        # Read and queue under one lock: callbacks run in a pool, out of order, and one that
        # read an older value must not queue it after the newest (a slider storm showed it).
        with self._lock:
            handle = self.params[name]
            value = handle.value
            if self.shown.get(name) == value:  # our own sync assignment, or no change
                return
            try:
                value = self.loop.set_param(name, value)
            except P.ParamError as exc:  # not applied: the box goes back to the applied value
                handle.value = self.shown[name]
                tell(event.client, "Not applied", str(exc), "yellow")
                return
            self.shown[name] = value
        self._relabel(name, value)
        self._tell_room(event, name, change_text(name, value))

    def _relabel(self, name: str, value: float) -> None:
        text = labelled_value(P.BY_NAME[name], value)
        if self.params[name].label != text:
            self.params[name].label = text

    def _on_controller(self, event) -> None:
        name = self.controller.value
        self._show_controller_groups(name)
        if event.client is not None:  # a user's choice, not a sync
            self._guard(event, self.loop.set_controller, name)
            self._tell_room(event, "controller", f"Someone chose the {name} controller")

    def _on_trial_len(self, event) -> None:
        """A typed trial length outside its range is not kept: the box goes back, the notice says why."""
        lo, hi = TRIAL_RANGE_S
        v = self.trial_len.value
        if lo <= v <= hi:
            self._kept_trial_len = v
        elif event.client is not None:
            self.trial_len.value = self._kept_trial_len
            tell(event.client, "Not applied", f"trial length {v:g} s is outside [{lo:g}, {hi:g}] s", "yellow")

    def _toggle_play(self) -> None:
        if self.loop.status().playing:
            self.loop.pause()
        else:
            self.loop.play()

    def _on_preset(self, event, presets: dict) -> None:
        name = self.preset.value
        if name not in presets or event.client is None:
            return
        with self._lock:
            self._preset_applied = None  # until this one is applied
        preset = presets[name]
        setting = self.loop.status().setting
        try:
            self.loop.set_params(dict(preset.values), preset.controller)
        except P.ParamError as exc:
            tell(event.client, "Preset not applied", str(exc), "red")
            return
        self.preset_md.content = f"**{name}** — {preset.summary}\n\n{preset.why}"
        self._tell_room(event, "setting", f"Someone loaded the preset {name}")
        with self._lock:
            self._preset_applied = (name, P.resolve(preset.values), preset.controller or self.loop.status().controller,
                                    setting)

    def _tell_room(self, event, what: str, text: str) -> None:
        if self.room is not None:
            self.room.changed(event.client, what, text)

    def _restore_defaults(self, event) -> None:
        """The server's starting values and controller, and the Run tab's own controls as a
        fresh page shows them; the run restarts."""
        values, controller = self.defaults
        try:
            self.loop.set_params(dict(values or {}), controller)
        except P.ParamError as exc:
            tell(event.client, "Not reset", str(exc), "red")
            return
        with self._lock:
            self._preset_applied = None
        options = tuple(o for o in self.preset.options if not o.startswith("custom (from "))
        if options != self.preset.options:
            self.preset.options = options
        self.preset.value = options[0]
        self.preset_md.content = "Pick a preset to load a figure's setting."
        for handle, value in ((self.speed, 1.0), (self.trial_len, 5.0), (self.program, "hold"),
                              (self.other, 30.0), (self.period, 6.0)):
            if handle.value != value:  # assigning runs the control's own callback: the loop follows
                handle.value = value
        self._tell_room(event, "setting", "Someone reset the lab to its starting values")
        tell(event.client, "Reset to defaults", "the starting values and controller; the run restarts", "blue")

    # Downloads: built in memory from this panel's own loop, sent to the asking tab only.
    def _download_csv(self, event) -> None:
        try:
            run = self.loop.current_run()
        except P.ParamError as exc:
            tell(event.client, "Not downloaded", str(exc), "yellow")
            return
        text = table_csv(run.columns, run.rows, run.controller, run.values, run.step_metrics,
                         run.disturbance_metrics)
        send_download(event.client, csv_name(run.controller, time.time()), text.encode())

    def _download_json(self, event) -> None:
        s = self.loop.status()
        send_download(event.client, "armlab-params.json", exchange.params_json(s.values, s.controller).encode())

    def _upload(self, event) -> None:
        """Parse in memory and queue the setting; the file never touches the disk."""
        file = event.target.value
        name = str(file.name)[:80]
        try:
            values, controller = exchange.parse_params_json(file.content, set(CONTROLLERS))
            current = self.loop.status()
            self.loop.set_params({**current.values, **values}, controller)
        except P.ParamError as exc:
            tell(event.client, f"{name} refused", str(exc), "red")
            return
        except Exception as exc:  # whatever a file holds, it must not reach further than a message
            tell(event.client, f"{name} refused", f"unreadable: {type(exc).__name__}", "red")
            return
        changed = [f"{k} {readable(current.values[k])} → {readable(v)}" for k, v in values.items()
                   if current.values.get(k) != v]
        if controller and controller != current.controller:
            changed.insert(0, f"controller {current.controller} → {controller}")
        what = ("; ".join(changed[:6]) + (f"; and {len(changed) - 6} more" if len(changed) > 6 else "")
                if changed else "nothing differed from the current setting")
        tell(event.client, f"{name} accepted", f"{len(changed)} changed: {what}. The run restarts.", "green")

    # --- keeping in step with the loop (the app's pump thread) ----------------------------------------
    def sync(self, status: LabStatus) -> None:
        self.kept.sync()
        self._sync_preset(status)
        text = status_html(status)
        if text != self.status_md.content:  # unchanged text is not resent
            self.status_md.content = text
        if (self.play_btn.label == "Pause") != status.playing:
            self.play_btn.label = "Pause" if status.playing else "Play"
            self.play_btn.icon = viser.Icon.PLAYER_PAUSE if status.playing else viser.Icon.PLAYER_PLAY
        if status.setting != self._setting:  # a preset or upload replaced everything
            self._setting = status.setting
            with self._lock:
                changed = {n: v for n, v in status.values.items() if self.shown.get(n) != v}
                self.shown.update(changed)
            for name, v in changed.items():
                if name in self.params:
                    self.params[name].value = v
                    self._relabel(name, v)
            if self.controller.value != status.controller:
                self.controller.value = status.controller
            self._show_controller_groups(status.controller)

    def _sync_preset(self, status: LabStatus) -> None:
        """Once a value (or the controller) differs from the preset picked, the list says
        'custom (from fig11)': the setting is no longer the figure's."""
        with self._lock:
            applied = self._preset_applied
        if applied is None:
            return
        name, values, controller, before = applied
        if status.setting <= before:
            return  # not applied yet
        if status.values == values and status.controller == controller:
            if self.preset.value != name:  # back to the preset's values (a re-pick is applied anew)
                self.preset.value = name
            return
        custom = f"custom (from {name})"
        if self.preset.value != custom:
            options = tuple(o for o in self.preset.options if not o.startswith("custom (from "))
            self.preset.options = (options[0], custom, *options[1:])
            self.preset.value = custom

    def _show_controller_groups(self, name: str) -> None:
        cls = CONTROLLERS.get(name)
        groups = set(getattr(cls, "groups", ()))
        for group, folder in self.folders.items():
            folder.visible = in_plant_groups(group) or group in groups
        self.summary_md.content = f"*{getattr(cls, 'summary', '')}*" if cls else ""

    def notify_all(self, title: str, body: str, kind: str) -> None:
        color = {"error": "red", "warning": "yellow"}.get(kind, "blue")
        for client in audience(self.server):
            tell(client, title, body, color)


def change_text(name: str, value: float) -> str:
    """'Someone set Target angle to 60°': a change as the other pages are told it."""
    p = P.BY_NAME[name]
    label = param_label(p)
    if label.endswith(f" ({p.unit})"):
        label = label[: -len(p.unit) - 3]
    shown = p.choice(value) or readable(value)
    unit = "" if p.choices or p.unit == "-" else "°" if p.unit == "deg" else f" {p.unit}"
    return f"Someone set {label} to {shown}{unit}"


def readable(v: float) -> str:
    """1.2e-7 and 1e6 rather than 0.00000012 and 1000000: %g without padded exponents."""
    return re.sub(r"e([+-])0*(\d)", lambda m: "e" + ("-" if m[1] == "-" else "") + m[2], f"{v:.4g}")


def labelled_value(p: P.Param, value: float) -> str:
    """The slider label; for a value the slider's small box cannot show readably (tiny or huge
    numbers) the label carries it, e.g. 'Global gain (1/unit) = 1.2e-7'."""
    v = abs(float(value))
    if v and (v < 1e-3 or v >= 1e4):
        return f"{param_label(p)} = {readable(value)}"
    return param_label(p)


def status_html(s: LabStatus) -> str:
    """:func:`status_text` as the HTML the status line shows (marked for the page script)."""
    text = html.escape(status_text(s))
    text = re.sub(r"\*\*(.+?)\*\*", r"<b>\1</b>", text)
    text = re.sub(r"`(.+?)`", r"<code>\1</code>", text)
    return f'<div class="{page_hook.STATUS_CLASS}" style="padding:0 0.75em">{text.replace(chr(10) * 2, "<br>")}</div>'


def status_text(s: LabStatus) -> str:
    """One line for a newcomer: what is happening, where the arm is, where it should go."""
    state = ("Running trial…" if s.trial_running else
             f"Running ×{s.speed:g}" if s.playing else "Paused")
    text = (f"**{state}** · t = {s.snapshot.time:.2f} s · angle **{math.degrees(s.snapshot.angle):.1f}°**"
            f" → target {s.target_deg:.1f}° · `{s.controller}`")
    if s.pid_band >= 0:
        text += f" · PID **on, {BANDS[s.pid_band - 1]}-error band**" if s.pid_band else " · PID off (EPC drives)"
    if s.pulse_active:
        text += " · push!"
    if s.playing and math.isfinite(s.achieved_speed) and s.achieved_speed < 0.95 * s.speed:
        text += f" · the CPU keeps up with ×{s.achieved_speed:.2f} only"
    if s.paused_reason:
        why = "Diverged" if s.diverged else "Stopped"
        text += f"\n\n⚠ **{why}:** {s.paused_reason} — press **Reset**."
    return text


def _presets() -> dict:
    from ..presets import PRESETS

    return dict(PRESETS)
