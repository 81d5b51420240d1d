"""Two measured speed-ups of viser 1.1.1, applied by :func:`apply` (viser's files untouched).

*Handle creation.* Every GUI element and scene node viser creates resolves its property types with
``typing.get_type_hints`` once per *handle* (a ``cached_property`` on the instance): measured
0.2 ms a handle, ~15 ms of the ~70 ms a sandbox session takes to build (69 handles), all of it
recomputing the same few dictionaries. Here the dictionary is computed once per property class
and shared, read-only, as viser uses it.

*Casting an assigned property.* Every assignment to a handle's property (a markdown's content,
a button's label) runs ``_cast_value_recursive``, which compares the property's type hint with
``npt.NDArray[np.float16]`` and three more — each built anew by subscripting at every call
(typing's substitution machinery: measured a third of a text update's CPU in the pump). Here
the four are built once; the comparisons and casts are viser's.

*Serializing what a frame sends.* viser's event loop turns every message of a window into a
dict with ``Message.as_serializable_dict``, which walks each field against its type hint
(``typing.get_origin``/``get_args``, ``dataclasses.is_dataclass`` per value): measured a quarter
of that thread's CPU per scene frame and a third per plot refresh at 20 sandbox tabs. The few
messages a running lab sends many times a second (a pose, a scene node's or a GUI element's
property update) get a direct version that builds the same dict (and extracts the same binary
buffers) when every value is of a plain type (str, int, float, bool, None, a C-contiguous
numpy array, tuples, lists and dicts of them), and hands anything else to viser's own.

Both apply only to viser 1.1.1 with its attributes as expected; otherwise nothing changes.
"""

from __future__ import annotations

from functools import cached_property
from typing import get_type_hints

import numpy as np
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
    """Every speed-up; True if the handle one is applied (viser 1.1.1 as checked)."""
    apply_serializers()
    _apply_cast()
    return _apply_hints()


_ARRAY_HINTS = None  # npt.NDArray[float16, float32, float64, uint8], built once by _apply_cast
_colors_to_uint8 = None  # viser's, bound by _apply_cast
viser_cast = None  # viser's own _cast_value_recursive, kept by _apply_cast (the tests compare)


def _cast_value_recursive(self, hint, value, prop_name: str):
    """viser 1.1.1's ``AssignablePropsBase._cast_value_recursive`` with its hints built once."""
    f16, f32, f64, u8 = _ARRAY_HINTS
    if hint == f16:
        return np.asarray(value).astype(np.float16)
    elif hint == f32:
        return np.asarray(value).astype(np.float32)
    elif hint == f64:
        return np.asarray(value).astype(np.float64)
    elif hint == u8 and "color" in prop_name:
        return _colors_to_uint8(value)
    if isinstance(value, np.ndarray):
        return value
    if (isinstance(value, tuple) and hasattr(hint, "__origin__") and hint.__origin__ is tuple
            and hasattr(hint, "__args__") and len(hint.__args__) == 2 and hint.__args__[1] is ...):
        element_type = hint.__args__[0]
        return tuple(self._cast_value_recursive(element_type, item, prop_name) for item in value)
    return value


def _apply_cast() -> bool:
    global _ARRAY_HINTS, _colors_to_uint8, viser_cast
    try:
        import numpy.typing as npt
        from viser._assignable_props_api import AssignablePropsBase, colors_to_uint8
    except ImportError:
        return False
    current = AssignablePropsBase.__dict__.get("_cast_value_recursive")
    if current is _cast_value_recursive:
        return True
    if viser.__version__ != CHECKED_VISER or current is None:
        return False
    _ARRAY_HINTS = tuple(npt.NDArray[t] for t in (np.float16, np.float32, np.float64, np.uint8))
    _colors_to_uint8, viser_cast = colors_to_uint8, current
    AssignablePropsBase._cast_value_recursive = _cast_value_recursive
    return True


def _apply_hints() -> bool:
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


# --- serializing ------------------------------------------------------------------------------------
# message class name → its wire fields as viser 1.1.1 declares them, and which of them hold one
# tuple of floats (a pose); the others are a str or a dict of values typed Any
FAST_MESSAGES = {
    "SetPositionMessage": (("name", "position", "owner"), "position"),
    "SetOrientationMessage": (("name", "wxyz", "owner"), "wxyz"),
    "GuiUpdateMessage": (("uuid", "updates"), None),
    "SceneNodeUpdateMessage": (("name", "updates", "owner"), None),
}
_PLAIN = frozenset((str, int, float, bool, type(None)))


class _Fallback(Exception):
    """A value of a type left to viser's own serializer."""


def _plain(v, buffers):
    """``v`` as viser's serializer has a value typed Any; raises _Fallback for any other type."""
    t = type(v)
    if t in _PLAIN:
        return v
    if t is np.ndarray and v.flags.c_contiguous:
        if buffers is None:
            return v.data
        buffers.append(v.data)
        return {"__binary_index": len(buffers) - 1, "dtype": v.dtype.str}
    if t is tuple:
        return tuple([_plain(x, buffers) for x in v])
    if t is list:
        return [_plain(x, buffers) for x in v]
    if t is dict:
        return {k: _plain(x, buffers) for k, x in v.items()}
    raise _Fallback


def _fast_serializer(cls, fields: tuple[str, ...], floats: str | None, slow):
    name = cls.__name__

    def as_serializable_dict(self, binary_buffers=None):
        d = self.__dict__
        mark = len(binary_buffers) if binary_buffers is not None else 0
        out = {}
        try:
            for f in fields:
                v = d[f]
                if f == floats:
                    if type(v) is not tuple or any(type(x) is not float for x in v):
                        raise _Fallback
                    out[f] = v
                elif type(v) is str:
                    out[f] = v
                elif type(v) is dict:
                    out[f] = _plain(v, binary_buffers)
                else:
                    raise _Fallback
        except (_Fallback, KeyError):  # KeyError: a field left at its class default
            if binary_buffers is not None:
                del binary_buffers[mark:]  # viser's own extracts them again
            return slow(self, binary_buffers)
        out["type"] = name
        return out

    as_serializable_dict.__doc__ = f"{name} as viser's serializer has it, without its type walk."
    as_serializable_dict.armlab_fast = True
    return as_serializable_dict


def apply_serializers() -> bool:
    """Install the direct serializers on viser 1.1.1's hot messages; True if installed."""
    try:
        from viser import _messages as vm
        from viser.infra._messages import Message, wire_field_names
    except ImportError:
        return False
    if viser.__version__ != CHECKED_VISER:
        return False
    slow = Message.as_serializable_dict
    classes = {n: getattr(vm, n, None) for n in FAST_MESSAGES}
    if any(c is None or wire_field_names(c) != FAST_MESSAGES[n][0]
           or "as_serializable_dict" in c.__dict__ and not getattr(c.__dict__["as_serializable_dict"], "armlab_fast", False)
           for n, c in classes.items()):
        return False  # not the layout checked: viser's own serializer everywhere
    for n, c in classes.items():
        if "as_serializable_dict" not in c.__dict__:
            fields, floats = FAST_MESSAGES[n]
            c.as_serializable_dict = _fast_serializer(c, fields, floats, slow)
    return True
