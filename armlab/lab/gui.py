"""The lab's control panel, generated from the parameter declarations.

Every slider comes from ``armlab.params.PARAMS`` (label with unit, range as marks, description
as hint). Callbacks only validate and queue commands on the :class:`LabLoop`; the panel learns
what happened from the loop's status (see :meth:`LabControls.sync`).
"""

from __future__ import annotations

import math
import sys
import threading
from pathlib import Path

import viser

from .. import params as P
from ..controllers import CONTROLLERS
from . import exchange
from .loop import SPEED_RANGE, LabLoop, LabStatus
from .program import PROGRAMS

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
ALWAYS_SHOWN = ("target", "plant", "activation", "muscle.")  # groups every controller runs with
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


def always_shown(group: str) -> bool:
    return any(group == g or (g.endswith(".") and group.startswith(g)) for g in ALWAYS_SHOWN)


def load_help(static_dir: Path) -> str:
    path = static_dir / "help.md"
    return path.read_text() if path.is_file() else f"(help text not found: {path})"


class LabControls:
    """Builds the control panel and keeps it in step with the loop."""

    def __init__(self, server: viser.ViserServer | viser.ClientHandle, loop: LabLoop, static_dir: Path):
        # ``server``: where the panel is built — the server's GUI (shared by every browser) or
        # one client's (that tab only).
        self.server, self.loop = server, loop
        status = loop.status()
        self.shown: dict[str, float] = dict(status.values)  # what the sliders say
        self._lock = threading.Lock()
        self._setting = status.setting
        self.params: dict[str, viser.GuiInputHandle] = {}
        self.folders: dict[str, viser.GuiFolderHandle] = {}
        gui = server.gui

        self.status_md = gui.add_markdown("")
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
        lo, hi = SPEED_RANGE
        speed = gui.add_slider("Speed (× real time)", min=lo, max=hi, step=0.1, initial_value=1.0,
                               marks=((lo, f"{lo:g}"), (1.0, "1"), (5.0, "5"), (hi, f"{hi:g}")),
                               hint="simulated seconds per wall-clock second")
        speed.on_update(lambda e: self._guard(e, self.loop.set_speed, speed.value))
        self.trial_len = gui.add_number("Trial length (s)", 5.0, min=0.1, max=120.0, step=0.1)
        trial = gui.add_button("Run trial", icon=viser.Icon.PLAYER_TRACK_NEXT,
                               hint="reset, simulate the whole trial at full speed, show all of it")
        trial.on_click(lambda e: self._guard(e, self.loop.run_trial, self.trial_len.value))
        base = gui.add_button_group("Baseline", ("Keep as baseline", "Clear"))
        base.on_click(lambda e: self.loop.keep_baseline() if e.target.value != "Clear" else self.loop.clear_baseline())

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
            param_label(p), min=p.lo, max=p.hi, step=step, initial_value=value,
            marks=((p.lo, f"{p.lo:g}"), (p.hi, f"{p.hi:g}")),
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

    def _build_files(self) -> None:
        gui = self.server.gui
        with gui.add_folder("Export / import"):
            csv_btn = gui.add_button("Download run (CSV)", icon=viser.Icon.DOWNLOAD,
                                     hint="the current run, one row per 10 ms, columns as `armlab run --csv`")
            csv_btn.on_click(lambda e: self._download_csv(e))
            json_btn = gui.add_button("Download parameters (JSON)", icon=viser.Icon.DOWNLOAD)
            json_btn.on_click(lambda e: self._download_json(e))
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
            value = float(self.params[name].value)
            if self.shown.get(name) == value:  # our own sync assignment, or no change
                return
            self.shown[name] = value
            self._guard(event, self.loop.set_param, name, value)

    def _on_controller(self, event) -> None:
        name = self.controller.value
        self._show_controller_groups(name)
        if event.client is not None:  # a user's choice, not a sync
            self._guard(event, self.loop.set_controller, name)

    def _toggle_play(self) -> None:
        if self.loop.status().playing:
            self.loop.pause()
        else:
            self.loop.play()

    def _on_preset(self, event, presets: dict) -> None:
        name = self.preset.value
        if name not in presets or event.client is None:
            return
        preset = presets[name]
        try:
            self.loop.set_params(dict(preset.values), preset.controller)
        except P.ParamError as exc:
            tell(event.client, "Preset not applied", str(exc), "red")
            return
        self.preset_md.content = f"**{name}** — {preset.summary}\n\n{preset.why}"

    # Downloads: built in memory from this panel's own loop, sent to the asking tab only.
    def _download_csv(self, event) -> None:
        columns, rows = self.loop.run_table()
        _send_download(event.client, "armlab-run.csv", exchange.run_csv(columns, rows).encode())

    def _download_json(self, event) -> None:
        s = self.loop.status()
        _send_download(event.client, "armlab-params.json", exchange.params_json(s.values, s.controller).encode())

    def _upload(self, event) -> None:
        """Parse in memory and queue the setting; the file never touches the disk."""
        file = event.target.value
        name = str(file.name)[:80]
        try:
            values, controller = exchange.parse_params_json(file.content, set(CONTROLLERS))
            self.loop.set_params({**self.loop.status().values, **values}, controller)
        except P.ParamError as exc:
            tell(event.client, f"{name} refused", str(exc), "red")
            return
        except Exception as exc:  # whatever a file holds, it must not reach further than a message
            tell(event.client, f"{name} refused", f"unreadable: {type(exc).__name__}", "red")
            return
        tell(event.client, "Parameters loaded", f"{len(values)} values from {name}", "green")

    # --- keeping in step with the loop (the app's pump thread) ----------------------------------------
    def sync(self, status: LabStatus) -> None:
        text = status_text(status)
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
            if self.controller.value != status.controller:
                self.controller.value = status.controller
            self._show_controller_groups(status.controller)

    def _show_controller_groups(self, name: str) -> None:
        cls = CONTROLLERS.get(name)
        groups = set(getattr(cls, "groups", ()))
        for group, folder in self.folders.items():
            folder.visible = always_shown(group) or group in groups
        self.summary_md.content = f"*{getattr(cls, 'summary', '')}*" if cls else ""

    def notify_all(self, title: str, body: str, kind: str) -> None:
        color = {"error": "red", "warning": "yellow"}.get(kind, "blue")
        for client in audience(self.server):
            tell(client, title, body, color)


def tell(client, title: str, body: str, color: str) -> None:
    """A notification for one tab (none when ``client`` is None); red ones stay until closed."""
    if client is not None:
        client.add_notification(title, body, color=color, auto_close_seconds=None if color == "red" else 6.0)


def _send_download(client, filename: str, content: bytes) -> None:
    if client is None:
        return
    try:
        client.send_file_download(filename, content, save_immediately=True)
    except Exception as exc:  # the tab closed mid-download: nobody to send it to
        print(f"armlab lab: download {filename} not sent: {type(exc).__name__}: {exc}", file=sys.stderr)


def audience(target) -> list:
    """The browser tabs that see ``target``: every client of a server, or the one client."""
    if isinstance(target, viser.ViserServer):
        return list(target.get_clients().values())
    return [target]


def status_text(s: LabStatus) -> str:
    """One line for a newcomer: what is happening, where the arm is, where it should go."""
    state = ("Running trial…" if s.trial_running else
             f"Running ×{s.speed:g}" if s.playing else "Paused")
    text = (f"**{state}** · t = {s.snapshot.time:.2f} s · angle **{math.degrees(s.snapshot.angle):.1f}°**"
            f" → target {s.target_deg:.1f}° · `{s.controller}`")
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
