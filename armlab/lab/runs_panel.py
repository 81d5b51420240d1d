"""The Run tab's kept runs: the Keep run button and a slot per kept run (name, shown, CSV,
remove). The shelf (:mod:`armlab.lab.runs`) holds the runs; this panel only shows and edits it.
"""

from __future__ import annotations

import viser

from .. import params as P
from .loop import LabLoop
from .notify import send_download, tell
from .runs import MAX_KEPT, RunShelf


class KeptRunsPanel:
    """The kept-runs controls inside the current GUI container, showing one :class:`RunShelf`."""

    def __init__(self, server, loop: LabLoop, runs: RunShelf):
        """Keep run, and a slot per kept run (name, shown, CSV, remove); empty slots hidden."""
        self.server, self.loop, self.runs = server, loop, runs
        self._version = -1
        gui = server.gui
        keep = gui.add_button("Keep run", icon=viser.Icon.PIN,
                              hint=f"freeze the current run to compare (up to {MAX_KEPT}); it is named by "
                                   "its controller and what differs from the defaults")
        keep.on_click(lambda e: self._keep(e))
        self.slots = []
        with gui.add_folder("Kept runs"):
            self.kept_md = gui.add_markdown("*No kept runs: press Keep run after a trial.*")
            for i in range(MAX_KEPT):
                name = gui.add_text(f"Run {i + 1}", "", visible=False, hint="the run's name in legends and tables")
                shown = gui.add_checkbox(f"Show run {i + 1}", True, visible=False)
                acts = gui.add_button_group(f"Run {i + 1} file", ("CSV", "Remove"), visible=False)
                name.on_update(lambda e, i=i: self._on_slot(e, i, "name"))
                shown.on_update(lambda e, i=i: self._on_slot(e, i, "show"))
                acts.on_click(lambda e, i=i: self._on_slot(e, i, e.target.value))
                self.slots.append((name, shown, acts))

    def _keep(self, event) -> None:
        try:
            now = self.loop.current_run()
            run = self.runs.keep(now.columns, now.rows, now.controller, now.values, now.step_metrics,
                                 now.disturbance_metrics)
        except P.ParamError as exc:
            tell(event.client, "Not kept", str(exc), "yellow")
            return
        tell(event.client, "Run kept", run.name, "blue")

    def _on_slot(self, event, i: int, what: str) -> None:
        if event.client is None:  # our own sync
            return
        runs = self.runs.runs()
        if i >= len(runs):
            return
        run = runs[i]
        name, shown, _ = self.slots[i]
        if what == "name":
            self.runs.rename(run.key, name.value)
        elif what == "show":
            self.runs.show(run.key, shown.value)
        elif what == "Remove":
            self.runs.remove(run.key)
        elif what == "CSV":
            send_download(event.client, run.file_name(), run.csv().encode())

    def sync(self) -> None:
        """From the pump thread: the slots show the shelf (after a keep, rename, hide, removal)."""
        if self.runs.version == self._version:
            return
        self._version = self.runs.version
        runs = self.runs.runs()
        for i, (name, shown, acts) in enumerate(self.slots):
            run = runs[i] if i < len(runs) else None
            for h in (name, shown, acts):
                h.visible = run is not None
            if run is None:
                continue
            if name.value != run.name:
                name.value = run.name
            if shown.value != run.visible:
                shown.value = run.visible
        text = (f"{len(runs)} of {MAX_KEPT} kept; their names are the legends' and the metrics table's."
                if runs else "*No kept runs: press Keep run after a trial.*")
        if self.kept_md.content != text:
            self.kept_md.content = text
