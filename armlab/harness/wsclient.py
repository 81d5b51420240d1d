"""A light browser stand-in: one websocket speaking viser's wire protocol, no rendering.

Used by the load and soak scripts and the fault tests, where thirty Chromium tabs would cost
more CPU than the server they measure. It does what a tab does on the wire: connects with the
``viser-v<version>`` subprotocol, sends a camera message (viser counts a client only after it),
decodes every window the server sends (zstd-compressed msgpack, then raw 8-byte-aligned
buffers), keeps the GUI elements by label, counts scene frames and plot updates, collects
notifications, modals and file downloads, and can set a control, click a button or upload a file.
It also notes when its lab first *worked* (:meth:`VirtualTab.working`): the controls, a scene
frame and a plot refresh have all arrived — what a student sees as "the lab has loaded".
:class:`SlowTab` is the same tab on a slow network: it reads at a set byte rate, or not at all.

It leans on viser's private message classes (``viser.infra._messages``) for the outgoing side,
so it is pinned to the installed viser version, as a browser page is.
"""

from __future__ import annotations

import asyncio
import re
import socket
import threading
import time
import uuid as uuidlib
from dataclasses import dataclass, field

import msgspec
import viser
import zstandard
from viser import _messages as vm

SCENE_PREFIX = "/arm/body"  # a window moving one of these nodes is one scene frame
_SIM_TIME = re.compile(r"· t = ([0-9.]+) s ·")  # armlab.lab.gui.status_text


def _align8(n: int) -> int:
    return n + (8 - n % 8) % 8


def decode_window(raw: bytes) -> list[dict]:
    """The messages of one server → client websocket frame, binary placeholders resolved to bytes."""
    size = int.from_bytes(raw[0:8], "little")
    csize = int.from_bytes(raw[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(raw[16:16 + csize], max_output_size=size)
    doc = msgspec.msgpack.decode(inner)
    buffers, offset = [], 16 + csize
    for n in doc.get("binaryBufferLengths", ()):
        offset = _align8(offset)
        buffers.append(raw[offset:offset + n])
        offset += n

    def resolve(v):
        if isinstance(v, dict):
            if "__binary_index" in v and "dtype" in v:
                return buffers[v["__binary_index"]]
            return {k: resolve(x) for k, x in v.items()}
        if isinstance(v, list):
            return [resolve(x) for x in v]
        return v

    return [resolve(m) for m in doc["messages"]] if buffers else doc["messages"]


def window_costs(raw: bytes) -> list[tuple[dict, int]]:
    """Each message of one window with its share of the window's bytes on the wire: its own
    binary buffers, plus the compressed msgpack part split in proportion to its encoded size."""
    size = int.from_bytes(raw[0:8], "little")
    csize = int.from_bytes(raw[8:16], "little")
    doc = msgspec.msgpack.decode(zstandard.ZstdDecompressor().decompress(raw[16:16 + csize], max_output_size=size))
    lengths = doc.get("binaryBufferLengths", ())
    messages = doc["messages"]
    encoded = [len(msgspec.msgpack.encode(m)) for m in messages]
    shared = len(raw) - sum(lengths)  # header, compressed part, alignment padding
    total = sum(encoded) or 1

    def binary(v) -> int:
        if isinstance(v, dict):
            if "__binary_index" in v and "dtype" in v:
                return lengths[v["__binary_index"]]
            return sum(binary(x) for x in v.values())
        if isinstance(v, list):
            return sum(binary(x) for x in v)
        return 0

    return [(m, binary(m) + shared * e // total) for m, e in zip(messages, encoded)]


@dataclass
class Gui:
    uuid: str
    kind: str  # the message type, e.g. GuiSliderMessage
    props: dict


@dataclass
class TabState:
    """What one stand-in tab has received so far (read it from any thread)."""

    opened_at: float = 0.0  # perf_counter when the tab began to connect
    connected_at: float = 0.0  # ... when the websocket was open
    working_at: float | None = None  # ... when controls, a scene frame and a plot refresh had all come
    working_bytes: int = 0  # bytes received by then (the first page's weight on the network)
    windows: int = 0
    bytes_in: int = 0
    frames: list[float] = field(default_factory=list)  # arrival times of scene frames
    plots: list[float] = field(default_factory=list)  # arrival times of the first chart's data updates
    gui: dict[str, Gui] = field(default_factory=dict)  # uuid → element, in creation order
    notifications: list[tuple[str, str]] = field(default_factory=list)  # (title, body)
    modals: list[str] = field(default_factory=list)  # titles
    downloads: dict[str, bytes] = field(default_factory=dict)  # filename → content (last one)
    bytes_by_kind: dict[str, int] = field(default_factory=dict)  # what the bytes carried (count_kinds)
    closed: bool = False


class VirtualTab:
    """One connection on ``url``; run it on an asyncio loop with :meth:`run`."""

    def __init__(self, url: str, decode_binary: bool = True, count_kinds: bool = False):
        # ``count_kinds``: also split the bytes received by what they carry (plot, scene, text…)
        self.url = url.replace("http://", "ws://").replace("https://", "wss://")
        self.state = TabState()
        self.decode_binary = decode_binary
        self.count_kinds = count_kinds
        self._ws = None
        self._transfers: dict[str, dict] = {}
        self._lock = threading.Lock()

    # --- wire ---------------------------------------------------------------------------------------
    def _connect(self):
        import websockets

        return websockets.connect(self.url, subprotocols=[f"viser-v{viser.__version__}"],
                                  max_size=None, compression=None)

    async def run(self, until: asyncio.Event) -> None:
        """Connect, receive until ``until`` is set or the server closes, then close."""
        self.state.opened_at = time.perf_counter()
        async with self._connect() as ws:
            self._ws = ws
            self.state.connected_at = time.perf_counter()
            await self._send(vm.ViewerCameraMessage(
                wxyz=(1.0, 0.0, 0.0, 0.0), position=(0.0, -1.0, 0.3), fov=0.9, near=0.01, far=100.0,
                image_height=900, image_width=1200, look_at=(0.0, 0.0, 0.0), up_direction=(0.0, 0.0, 1.0)))
            receiver = asyncio.ensure_future(self._receive(ws))
            stopper = asyncio.ensure_future(until.wait())
            await asyncio.wait({receiver, stopper}, return_when=asyncio.FIRST_COMPLETED)
            receiver.cancel()
            stopper.cancel()
        self.state.closed = True

    async def _send(self, message) -> None:
        await self._ws.send(msgspec.msgpack.encode(message.as_serializable_dict()))

    async def _receive(self, ws) -> None:
        async for raw in ws:
            self._on_window(raw)

    def _on_window(self, raw: bytes) -> None:
        now = time.perf_counter()
        messages = decode_window(raw)
        s = self.state
        with self._lock:
            s.windows += 1
            s.bytes_in += len(raw)
            if self.count_kinds:
                for m, n in window_costs(raw):
                    k = self._kind(m)
                    s.bytes_by_kind[k] = s.bytes_by_kind.get(k, 0) + n
            moved = False
            for m in messages:
                kind = m.get("type", "")
                if kind in ("SetPositionMessage", "SetOrientationMessage"):
                    moved = moved or str(m.get("name", "")).startswith(SCENE_PREFIX)
                elif kind == "GuiUpdateMessage":
                    g = s.gui.get(m["uuid"])
                    if g is not None:
                        g.props.update(m["updates"])
                        if g.kind == "GuiUplotMessage" and "data" in m["updates"] and self._first_plot(g):
                            s.plots.append(now)  # one chart's refreshes: the rate a student sees
                elif kind == "GuiModalMessage":
                    s.modals.append(m.get("title", ""))
                elif kind.startswith("Gui") and "props" in m and "uuid" in m:
                    s.gui[m["uuid"]] = Gui(m["uuid"], kind, dict(m["props"]))
                elif kind == "GuiRemoveMessage":
                    s.gui.pop(m["uuid"], None)
                elif kind in ("NotificationShowMessage", "NotificationUpdateMessage"):
                    p = m["props"]
                    s.notifications.append((p.get("title", ""), p.get("body", "")))
                elif kind == "FileTransferStartDownload":
                    self._transfers[m["transfer_uuid"]] = {"name": m["filename"], "n": m["part_count"], "parts": {}}
                elif kind == "FileTransferPart":
                    t = self._transfers.get(m["transfer_uuid"])
                    if t is not None:
                        t["parts"][m["part_index"]] = bytes(m["content"])
                        if len(t["parts"]) == t["n"]:
                            s.downloads[t["name"]] = b"".join(t["parts"][i] for i in range(t["n"]))
                            del self._transfers[m["transfer_uuid"]]
            if moved:
                s.frames.append(now)
            if s.working_at is None and s.frames and s.plots and self._has_controls():
                s.working_at, s.working_bytes = now, s.bytes_in

    def _has_controls(self) -> bool:
        return any(g.kind == "GuiButtonMessage" and g.props.get("label") in ("Play", "Pause")
                   for g in self.state.gui.values())

    def working(self) -> float | None:
        """Seconds from starting to connect until the lab worked at this tab, or None (not yet)."""
        w = self.state.working_at
        return None if w is None else w - self.state.opened_at

    def shown_time(self) -> float | None:
        """The simulated time the status line shows at this tab ("t = 12.34 s"), or None."""
        for text in self.markdown():
            m = _SIM_TIME.search(text)
            if m:
                return float(m.group(1))
        return None

    @property
    def refused(self) -> bool:
        """The server said the lab is full."""
        return "The lab is full" in self.state.modals

    def _kind(self, m: dict) -> str:
        """What a message carries: plot data, a scene pose or node, text, other GUI, or its type."""
        kind = m.get("type", "")
        if kind == "GuiUpdateMessage":
            g = self.state.gui.get(m.get("uuid"))
            target = g.kind if g is not None else "?"
            if target == "GuiUplotMessage":
                return "plot data"
            if target in ("GuiMarkdownMessage", "GuiHtmlMessage"):
                return "text (markdown, html)"
            return "gui update"
        if kind in ("SetPositionMessage", "SetOrientationMessage"):
            return "scene pose"
        if kind == "SceneNodeUpdateMessage":
            return "scene node update"
        return kind

    def _first_plot(self, g: Gui) -> bool:
        for other in self.state.gui.values():
            if other.kind == "GuiUplotMessage":
                return other is g
        return False

    # --- what a user does -----------------------------------------------------------------------------
    def find(self, label: str, kind: str | None = None) -> Gui | None:
        """The first element with this label (and message type), or None."""
        with self._lock:
            for g in self.state.gui.values():
                if g.props.get("label") == label and (kind is None or g.kind == kind):
                    return g
        return None

    def markdown(self) -> list[str]:
        """The text of every markdown and html element (the lab's status line is html)."""
        with self._lock:
            return [g.props.get("_markdown", "") if g.kind == "GuiMarkdownMessage" else g.props.get("content", "")
                    for g in self.state.gui.values() if g.kind in ("GuiMarkdownMessage", "GuiHtmlMessage")]

    async def set_value(self, label: str, value, kind: str | None = None) -> None:
        g = self.find(label, kind)
        if g is None:
            raise KeyError(label)
        with self._lock:
            g.props["value"] = value  # a browser shows its own change at once; the server does not echo it
        await self._send(vm.GuiUpdateMessage(g.uuid, {"value": value}))

    async def click(self, label: str, option: str | None = None) -> None:
        """Press a button (or one option of a button group)."""
        g = self.find(label)
        if g is None:
            raise KeyError(label)
        await self._send(vm.GuiUpdateMessage(g.uuid, {"value": option if option is not None else True}))

    async def upload(self, label: str, filename: str, content: bytes, chunk: int = 64 * 1024) -> None:
        g = self.find(label, "GuiUploadButtonMessage")
        if g is None:
            raise KeyError(label)
        tid = uuidlib.uuid4().hex
        parts = [content[i:i + chunk] for i in range(0, len(content), chunk)]
        await self._send(vm.FileTransferStartUpload(
            source_component_uuid=g.uuid, transfer_uuid=tid, filename=filename,
            mime_type="application/json", part_count=len(parts), size_bytes=len(content)))
        for i, p in enumerate(parts):
            await self._send(vm.FileTransferPart(source_component_uuid=g.uuid, transfer_uuid=tid,
                                                 part_index=i, content=p))


class SlowTab(VirtualTab):
    """A tab behind a slow link: it takes at most ``rate`` bytes/s off the socket, or none while
    :attr:`reading` is cleared. Its socket's receive buffer is small (``rcvbuf`` bytes) and the
    websocket library keeps one frame, so what it does not read stays on the server's side —
    where a real slow network leaves it.
    """

    def __init__(self, url: str, rate: float = 4096.0, rcvbuf: int = 16 * 1024):
        super().__init__(url)
        self.rate, self.rcvbuf = float(rate), int(rcvbuf)
        self.reading = asyncio.Event()  # set: reads (at ``rate``); clear: reads nothing
        self.reading.set()
        self._loop: asyncio.AbstractEventLoop | None = None

    async def run(self, until: asyncio.Event) -> None:
        self._loop = asyncio.get_running_loop()
        await super().run(until)

    def pause(self) -> None:
        """Stop reading (from any thread): the link stalls."""
        self._loop.call_soon_threadsafe(self.reading.clear)

    def resume(self, rate: float | None = None) -> None:
        """Read again (from any thread), at ``rate`` bytes/s if given (0: as fast as it comes)."""
        if rate is not None:
            self.rate = float(rate)
        self._loop.call_soon_threadsafe(self.reading.set)

    def _connect(self):
        import websockets

        host, _, port = self.url.split("://", 1)[1].split("/", 1)[0].rpartition(":")
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, self.rcvbuf)  # before connect: sets the window
        sock.connect((host, int(port)))
        sock.setblocking(False)
        return websockets.connect(self.url, sock=sock, subprotocols=[f"viser-v{viser.__version__}"],
                                  max_size=None, compression=None, max_queue=1)

    async def _receive(self, ws) -> None:
        while True:
            await self.reading.wait()
            raw = await ws.recv()
            self._on_window(raw)
            if self.rate > 0:
                await asyncio.sleep(len(raw) / self.rate)


class TabPool:
    """Stand-in tabs on a background asyncio thread, driven from ordinary (test) code."""

    def __init__(self):
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self.loop.run_forever, name="armlab-tabs", daemon=True)
        self._thread.start()
        self._tabs: dict[VirtualTab, tuple[asyncio.Event, object]] = {}

    def call(self, coro, timeout: float = 30.0):
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout)

    def open(self, url: str, tab: VirtualTab | None = None, count_kinds: bool = False) -> VirtualTab:
        """Start a tab on ``url`` (a :class:`VirtualTab`, or the one given, e.g. a SlowTab)."""
        tab = tab if tab is not None else VirtualTab(url, count_kinds=count_kinds)

        async def make():
            return asyncio.Event()

        until = self.call(make())
        future = asyncio.run_coroutine_threadsafe(tab.run(until), self.loop)
        self._tabs[tab] = (until, future)
        return tab

    def close(self, tab: VirtualTab, timeout: float = 10.0) -> None:
        until, future = self._tabs.pop(tab)
        self.loop.call_soon_threadsafe(until.set)
        try:
            future.result(timeout)
        except Exception:  # a tab the server already dropped
            pass

    def close_all(self) -> None:
        for tab in list(self._tabs):
            self.close(tab)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(5.0)
