"""One measured speed-up of viser 1.1.1's handle creation, applied at import (viser's files untouched).

Every GUI element and scene node viser creates resolves its property types with
``typing.get_type_hints`` once per *handle* (a ``cached_property`` on the instance): measured
0.2 ms a handle, ~15 ms of the ~70 ms a sandbox session takes to build (69 handles), all of it
recomputing the same few dictionaries. Here the dictionary is computed once per property class
and shared, read-only, as viser uses it. Applied only to viser 1.1.1 with the attribute as
expected; otherwise nothing changes.
"""

from __future__ import annotations

from functools import cached_property
from typing import get_type_hints

import viser

CHECKED_VISER = "1.1.1"
_HINTS: dict[type, dict] = {}


def _class_prop_hints(self) -> dict:
    kind = type(self._impl.props)
    hints = _HINTS.get(kind)
    if hints is None:
        hints = _HINTS[kind] = get_type_hints(kind)
    return hints


def apply() -> bool:
    """Share the property hints per class; True if applied (viser 1.1.1 as checked)."""
    try:
        from viser._assignable_props_api import AssignablePropsBase
    except ImportError:
        return False
    current = AssignablePropsBase.__dict__.get("_prop_hints")
    if viser.__version__ != CHECKED_VISER or not isinstance(current, cached_property):
        return isinstance(current, property) and current.fget is _class_prop_hints
    AssignablePropsBase._prop_hints = property(_class_prop_hints, doc=current.__doc__)
    return True
