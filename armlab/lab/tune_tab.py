"""The lab's Tune tab: search the current controller's gains over scenarios in the background,
watch the best so far, then Apply it to the live arm with before/after runs kept.

Builds on :class:`BackgroundTune` (no viser there), as the Sweep tab builds on its runner. The
gains offered are :func:`armlab.tune.gains` of the controller in use; the scenarios are targets
× unknown payloads (the model error EPC is not told of), as ``armlab tune --scenario`` takes them.
"""

from __future__ import annotations

import math

import viser

from .. import params as P
from ..sweep import Axis
from ..tune import OBJECTIVES, Bound, TuneProblem, gains, parse_constraint, scenario_axis
from .loop import LabLoop
from .notify import tell
from .runs import RunShelf
from .tune_runner import DURATION_RANGE_S, MAX_BUDGET, BackgroundTune, TuneState

NONE = "(none)"
SLOTS = 3
PREFERRED = ("fepc.k_l", "fepc.k_v", "gsc.gate_deg", "gsc.large.ki", "gsc.medium.ki")  # first offered
SCENARIOS = (("target_deg", "Targets (deg)", "40,75,110"), ("model_error.payload_kg", "Unknown payload (kg)", "0"))
MAX_SCENARIOS = 12  # one core runs them all for every trial


def default_range(name: str, value: float) -> tuple[float, float]:
    """[declared low, twice the current value] (the whole declared range when that is empty or
    too wide): a search around the value in use, as the README advises."""
    p = P.BY_NAME[name]
    hi = min(p.hi, 2.0 * value) if value > p.lo else p.hi
    return p.lo, hi if hi > p.lo else p.hi


def parse_values(name: str, label: str, text: str) -> Axis | None:
    """'40, 75,110' → the scenario values of ``name``; '' → None (the value in use)."""
    items = [t.strip() for t in str(text).split(",")]
    if items == [""]:
        return None
    if not all(items):
        raise P.ParamError(f"{label}: an empty value in '{text}'; give values separated by commas")
    return scenario_axis(name, items, label)


def _fmt(v: float) -> str:
    return f"{v:.4g}"


def best_text(s: TuneState) -> str:
    """The best so far: a row per gain (before, best) and the objective before → best."""
    if s.best is None or s.problem is None:
        return ""
    start = s.problem.start
    rows = "\n".join(f"| {n} | {_fmt(start[n])} | {_fmt(v)} |" for n, v in s.best.values.items())
    line = f"**{s.problem.objective.name}**: best {_fmt(s.best.score.objective)}"
    if s.start is not None and s.start.score.objective > 0:
        pct = 100.0 * (s.best.score.objective - s.start.score.objective) / s.start.score.objective
        line += f" (before {_fmt(s.start.score.objective)}, {pct:+.1f} %)"
    if s.best.score.penalty:
        line += f", constraint penalty {_fmt(s.best.score.penalty)}"
    return f"| gain | before | best so far |\n|---|---|---|\n{rows}\n\n{line}"


def status_text(s: TuneState) -> str:
    if s.problem is None:
        return ""
    if s.running:
        left = s.left_s
        return (f"Running: {s.done}/{s.planned} trials"
                + (f" · about {left:.0f} s left" if math.isfinite(left) else "") + "…")
    text = f"{s.done}/{s.planned} trials in {s.wall_s:.1f} s (stopped: {s.stopped})"
    return text + (f" — {s.error}" if s.error else "")


class TunePanel:
    """Controls, progress, best so far and Apply of the lab's tune, in the current GUI container."""

    def __init__(self, server: viser.ViserServer | viser.ClientHandle, loop: LabLoop, runs: RunShelf):
        self.server, self.loop, self.runs = server, loop, runs
        self.runner = BackgroundTune()
        gui = server.gui
        gui.add_markdown(f"Search the current controller's gains for the best step response over "
                         f"scenarios (at most {MAX_BUDGET} trials, on one core) while the arm keeps "
                         "running; then *Apply*: the before and after runs are kept, and the live arm "
                         "takes the gains.")
        self.for_md = gui.add_markdown("")
        self._names_for = ""
        self.gain_inputs = []
        for k in range(SLOTS):
            with gui.add_folder(f"Gain {k + 1}"):
                name = gui.add_dropdown("Name", (NONE,), initial_value=NONE)
                start = gui.add_number("From", 0.0, step=0.001)
                stop = gui.add_number("To", 1.0, step=0.001)
            name.on_update(lambda e, k=k: self._on_name(k))
            self.gain_inputs.append((name, start, stop))
        self._follow_controller()
        with gui.add_folder("Scenarios (all combinations)"):
            self.scenario_inputs = [(n, label, gui.add_text(label, text, hint="values separated by commas"))
                                    for n, label, text in SCENARIOS]
        self.objective = gui.add_dropdown("Objective", tuple(OBJECTIVES), initial_value="worst-itae")
        self.constraints = gui.add_text("Constraints", "", hint="METRIC<=X, comma separated, e.g. overshoot_pct<=5")
        lo, hi = DURATION_RANGE_S
        self.duration = gui.add_number("Trial length (s)", 5.0, min=lo, max=hi, step=0.5)
        self.budget = gui.add_number("Budget (trials)", 60, min=10, max=MAX_BUDGET, step=1)
        self.seed = gui.add_number("Seed", 0, min=0, max=10**6, step=1)
        buttons = gui.add_button_group("Tune", ("Run tune", "Cancel"))
        buttons.on_click(lambda e: self._on_button(e))
        self.progress = gui.add_progress_bar(0.0)
        self.status = gui.add_markdown("")
        self.best_md = gui.add_markdown("")
        apply = gui.add_button("Apply to the live arm", icon=viser.Icon.ARROW_BIG_DOWN_LINES,
                               hint="run before and after on the worst scenario, keep both, then take the gains")
        apply.on_click(lambda e: self._on_apply(e))
        self.apply_md = gui.add_markdown("")

    # --- the gains of the controller in use ------------------------------------------------------
    def _follow_controller(self) -> None:
        controller = self.loop.status().controller
        if controller == self._names_for:
            return
        self._names_for = controller
        names = gains(controller)
        firsts = [n for n in PREFERRED if n in names] + [n for n in names if n not in PREFERRED]
        for k, (name, *_) in enumerate(self.gain_inputs):
            name.options = (NONE, *names)
            name.value = firsts[k] if k < min(2, len(firsts)) else NONE
            self._on_name(k)
        self.for_md.content = (f"Gains of `{controller}`:" if names else
                               f"`{controller}` has no gains to tune: choose another controller "
                               "(Controller tab), e.g. fepc or epc-gsc.")

    def _on_name(self, k: int) -> None:
        name, start, stop = self.gain_inputs[k]
        if name.value in P.BY_NAME:
            start.value, stop.value = default_range(name.value, self.loop.status().values[name.value])

    def problem(self) -> TuneProblem:
        """The tune the controls describe, on the live setting; ParamError (one line) if invalid."""
        s = self.loop.status()
        offered = gains(s.controller)
        bounds = []
        for name, start, stop in self.gain_inputs:
            if name.value == NONE:
                continue
            if name.value not in offered:
                raise P.ParamError(f"'{str(name.value)[:40]}' is not a gain of {s.controller}")
            lo, hi = P.check_value(name.value, start.value), P.check_value(name.value, stop.value)
            if not lo < hi:
                raise P.ParamError(f"{name.value}: From must be below To, got {lo:g} and {hi:g}")
            bounds.append(Bound(name.value, lo, hi))
        if not bounds:
            raise P.ParamError("choose at least one gain to tune")
        scenarios = tuple(a for n, label, box in self.scenario_inputs if (a := parse_values(n, label, box.value)))
        if math.prod(len(a.values) for a in scenarios) > MAX_SCENARIOS:
            raise P.ParamError(f"more than {MAX_SCENARIOS} scenarios; use `armlab tune`")
        constraints = tuple(parse_constraint(c) for c in str(self.constraints.value).split(",") if c.strip())
        objective = OBJECTIVES.get(self.objective.value)
        if objective is None:
            raise P.ParamError(f"unknown objective '{str(self.objective.value)[:40]}'")
        return TuneProblem(s.controller, tuple(bounds), dict(s.values), scenarios, float(self.duration.value),
                           objective, constraints, self.loop.model_path)

    def _on_button(self, event) -> None:
        if event.target.value == "Cancel":
            self.runner.cancel()
            return
        try:
            budget = int(self.budget.value)
            self.runner.start(self.problem(), budget, int(self.seed.value))
        except (P.ParamError, ValueError, OverflowError) as exc:
            tell(event.client, "Tune not started", str(exc), "yellow")

    def _on_apply(self, event) -> None:
        try:
            self.runner.apply(self.loop, self.runs)
        except P.ParamError as exc:
            tell(event.client, "Not applied", str(exc), "yellow")

    # --- the pump thread -------------------------------------------------------------------------
    def sync(self) -> None:
        """Progress, the best so far and Apply's outcome, from the runner's state."""
        self._follow_controller()
        s = self.runner.state()
        if s.planned:
            value = 100.0 * s.done / s.planned
            if self.progress.value != value:
                self.progress.value = value
        apply = "Applying: running the before and after trials…" if s.applying else s.applied
        for handle, text in ((self.status, status_text(s)), (self.best_md, best_text(s)), (self.apply_md, apply)):
            if handle.content != text:
                handle.content = text

    def close(self) -> None:
        self.runner.close()
