"""Controllers by their ``--controller`` name."""

from __future__ import annotations

from .base import Controller
from .constant import ConstantController

CONTROLLERS: dict[str, type[Controller]] = {c.name: c for c in (ConstantController,)}


def make_controller(name: str) -> Controller:
    try:
        return CONTROLLERS[name]()
    except KeyError:
        raise ValueError(f"unknown controller '{name}'; choose from {', '.join(CONTROLLERS)}") from None
