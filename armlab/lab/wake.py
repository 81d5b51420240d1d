"""The windows of one pump pass handed to viser's event loop with a few wake-ups, not one per tab.

viser sends a tab what was queued for it when its event loop is woken: every message queued
outside a ``with target.atomic()`` block, and the end of each such block, wakes it
(``loop.call_soon_threadsafe``: a write to the loop's self-pipe from the pump thread, and a
turn of the loop to read it). The pump draws forty tabs a pass, each in a window of its own,
so that was forty wake-ups a pass, each a turn of viser's loop for one tab. :class:`Wakes`
keeps each tab's window closed the same way ``atomic()`` does, but instead of waking the loop
at its end it notes the tab; every :data:`WAKE_EVERY` tabs, and at the end of the pass,
:meth:`Wakes.wake` wakes the loop once, and that one turn releases every noted tab's window.
What each tab receives is unchanged: the same messages in the same window, sent at the latest
a few milliseconds later (once the next few tabs are drawn; a turn of the loop for another
reason may send it sooner, as viser also flags new messages from the queueing thread).
Measured with ``python -m armlab.harness.serve_bench``.

Reads viser's private message buffers (``ClientHandle._websock_connection``, the buffer's
``atomic_counter``, ``buffer_lock``, ``message_event`` and ``event_loop``), checked against
viser 1.1.1; on any other layout each window is viser's own ``atomic()``.
"""

from __future__ import annotations

import contextlib


def _buffer(target):
    """The message buffer a ClientHandle's or a ViserServer's messages go to, or None."""
    try:
        conn = getattr(target, "_websock_connection", None)
        if conn is None:  # the server: its broadcast buffer
            conn = target._websock_server
        buf = conn.get_message_buffer()
        buf.atomic_counter, buf.buffer_lock, buf.message_event, buf.event_loop  # noqa: B018 (the layout checked)
        return buf
    except AttributeError:
        return None


def _release(buffers) -> None:
    """On viser's event loop: let each buffer's producer send what its window holds."""
    for buf in buffers:
        if buf.atomic_counter == 0:
            buf.message_event.set()


WAKE_EVERY = 8  # windows released per wake-up: the pass's sending spread over it, not one burst at its end


class Wakes:
    """Windows of one pump pass; :meth:`wake` at the end of the pass (and every ``every``
    windows on the way, so viser's thread sends while the pump still draws)."""

    def __init__(self, every: int = WAKE_EVERY):
        self._due: list = []
        self.every = max(1, int(every))

    @contextlib.contextmanager
    def window(self, target):
        """As ``with target.atomic():``, but the tab is woken by :meth:`wake`."""
        buf = _buffer(target)
        if buf is None:
            with target.atomic():
                yield
            return
        with buf.buffer_lock:
            buf.atomic_counter += 1
        try:
            yield
        finally:
            with buf.buffer_lock:
                buf.atomic_counter -= 1
            self._due.append(buf)
            if len(self._due) >= self.every:
                self.wake()

    def wake(self) -> None:
        """Wake viser's event loop once for the windows closed since the last wake."""
        due, self._due = self._due, []
        if not due:
            return
        try:
            due[0].event_loop.call_soon_threadsafe(_release, due)
        except RuntimeError:  # the loop is closed (the server stopped): nothing to send to
            pass
