"""`armlab reproduce`: the paper's claims C1–C8 (DESIGN §5), measured, each under arm26 and
under the preset built to show it.

Every verdict is computed from the numbers in its row, by the rule written in the claim's
function; nothing is tuned here. Output: ``report.md`` (the table), one PNG per claim
(:mod:`armlab.figures`, needs matplotlib) and the CSV traces behind each figure.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import params as P
from .metrics import SETTLING_ABS_DEG, settling_time, trial_metrics as info
from .presets import FEPC_LESS_DAMPED, PRESETS, preset_values
from .progress import add_progress_flag, progress_bar
from .solution_space import force_sheet, write_sheet_csv
from .trial import Trial, run_trial

RECORD_EVERY = 5  # ms; traces and metrics at 200 Hz
HOLDS, PARTLY, FAILS = "holds", "partly", "does not hold"
PAYLOAD_ERROR_KG = 0.2  # model errors of C2: a payload EPC doesn't know, strength overestimated
STRENGTH_ERROR_PCT = 10.0
D_SWEEP = (0.0002, 0.0085, 0.02)  # paper Fig. 9 (0.0085 is Table 1)
GATES = {"settle gate": "settle", "error-only gate (5°)": "error", "ungated": "ungated"}  # C4, gsc.gate_mode
WITHIN_DEG = SETTLING_ABS_DEG  # C2/C3: time to within this of the target (DESIGN §4)
STILL_SPEED_DEG_S = 0.5  # "motion has ended" once |q̇| stays below this
TAIL_S = 5.0  # window for "still fluctuating at the end"
UNSTABLE_P2P_DEG = 0.5  # peak-to-peak over the tail that counts as not settled
SHEET_FORCE_N = 120.0  # paper Fig. 5b
# simulated seconds per claim: long enough for the slow small-band integrator (C3, C4, C7) and
# for "unstable over long runs" (C5)
N_CLAIMS = 8  # C1–C8, as Reproduction.claims yields them
# C2 and C3 share their runs (same duration); 40 s lets the PID remove a model error (issue 11)
DURATION_S = {"C1": 10.0, "C2": 40.0, "C3": 40.0, "C4": 30.0, "C5": 30.0, "C6": 10.0, "C7": 30.0}


def scaled_duration(duration_s: float, scale: float) -> float:
    """A claim's run length under the quick setting's ``scale``, never below 1 s."""
    return max(1.0, duration_s * scale)


@dataclass(frozen=True)
class Row:
    claim: str
    preset: str
    numbers: str
    verdict: str
    why: str


@dataclass(frozen=True)
class Panel:
    """One column of a claim's figure: the runs under one plant, by label."""

    preset: str
    runs: dict[str, Trial]


# --- small measurements ------------------------------------------------------------------------
def err_deg(tr: Trial) -> np.ndarray:
    return tr.values["target_deg"] - tr.angle_deg


def time_within(tr: Trial, band_deg: float) -> float | None:
    return None if tr.diverged else settling_time(tr.time, err_deg(tr), band_deg)


def motion_end_s(tr: Trial) -> float:
    """Last time the joint moved faster than STILL_SPEED_DEG_S."""
    moving = np.flatnonzero(np.degrees(np.abs(tr.column("velocity"))) > STILL_SPEED_DEG_S)
    return float(tr.time[moving[-1]]) if moving.size else 0.0


def tail_p2p(tr: Trial) -> float:
    a = tr.angle_deg[tr.time >= tr.time[-1] - TAIL_S]
    return float(a.max() - a.min())


def creep_deg_s(tr: Trial) -> float:
    """Mean angular speed toward the target over the tail (deg/s; > 0 closes the error)."""
    tail = tr.time >= tr.time[-1] - TAIL_S
    slope = np.polyfit(tr.time[tail], tr.angle_deg[tail], 1)[0]
    return float(slope * np.sign(tr.values["target_deg"] - tr.angle_deg[-1]))


def excitation_is_step(tr: Trial) -> bool:
    u = tr.data[1:, [tr.columns.index("excitation.flexor"), tr.columns.index("excitation.extensor")]]
    return bool(np.all(np.ptp(u, axis=0) == 0.0))


def s(x, unit: str = "", digits: int = 3) -> str:
    """A number for the table; '—' where it does not exist."""
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "—"
    return f"{x:.{digits}g}{unit}"


# --- the claims ---------------------------------------------------------------------------------
class Reproduction:
    """Runs (cached by controller, parameters and duration) and the rows they support."""

    def __init__(self, quick: bool = False):
        self.scale = 0.2 if quick else 1.0
        self._cache: dict[tuple, Trial] = {}

    def run(self, controller: str, values: dict[str, float], duration_s: float) -> Trial:
        key = (controller, tuple(sorted(values.items())), duration_s)
        if key not in self._cache:
            d = scaled_duration(duration_s, self.scale)
            self._cache[key] = run_trial(values, controller, d, record_every=RECORD_EVERY)
        return self._cache[key]

    @staticmethod
    def plant(preset: str, **overrides: float) -> dict[str, float]:
        return P.resolve(preset_values(preset), overrides)

    # C1 -------------------------------------------------------------------------------------
    def c1(self, preset: str) -> tuple[Row, Panel]:
        free = self.run("epc", self.plant(preset, friction_loss=0.0), DURATION_S["C1"])
        fric = self.run("epc", self.plant(preset, friction_loss=0.1), DURATION_S["C1"])
        i0, i1 = info(free), info(fric)
        n0, n1 = i0["oscillations"], i1["oscillations"]
        t0, t1 = motion_end_s(free), motion_end_s(fric)
        numbers = (f"EPC, friction 0 → 0.1 N·m: oscillations {n0} → {n1}, overshoot "
                   f"{s(i0['overshoot_pct'], '%')} → {s(i1['overshoot_pct'], '%')}, motion ends "
                   f"{s(t0, ' s')} → {s(t1, ' s')}")
        if n0 >= 2 and n1 <= 1:
            verdict, why = HOLDS, "friction stops the swing after the first overshoot"
        elif n0 >= 2 and n1 < n0:
            verdict, why = PARTLY, "friction shortens the oscillation but does not remove it"
        else:
            verdict, why = FAILS, "EPC does not oscillate even without friction (Thelen's force-velocity damping)"
        if n0 >= 2:
            why += f"; without friction the swing still dies out by itself by {t0:.1f} s (muscle damping), it is not sustained"
        return Row("C1", preset, numbers, verdict, why), Panel(preset, {"friction 0": free, "friction 0.1": fric})

    # C2, C3 -------------------------------------------------------------------------------------
    def model_errors(self, preset: str) -> dict[str, dict[str, float]]:
        """The plants of C2/C3 by label: the exact model, a payload EPC doesn't know, strength overestimated."""
        return {
            "exact model": self.plant(preset),
            f"+{PAYLOAD_ERROR_KG:g} kg unknown": self.plant(preset, **{"model_error.payload_kg": PAYLOAD_ERROR_KG}),
            f"strength +{STRENGTH_ERROR_PCT:g}%": self.plant(
                preset, **{"model_error.strength_pct": STRENGTH_ERROR_PCT}),
        }

    def under_errors(self, controller: str, preset: str, claim: str) -> dict[str, Trial]:
        return {label: self.run(controller, v, DURATION_S[claim]) for label, v in self.model_errors(preset).items()}

    @staticmethod
    def error_and_time(runs: dict[str, Trial]) -> str:
        """'label e° (within 0.5° from t s)' per run: final error = DESIGN §4 steady-state error."""
        parts = []
        for label, tr in runs.items():
            t = time_within(tr, WITHIN_DEG)
            when = f"from {s(t, ' s')}" if t is not None else "never"
            parts.append(f"{label} {s(info(tr)['steady_state_error_deg'], '°')} (within {WITHIN_DEG:g}° {when})")
        return "; ".join(parts)

    def c2(self, preset: str) -> tuple[Row, Panel]:
        runs = self.under_errors("epc", preset, "C2")
        gsc = self.under_errors("epc-gsc", preset, "C2")
        e = [info(t)["steady_state_error_deg"] for t in runs.values()]
        step = all(excitation_is_step(t) for t in runs.values())
        creep = creep_deg_s(runs["exact model"])
        numbers = (f"excitation a step: {'yes' if step else 'no'}; EPC: {self.error_and_time(runs)}; exact model "
                   f"still creeping {s(creep, '°/s', 2)} at the end. EPC+GSC, same plants: {self.error_and_time(gsc)}")
        grows = abs(e[1]) > abs(e[0]) and abs(e[2]) > abs(e[0])
        if step and abs(e[0]) > 0.1 and grows:
            verdict, why = HOLDS, ("even the exact model leaves an error (the friction dead band, 0.1 N·m over "
                                   "the joint stiffness; MuJoCo's friction is soft, so the arm creeps on slowly), "
                                   "and each model error adds to it")
        elif step and grows:
            verdict, why = PARTLY, "model errors show up one-to-one, but the exact model lands on the target"
        else:
            verdict, why = FAILS, "the steady error does not follow the model's accuracy"
        return Row("C2", preset, numbers, verdict, why), Panel(preset, {f"EPC, {k}": t for k, t in runs.items()})

    def c3(self, preset: str) -> tuple[Row, Panel]:
        epc = self.under_errors("epc", preset, "C3")
        gsc = self.under_errors("epc-gsc", preset, "C3")
        e_epc = [abs(info(t)["steady_state_error_deg"]) for t in epc.values()]
        e_gsc = [abs(info(t)["steady_state_error_deg"]) for t in gsc.values()]
        ok = [not t.diverged for t in gsc.values()]
        numbers = (f"EPC+GSC: {self.error_and_time(gsc)}; EPC alone: "
                   + ", ".join(f"{k} {s(x, '°')}" for k, x in zip(epc, e_epc)) + f" ({gsc['exact model'].time[-1]:.0f} s runs)")
        if all(ok) and e_gsc[0] < 0.1 and all(x < WITHIN_DEG for x in e_gsc[1:]):
            verdict, why = HOLDS, ("the PID engages once the arm has stopped (or is within 5°) and its integrator removes "
                                   "what EPC's model leaves, the last degree slowly (small-band Ki is 0.024/rad·s)")
        elif all(ok) and all(g < p for g, p in zip(e_gsc, e_epc)):
            verdict, why = PARTLY, f"GSC reduces EPC's error in every case but has not reached {WITHIN_DEG:g}° (0.1° exact) in this run"
        else:
            verdict, why = FAILS, "GSC does not bring the arm closer than EPC alone"
        runs = {"EPC, exact model": epc["exact model"], **{f"EPC+GSC, {k}": t for k, t in gsc.items()}}
        return Row("C3", preset, numbers, verdict, why), Panel(preset, runs)

    # C4 -------------------------------------------------------------------------------------
    def c4(self, preset: str) -> tuple[Row, Panel]:
        epc = self.run("epc", self.plant(preset), DURATION_S["C4"])
        runs = {label: self.run("epc-gsc", self.plant(preset, **{"gsc.gate_mode": P.GATE_MODES.index(mode)}),
                                DURATION_S["C4"]) for label, mode in GATES.items()}
        loaded = {label: self.run("epc-gsc", self.plant(preset, **{"gsc.gate_mode": P.GATE_MODES.index(mode),
                                                                      "model_error.payload_kg": PAYLOAD_ERROR_KG}),
                                  DURATION_S["C4"]) for label, mode in GATES.items()}
        settle, error_only, ungated = (info(t) for t in runs.values())
        es, ee, eu, e0 = (abs(i["steady_state_error_deg"]) for i in (settle, error_only, ungated, info(epc)))
        loaded_e = {k: abs(info(t)["steady_state_error_deg"]) for k, t in loaded.items()}
        ratio = eu / e0 if e0 > 0 else math.nan
        numbers = (f"exact model, steady |error| / overshoot: settle gate {s(es, '°')} / {s(settle['overshoot_pct'], '%')}, "
                   f"error-only gate {s(ee, '°')} / {s(error_only['overshoot_pct'], '%')}, ungated {s(eu, '°')} / "
                   f"{s(ungated['overshoot_pct'], '%')} (EPC alone {s(e0, '°')}, ungated/EPC = {s(ratio, '', 2)}, "
                   f"paper ≈ 0.67); with +{PAYLOAD_ERROR_KG:g} kg unknown: "
                   + ", ".join(f"{k} {s(x, '°')}" for k, x in loaded_e.items()))
        gated_best = min(es, ee)
        if runs["ungated"].diverged:
            verdict, why = HOLDS, ("ungated, the large-error band winds up from 75° away and the arm leaves its range "
                                   f"({runs['ungated'].message})")
        elif gated_best < eu:
            verdict, why = HOLDS, "ungated, the integrator winds up during the rise and the overshoot sticks in friction"
        else:
            verdict, why = FAILS, "the ungated PID ends as close as the gated ones"
        if not runs["ungated"].diverged and not (0.4 < ratio < 0.9):
            verdict = PARTLY if verdict == HOLDS else verdict
            why += f"; but ungated cuts EPC's error to {ratio:.2f} of it, not to the paper's 2/3"
        if es > ee + 0.05:
            why += ("; the settle gate ends farther than the error-only one here: it latches as the arm passes "
                    "within 5° mid-rise and its integrator winds up through the overshoot the error-only gate sits out")
        short = loaded_e["error-only gate (5°)"]
        if short > 5.0 and loaded_e["settle gate"] < 1.0:
            why += (f"; under the unknown payload the error-only gate never opens ({short:.1f}° left) while the "
                    "settle gate, engaging once the arm has stopped, corrects it")
        return Row("C4", preset, numbers, verdict, why), Panel(preset, {"EPC": epc, **runs})

    # C5 -------------------------------------------------------------------------------------
    def c5(self, preset: str) -> tuple[Row, Panel]:
        runs = {}
        for kd in D_SWEEP:
            kds = {f"gsc.{b}.kd": kd for b in ("large", "medium", "small")}
            runs[f"Kd={kd:g}"] = self.run("epc-gsc", self.plant(preset, **kds), DURATION_S["C5"])
        lo, mid, hi = runs.values()
        e = [abs(info(t)["steady_state_error_deg"]) for t in runs.values()]
        n = min(len(lo.data), len(hi.data))
        spread = float(np.max(np.abs(lo.angle_deg[:n] - hi.angle_deg[:n])))
        d_max = float(np.max(np.abs(hi.column("ctrl.d"))))
        numbers = (f"steady |error| Kd 0.0002 / 0.0085 / 0.02: {s(e[0], '°')} / {s(e[1], '°')} / {s(e[2], '°')}; "
                   f"largest angle difference 0.0002 vs 0.02: {s(spread, '°')}; largest D term {s(d_max)} activation; "
                   f"Kd=0.02 tail peak-to-peak {s(tail_p2p(hi), '°')}{', diverged' if hi.diverged else ''}")
        small_fails = e[0] > 2 * e[1] + 0.05
        large_unstable = hi.diverged or tail_p2p(hi) > UNSTABLE_P2P_DEG
        if small_fails and large_unstable:
            verdict, why = HOLDS, "too small a D leaves an error and too large a D destabilises"
        elif small_fails or large_unstable:
            verdict, why = PARTLY, "only one end of the D sweep behaves as the paper says"
        else:
            verdict, why = FAILS, (f"at the micro-radian scale the D term G·Kd·q̇ peaks at {d_max:.1g} activation "
                                   f"(Kd 0.02), so the sweep moves the arm by at most {spread:.2g}° and leaves the "
                                   "end state alone; the paper's 'D' may be another term")
        return Row("C5", preset, numbers, verdict, why), Panel(preset, runs)

    # C6 -------------------------------------------------------------------------------------
    def c6(self, preset: str, **overrides: float) -> tuple[Row, Panel]:
        epc = self.run("epc", self.plant(preset, **overrides), DURATION_S["C6"])
        fepc = self.run("fepc", self.plant(preset, **overrides), DURATION_S["C6"])
        ie, i_f = info(epc), info(fepc)
        te, tf = ie["settling_time_s"], i_f["settling_time_s"]
        ne, nf = ie["oscillations"], i_f["oscillations"]
        gains = f"k_l {fepc.values['fepc.k_l']:g}, k_v {fepc.values['fepc.k_v']:g}"
        ratio = tf / te if (tf is not None and te) else None
        numbers = (f"FEPC ({gains}) vs EPC: settling (2%) {s(tf, ' s')} vs {s(te, ' s')}"
                   f"{f' (ratio {ratio:.2f}, paper ≈ 0.9)' if ratio else ''}; oscillations {nf} vs {ne}; "
                   f"overshoot {s(i_f['overshoot_pct'], '%')} vs {s(ie['overshoot_pct'], '%')}")
        faster = tf is not None and (te is None or tf < te)
        calmer = nf <= 1 and nf <= ne
        if faster and calmer and ne >= 1:
            verdict, why = HOLDS, "length and velocity feedback act as a stretch reflex: stiffer and better damped"
        elif faster and calmer:
            verdict, why = PARTLY, ("FEPC settles sooner" + (" (EPC never enters the 2% band: friction dead band)" if te is None else "")
                                    + ", but there are no EPC oscillations here to reduce")
        elif faster or calmer:
            verdict, why = PARTLY, "only one of faster settling and fewer oscillations holds"
        else:
            verdict, why = FAILS, "with these gains the reflex's extra stiffness, delayed by activation dynamics, makes FEPC swing more"
        label = preset + (" with " + ", ".join(f"{k}={v:g}" for k, v in overrides.items()) if overrides else "")
        return Row("C6", label, numbers, verdict, why), Panel(label, {"EPC": epc, "FEPC": fepc})

    # C7 -------------------------------------------------------------------------------------
    def c7(self, preset: str) -> tuple[Row, Panel]:
        v = self.plant(preset)
        names = ("fepc", "fepc-gsc", "fepc-freeze-gsc", "fepc-then-gsc")
        runs = {name: self.run(name, v, DURATION_S["C7"]) for name in names}
        fepc, both, s1, s2 = runs.values()
        i_f, ib, i1, i2 = (info(t) for t in runs.values())
        t1, t2 = i1["settling_time_abs_s"], i2["settling_time_abs_s"]  # into 0.5° (DESIGN §4)
        unstable = both.diverged or tail_p2p(both) > UNSTABLE_P2P_DEG or ib["settling_time_abs_s"] is None
        numbers = (f"FEPC+GSC: {'diverged' if both.diverged else 'tail peak-to-peak ' + s(tail_p2p(both), '°')}, "
                   f"settles (0.5° / 0.1°) {s(ib['settling_time_abs_s'], ' s')} / {s(time_within(both, 0.1), ' s')}, "
                   f"oscillations {ib['oscillations']}; scheme 1: {s(t1, ' s')} / {s(time_within(s1, 0.1), ' s')}, "
                   f"oscillations {i1['oscillations']}; scheme 2: {s(t2, ' s')} / {s(time_within(s2, 0.1), ' s')}, "
                   f"oscillations {i2['oscillations']} (FEPC alone {i_f['oscillations']})")
        parts = {
            "concurrent FEPC+GSC unstable": unstable,
            "scheme 1 settles sooner than scheme 2": t1 is not None and (t2 is None or t1 < t2),
            "scheme 2 keeps FEPC's fewer fluctuations": i2["oscillations"] <= i_f["oscillations"]
            and i2["oscillations"] <= i1["oscillations"],
        }
        n_ok = sum(parts.values())
        verdict = HOLDS if n_ok == len(parts) else FAILS if n_ok == 0 else PARTLY
        why = "; ".join(f"{k}: {'yes' if x else 'no'}" for k, x in parts.items())
        if not unstable:
            why += " (running both at once settles here)"
        return Row("C7", preset, numbers, verdict, why), Panel(preset, runs)

    # C8 -------------------------------------------------------------------------------------
    def c8(self) -> tuple[Row, dict]:
        values = P.defaults()
        core = force_sheet(values, SHEET_FORCE_N, a_range=(0.2, 1.0), l_range=(0.7, 1.3))
        wide = force_sheet(values, SHEET_FORCE_N, a_range=(0.1, 1.0), l_range=(0.6, 1.4))
        numbers = (f"{SHEET_FORCE_N:g} N sheet v(a, L) of the flexor: plane fit R² {core['r2']:.3f} over a 0.2–1, "
                   f"L 0.7–1.3 L0; {wide['r2']:.3f} over a 0.1–1, L 0.6–1.4 L0")
        if core["r2"] >= 0.95 and wide["r2"] >= 0.9:
            verdict, why = HOLDS, "at fixed force the solutions form a plane-like sheet in (v, a, L)"
        elif core["r2"] >= 0.95:
            verdict, why = PARTLY, ("plane-like where activation is moderate; it bends at low activation, where "
                                    "force-velocity saturates")
        else:
            verdict, why = FAILS, "the iso-force surface is not plane-like"
        return Row("C8", "arm26 (muscle only)", numbers, verdict, why), {"core": core, "wide": wide}

    # ------------------------------------------------------------------------------------------
    def claims(self):
        """(claim id, title, rows, panels) for C1–C8, each under arm26 and its own preset."""
        yield "C1", "Fig. 6: friction and terminal oscillation", *self._pair(self.c1, "fig6")
        yield "C2", "Fig. 7: EPC alone, a step whose accuracy is the model's", *self._pair(self.c2, "fig7")
        yield "C3", "Fig. 7: EPC + GSC reaches 75°", *self._pair(self.c3, "fig7")
        yield "C4", "Fig. 8: gating the PID near steady state", *self._pair(self.c4, "fig8")
        yield "C5", "Fig. 9: the D sweep", *self._pair(self.c5, "fig9")
        r = [self.c6("arm26"), self.c6("fig11"),
             self.c6("fig11", **{"fepc.k_l": 1.0, "fepc.k_v": 1.0})]
        yield "C6", "Fig. 11: FEPC vs EPC", [x[0] for x in r], [x[1] for x in r]
        yield "C7", "Fig. 12: FEPC + GSC at once and the segmented schemes", *self._pair(self.c7, "fig12")
        row, sheet = self.c8()
        yield "C8", "Fig. 5: the muscle's force solution space", [row], sheet

    @staticmethod
    def _pair(fn, preset):
        a, b = fn("arm26"), fn(preset)
        return [a[0], b[0]], [a[1], b[1]]


# --- output ---------------------------------------------------------------------------------------
TRACE_COLUMNS = ("time", "angle", "excitation.flexor", "excitation.extensor",
                 "activation.flexor", "activation.extensor")


def write_traces(path: Path, panels: list[Panel]) -> None:
    """Long-format CSV behind a figure: one row per (plant, run, recorded step)."""
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["preset", "run", "time_s", "angle_deg", *TRACE_COLUMNS[2:]])
        for panel in panels:
            for label, tr in panel.runs.items():
                cols = [tr.columns.index(c) for c in TRACE_COLUMNS]
                for row in tr.data[:, cols]:
                    w.writerow([panel.preset, label, f"{row[0]:.3f}", f"{math.degrees(row[1]):.5f}",
                                *(f"{x:.6f}" for x in row[2:])])


def convergence_section(checks: dict[str, list]) -> list[str]:
    """Markdown: every run behind each claim at the default step and at a 20× smaller one."""
    from .convergence import FINE_FACTOR, MAX_ANGLE_DIFF_DEG, row_cells

    lines = ["## Convergence", "",
             f"Every run above again with a {FINE_FACTOR}× smaller physics step (0.05 ms; the controllers at "
             "1 kHz in both, `armlab converge` for any preset): the largest angle difference at any 1 ms row, "
             f"and the main metrics at 1 ms / at 0.05 ms. Tolerance: {MAX_ANGLE_DIFF_DEG}° at every instant, "
             "2 points of overshoot, 3 % of rise and settling time.", "",
             "| claim | run | controller | max angle diff (deg) | overshoot % | settling s (2 %) | steady error deg | verdict |",
             "|---|---|---|---|---|---|---|---|"]
    keys = ("overshoot_pct", "settling_time_s", "steady_state_error_deg")
    lines += [f"| {claim} | {r.label} | " + row_cells(r, keys) for claim, rows in checks.items() for r in rows]
    return lines + [""]


def write_report(out: Path, rows: list[Row], figures: dict[str, str], wall_s: float, quick: bool,
                 scale: float = 1.0, convergence: dict[str, list] | None = None) -> Path:
    lines = [
        "# armlab reproduction of the paper's claims",
        "",
        f"`armlab reproduce{' --quick' if quick else ''}` — {wall_s:.1f} s wall. Target 75°, start 0°, "
        "antagonist activation 0.1, Table 1 gains, unless a row says otherwise. Each claim is run under "
        "arm26 (the physiological plant) and under the preset built to show it. Run lengths: "
        + ", ".join(f"{c} {scaled_duration(d, scale):g} s" for c, d in DURATION_S.items()) + ".",
        "",
        "| claim | preset | measured | verdict | why |",
        "|---|---|---|---|---|",
    ]
    cell = lambda text: text.replace("|", "\\|")  # a pipe inside a cell would end it
    lines += [f"| {r.claim} | {cell(r.preset)} | {cell(r.numbers)} | {r.verdict} | {cell(r.why)} |" for r in rows]
    lines += [
        "",
        "Notes. MuJoCo's `frictionloss` is a soft constraint: an arm inside the friction dead band still "
        "creeps toward equilibrium (C2 gives the rate), so EPC's 'steady' error shrinks with run length and the "
        "PID's last tenth of a degree is slow. FEPC's gains and the schemes' thresholds are not in the paper; "
        "fig11/fig12 set " + ", ".join(f"{k.split('.')[1]} {v:g}" for k, v in FEPC_LESS_DAMPED.items())
        + " (C6 shows the default gains too).",
        "",
        "## Plants",
        "",
    ]
    lines += [f"- **{p.name}**: {p.summary}. {p.why}." for p in PRESETS.values()]
    if convergence:
        lines += ["", *convergence_section(convergence)]
    lines += ["", "## Figures", ""]
    for claim, png in figures.items():
        lines += [f"- {claim}: ![{claim}]({png}) (traces: `{claim}.csv`)"]
    if quick:
        lines += ["", "_Quick setting: durations cut to a fifth; verdicts are not those of the full run._"]
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def reproduce(out: str | Path = "reproduction", quick: bool = False, figures: bool = True,
              progress: bool | None = None, convergence: bool = False) -> list[Row]:
    """Run every claim, write report.md, a PNG and a CSV per claim into ``out``; return the rows.

    ``progress``: a bar over the claims on stderr (None: when it is a terminal).
    ``convergence``: also run every claim's runs at a 20× smaller step, for the report's table
    (several minutes: the fine runs are 20× the work)."""
    t0 = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rep = Reproduction(quick=quick)
    rows: list[Row] = []
    pngs: dict[str, str] = {}
    checks: dict[str, list] = {}
    with progress_bar(N_CLAIMS, "reproduce", progress, unit="claims") as advance:
        for claim, title, claim_rows, panels in rep.claims():
            rows += claim_rows
            if claim == "C8":
                write_sheet_csv(out / f"{claim}.csv", panels)
            else:
                write_traces(out / f"{claim}.csv", panels)
                checks[claim] = [(f"{p.preset}: {label}", tr) for p in panels for label, tr in p.runs.items()]
            if figures:
                from .figures import plot_claim

                pngs[claim] = plot_claim(out / f"{claim}.png", claim, title, panels).name
            advance(1)
    if convergence:
        checks = converged_runs(checks, rep.scale)
    write_report(out, rows, pngs, time.perf_counter() - t0, quick, rep.scale, checks if convergence else None)
    return rows


def converged_runs(runs: dict[str, list], scale: float) -> dict[str, list]:
    """Each claim's (label, trial) runs against their fine-step limit, batched by duration."""
    from .convergence import compare_trials

    by_duration: dict[float, dict[int, "Trial"]] = {}  # the cache shares trials between claims:
    for claim, labelled in runs.items():               # each distinct one is checked once
        by_duration.setdefault(scaled_duration(DURATION_S[claim], scale), {}).update(
            (id(tr), tr) for _, tr in labelled)
    checked: dict[int, object] = {}
    for d, trials in by_duration.items():
        rows = compare_trials([(str(i), tr) for i, tr in trials.items()], d)
        checked.update(zip(trials, rows))
    return {claim: [dataclasses.replace(checked[id(tr)], label=label) for label, tr in labelled]
            for claim, labelled in runs.items()}


def cmd_reproduce(args) -> int:
    t0 = time.perf_counter()
    try:
        rows = reproduce(args.out, quick=args.quick, figures=not args.no_figures, progress=args.progress,
                         convergence=args.convergence)
    except ImportError as exc:
        print(f"armlab: figures need matplotlib (pip install 'armlab[report]'): {exc}", file=sys.stderr)
        return 2
    for r in rows:
        print(f"{r.claim}  {r.preset:<40} {r.verdict}")
    print(f"wrote {Path(args.out) / 'report.md'} in {time.perf_counter() - t0:.1f} s")
    return 0


def register_cli(subparsers) -> None:
    sub = subparsers.add_parser("reproduce", help="measure the paper's claims C1-C8; write report.md, PNGs, CSVs")
    sub.add_argument("--out", default="reproduction", help="output directory (default ./reproduction)")
    sub.add_argument("--quick", action="store_true", help="durations cut to a fifth (for tests)")
    sub.add_argument("--no-figures", action="store_true", help="skip the PNGs (no matplotlib needed)")
    sub.add_argument("--convergence", action="store_true",
                     help="add a convergence table: every run again at a 20x smaller step (minutes)")
    add_progress_flag(sub)
    sub.set_defaults(func=cmd_reproduce)
