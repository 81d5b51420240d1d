"""The reproduction's figures, in the paper's style: angle curves over time, activation curves,
and the muscle's force solution space. Needs matplotlib (extra ``armlab[report]``), imported here
only, so the rest of armlab runs without it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


# claims whose paper figure also shows the muscles' activations (Fig. 7b, Fig. 11); the others
# get a zoom on the target instead, where steady errors and slow creep live
WITH_ACTIVATION = ("C2", "C3", "C6")
ZOOM_DEG = 3.0


def _save(plt, fig, path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)  # a report draws many: free each once written
    return Path(path)


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")  # files only; never needs a display
    import matplotlib.pyplot as plt

    return plt


def plot_claim(path: Path, claim: str, title: str, panels) -> Path:
    """One PNG: a column per plant (arm26, then the claim's preset); angle on top, activations
    below where the paper shows them. For C8, ``panels`` are the force sheets instead."""
    if claim == "C8":
        return plot_solution_space(path, title, panels)
    plt = _pyplot()
    second = "activation" if claim in WITH_ACTIVATION else "zoom"
    fig, axes = plt.subplots(2, len(panels), figsize=(4.6 * len(panels), 6.2), squeeze=False, sharex="col")
    for col, panel in enumerate(panels):
        top, low = axes[0, col], axes[1, col]
        target = None
        for i, (label, tr) in enumerate(panel.runs.items()):
            name = label + (" (diverged)" if tr.diverged else "")
            top.plot(tr.time, tr.angle_deg, color=f"C{i}", lw=1.4, label=name)
            target = tr.values["target_deg"]
            if second == "activation":
                low.plot(tr.time, tr.column("activation.flexor"), color=f"C{i}", lw=1.2, label=f"{label} primary")
                low.plot(tr.time, tr.column("activation.extensor"), color=f"C{i}", lw=1.0, ls="--",
                         label=f"{label} secondary")
            else:
                low.plot(tr.time, tr.angle_deg, color=f"C{i}", lw=1.2, label=name)
        if target is not None:
            for ax in (top, low) if second == "zoom" else (top,):
                ax.axhline(target, color="0.4", lw=0.8, ls=":", label=f"target {target:g}°")
            if second == "zoom":
                low.set_ylim(target - ZOOM_DEG, target + ZOOM_DEG)
        top.set_title(panel.preset, fontsize=10)
        top.set_ylabel("elbow angle (deg)")
        low.set_ylabel("activation" if second == "activation" else f"angle, ±{ZOOM_DEG:g}° about target")
        for ax in (top, low):
            ax.grid(alpha=0.3)
        top.legend(fontsize=7, loc="lower right")
        if second == "activation":
            low.legend(fontsize=6, loc="upper right", ncol=2)
        low.set_xlabel("time (s)")
    fig.suptitle(f"{claim} — {title}", fontsize=11)
    return _save(plt, fig, path)


def _axes3d(ax, title: str) -> None:
    ax.set_xlabel("activation a")
    ax.set_ylabel("fiber length L/L0")
    ax.set_zlabel("fiber velocity v (m/s)")
    ax.set_title(title, fontsize=10)
    ax.view_init(elev=22, azim=-125)


def plot_solution_space(path: Path, title: str, sheets: dict) -> Path:
    """Fig. 5 style: (a) iso-force sheets at several forces, (b) the 120 N sheet with its plane fit."""
    from .params import defaults
    from .solution_space import force_sheet

    plt = _pyplot()
    values = defaults()
    vmax = values["flexor.max_contraction_velocity"] * values["flexor.optimal_fiber_length"]  # m/s
    fig = plt.figure(figsize=(11, 4.8))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    pts = []
    for f in np.linspace(20.0, 900.0, 12):
        sh = force_sheet(values, float(f), a_range=(0.1, 1.0), l_range=(0.6, 1.4), n=14)
        pts.append(np.column_stack([sh["a"].ravel(), sh["l"].ravel(), sh["v"].ravel(), np.full(sh["v"].size, f)]))
    pts = np.vstack(pts)
    pts = pts[np.abs(pts[:, 2]) <= vmax]  # beyond ±Vmax the curve is a linear extrapolation, not muscle
    sc = ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], c=pts[:, 3], cmap="plasma", s=4)
    fig.colorbar(sc, ax=ax, shrink=0.6, pad=0.12, label="fiber force (N)")
    _axes3d(ax, "(a) solution space: force over (a, L, v), |v| ≤ Vmax")
    ax = fig.add_subplot(1, 2, 2, projection="3d")
    sh = sheets["core"]
    ax.plot_surface(sh["a"], sh["l"], sh["v"], cmap="viridis", alpha=0.9, linewidth=0)
    c = sh["plane"]
    ax.plot_wireframe(sh["a"], sh["l"], c[0] + c[1] * sh["a"] + c[2] * sh["l"], color="k", lw=0.4,
                      rstride=8, cstride=8)
    _axes3d(ax, f"(b) {sh['force_n']:g} N sheet and its plane fit (R² = {sh['r2']:.3f})")
    fig.suptitle(f"C8 — {title} (flexor)", fontsize=11)
    return _save(plt, fig, path)


def plot_tune(path: Path, before, after, title: str) -> Path:
    """``armlab tune --out``: the angle on every scenario before (dashed) and after tuning;
    ``before``, ``after`` are matching lists of ``armlab.tune.ScenarioRun``."""
    plt = _pyplot()
    n = len(after)
    cols = min(3, n)
    rows = -(-n // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.0 * rows), squeeze=False, sharex=True)
    for ax, b, a in zip(axes.ravel(), before, after):
        for run, label, style in ((b, "before", dict(color="0.55", ls="--")), (a, "after", dict(color="C0"))):
            tr = run.trial
            ax.plot(tr.time, tr.angle_deg, lw=1.3, label=label + (" (diverged)" if tr.diverged else ""), **style)
        ax.axhline(a.values["target_deg"], color="0.3", lw=0.8, ls=":", label="target")
        ax.set_title(" ".join(f"{k}={v:g}" for k, v in a.scenario.items()) or "base", fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="lower right")
    for ax in axes.ravel()[n:]:
        ax.set_visible(False)
    for ax in axes[:, 0]:
        ax.set_ylabel("elbow angle (deg)")
    for ax in axes[-1]:
        ax.set_xlabel("time (s)")
    fig.suptitle(title, fontsize=11)
    return _save(plt, fig, path)
