"""Target programs for continuous demos: hold one angle, step between two, or a slow sine."""

from __future__ import annotations

import math
from dataclasses import dataclass

PROGRAMS = ("hold", "steps", "sine")
SINE_UPDATE_S = 0.05  # a sine target moves in 50 ms stairs: each move re-prepares the controller


@dataclass(frozen=True)
class TargetProgram:
    """What the target angle does over simulated time.

    ``hold``: the target slider's angle. ``steps``: that angle for half a period, then
    ``other_deg`` for the other half. ``sine``: between ``other_deg`` and the target slider's
    angle, starting at ``other_deg``.
    """

    kind: str = "hold"
    other_deg: float = 30.0
    period_s: float = 4.0

    def __post_init__(self):
        if self.kind not in PROGRAMS:
            raise ValueError(f"unknown target program '{self.kind}'; choose from {', '.join(PROGRAMS)}")
        if not (self.period_s > 0 and math.isfinite(self.period_s)):
            raise ValueError(f"program period must be a positive number of seconds, got {self.period_s}")

    @property
    def constant(self) -> bool:
        """Whether the target is the slider's angle at every time (the loop then reads it once)."""
        return self.kind == "hold"

    def target_at(self, t_s: float, target_deg: float) -> float:
        """The target (deg) at ``t_s`` seconds since the program started."""
        if self.kind == "hold":
            return target_deg
        if self.kind == "steps":
            first_half = (t_s % self.period_s) < 0.5 * self.period_s
            return target_deg if first_half else self.other_deg
        t = math.floor(t_s / SINE_UPDATE_S) * SINE_UPDATE_S
        mid, amp = 0.5 * (target_deg + self.other_deg), 0.5 * (target_deg - self.other_deg)
        return mid - amp * math.cos(2 * math.pi * t / self.period_s)
