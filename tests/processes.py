"""Process-tree helpers for the tests that kill a parent and look for what it left (Linux /proc)."""

import os
import time


def _stat(pid: int) -> tuple[int, str] | None:
    """(parent pid, state letter) of ``pid``, or None when it is gone."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            text = fh.read()
    except OSError:
        return None
    state, ppid = text[text.rindex(")") + 2:].split()[:2]  # the name may hold spaces and ')'
    return int(ppid), state


def descendants(pid: int) -> set[int]:
    """Every live process below ``pid`` now."""
    children: dict[int, list[int]] = {}
    for name in os.listdir("/proc"):
        if name.isdigit():
            st = _stat(int(name))
            if st is not None:
                children.setdefault(st[0], []).append(int(name))
    found, todo = set(), [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            if child not in found:
                found.add(child)
                todo.append(child)
    return {p for p in found if alive(p)}


def alive(pid: int) -> bool:
    """Running or sleeping; a zombie (exited, not yet reaped by whoever adopted it) is not alive."""
    st = _stat(pid)
    return st is not None and st[1] not in ("Z", "X")


def still_alive_after(pids: set[int], seconds: float) -> set[int]:
    """The ``pids`` still alive once ``seconds`` have passed (returns early when none is)."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        if not any(alive(p) for p in pids):
            return set()
        time.sleep(0.1)
    return {p for p in pids if alive(p)}
