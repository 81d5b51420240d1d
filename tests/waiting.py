"""Polling for the lab's tests: no timing assertions, just 'eventually, or fail after timeout'."""

import time


def until(fn, timeout=20.0, every=0.05):
    """fn() once it is truthy, polling every ``every`` s; its last value after ``timeout`` s."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        v = fn()
        if v:
            return v
        time.sleep(every)
    return fn()
