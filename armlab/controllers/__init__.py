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


# Parameter groups every run depends on whatever the controller: the trial, the plant and its
# muscles (activation dynamics included), and the payload the plant carries unbeknown to EPC.
PLANT_GROUPS = ("target", "plant", "activation", "muscle.")
PLANT_PARAMS = ("model_error.payload_kg",)


def in_plant_groups(group: str) -> bool:
    """Whether parameter group ``group`` is one of :data:`PLANT_GROUPS` ('muscle.' a prefix)."""
    return any(group == g or (g.endswith(".") and group.startswith(g)) for g in PLANT_GROUPS)


def parameter_matters(name: str, controller: str) -> bool:
    """Whether parameter ``name`` can change a run of ``controller``: the plant uses it, or the
    controller reads its group (``Controller.groups``)."""
    from ..params import BY_NAME

    group = BY_NAME[name].group
    if name in PLANT_PARAMS or in_plant_groups(group):
        return True
    return group in getattr(CONTROLLERS.get(controller), "groups", ())
