"""The muscle's force solution space (paper Fig. 5): which (v, a, L) give a fiber force F.

With F = F0·(a·fL(L)·fV(v) + fPE(L)) (fiber direction, flexor: no pennation), a fixed force
leaves a 2-D set of solutions: for each (a, L) one fiber velocity v, from Thelen's
force–velocity inverse (``fiber_velocity_norm``). The paper calls the 120 N set a plane.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from .muscle import active_force_length, fiber_velocity_norm, passive_force_length
from .plant import muscle_params


def fiber_velocity(values: dict[str, float], force_n: float, a: float, l_norm: float, muscle: str = "flexor") -> float:
    """Fiber velocity (m/s, lengthening > 0) at which the muscle makes ``force_n`` at (a, L/L0)."""
    p = muscle_params(values, muscle)
    f_active = force_n / p.max_isometric_force - passive_force_length(l_norm)
    v_norm = fiber_velocity_norm(a, active_force_length(l_norm), f_active)
    return v_norm * p.max_contraction_velocity * p.optimal_fiber_length


def force_sheet(values: dict[str, float], force_n: float, a_range=(0.2, 1.0), l_range=(0.7, 1.3), n: int = 41) -> dict:
    """The iso-force sheet v(a, L) on an n×n grid, and how plane-like it is.

    Returns {"a", "l", "v"} (n, n) arrays (activation, L/L0, m/s), the least-squares plane
    coefficients (v ≈ c0 + c1·a + c2·L) and its R².
    """
    a, l = np.meshgrid(np.linspace(*a_range, n), np.linspace(*l_range, n))
    v = np.vectorize(lambda ai, li: fiber_velocity(values, force_n, ai, li))(a, l)
    x = np.column_stack([np.ones(a.size), a.ravel(), l.ravel()])
    coef, *_ = np.linalg.lstsq(x, v.ravel(), rcond=None)
    resid = v.ravel() - x @ coef
    r2 = 1.0 - float(resid @ resid) / float(np.sum((v - v.mean()) ** 2))
    return {"force_n": force_n, "a": a, "l": l, "v": v, "plane": coef, "r2": r2}


def write_sheet_csv(path: Path, sheets: dict[str, dict]) -> None:
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["region", "force_n", "activation", "fiber_length_norm", "fiber_velocity_m_s"])
        for region, sh in sheets.items():
            for ai, li, vi in zip(sh["a"].ravel(), sh["l"].ravel(), sh["v"].ravel()):
                w.writerow([region, sh["force_n"], f"{ai:.4f}", f"{li:.4f}", f"{vi:.6f}"])
