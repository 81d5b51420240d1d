"""How far behind one tab is on the wire: the bytes sent to it that it has not yet taken.

A tab on a slow network does not slow the others (viser writes to every tab from its own task),
and viser's per-tab queue keeps only the newest update of each element. But below viser, the
operating system's send buffer for the tab's socket grows on its own up to ``tcp_wmem``'s
maximum (4 MB here): measured with a tab reading 4 KB/s, 3.5 MB of old frames queued in the
kernel — a quarter of an hour of backlog, so the tab saw nothing current, and its answer to the
server's keep-alive ping came too late to keep the connection. The pump therefore skips drawing
a tab whose backlog is over :data:`MAX_BACKLOG_BYTES`: what it would have drawn is dropped (the
next frame carries the newest state anyway), and once the tab has caught up it is drawn again.

Reads viser's private connection table (``ViserServer._websock_server._live_connections``),
checked against viser 1.1.1; on any other layout it reports no backlog, i.e. the lab behaves as
before.
"""

from __future__ import annotations

import struct

import viser

try:
    import fcntl
    import termios
except ImportError:  # not a Unix: only asyncio's own buffer is seen
    fcntl = termios = None

CHECKED_VISER = "1.1.1"
MAX_BACKLOG_BYTES = 16 * 1024  # a tab is drawn again once it has taken nearly all it was sent
_OUTQ = getattr(termios, "TIOCOUTQ", None) if termios else None  # Linux: bytes in a socket's send queue, not yet acknowledged
_warned = False


def unsent_bytes(server: viser.ViserServer, client_id: int) -> int:
    """Bytes queued for ``client_id`` that its tab has not acknowledged: asyncio's write buffer
    plus the kernel's send queue. 0 if the tab is gone or the layout is not viser 1.1.1's."""
    global _warned
    try:
        conn = server._websock_server._live_connections.get(client_id)
        if conn is None:
            return 0
        transport = conn.transport
        n = transport.get_write_buffer_size()
        sock = transport.get_extra_info("socket")
    except AttributeError:
        if not _warned:
            _warned = True
            print(f"armlab lab: cannot read tabs' backlog under viser {viser.__version__} "
                  f"(checked with {CHECKED_VISER}); slow tabs are drawn as the others", flush=True)
        return 0
    if sock is not None and _OUTQ is not None:
        try:
            n += struct.unpack("i", fcntl.ioctl(sock.fileno(), _OUTQ, b"\0\0\0\0"))[0]
        except (OSError, ValueError):  # closed meanwhile
            pass
    return n
