"""Controllers by their ``--controller`` name."""

from __future__ import annotations

from .base import Controller
from .constant import ConstantController
from .epc import EpcController
from .fepc import FepcController, FepcGscController
from .gsc import EpcGscController
from .schemes import FepcFreezeGsc, FepcThenGsc

CONTROLLERS: dict[str, type[Controller]] = {
    c.name: c
    for c in (
        ConstantController,
        EpcController,
        EpcGscController,
        FepcController,
        FepcGscController,
        FepcFreezeGsc,
        FepcThenGsc,
    )
}


def make_controller(name: str) -> Controller:
    try:
        return CONTROLLERS[name]()
    except KeyError:
        raise ValueError(f"unknown controller '{name}'; choose from {', '.join(CONTROLLERS)}") from None
