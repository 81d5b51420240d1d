"""The controller interface: reset with the trial's parameters, then excitations per snapshot."""

from __future__ import annotations

from abc import ABC, abstractmethod
from pathlib import Path
from typing import ClassVar

from ..sim import Snapshot


class Controller(ABC):
    """Maps the arm's snapshot to (flexor, extensor) excitations in [0, 1].

    ``groups`` names the parameter groups (see ``armlab.params``) this controller reads, so the
    lab shows only those. A controller keeps its own model of the plant if it needs one; it never
    touches the simulation's MuJoCo data. One that can take a new target mid-run without starting
    over (the lab's step and sine programs) also defines ``set_target(target_deg)``.
    """

    name: ClassVar[str]
    groups: ClassVar[tuple[str, ...]] = ()
    summary: ClassVar[str] = ""

    @abstractmethod
    def reset(self, values: dict[str, float], model_path: str | Path | None = None) -> None:
        """Prepare for a trial with these resolved parameter values."""

    @abstractmethod
    def compute(self, snap: Snapshot) -> tuple[float, float]:
        """Excitations (flexor, extensor) for the next step."""

    def signals(self) -> dict[str, float]:
        """Internal signals worth plotting (feedforward, PID terms, active band...), by name."""
        return {}

    def initial_activation(self) -> tuple[float, float] | None:
        """Activations to start the trial from, or None for the resting minimum."""
        return None
