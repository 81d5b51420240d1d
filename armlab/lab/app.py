"""The lab server: a viser page showing the arm (centre), plots (left) and controls (right).

Three modes. ``shared``: one :class:`LabSession` on the server's GUI and scene — every browser
sees and controls the same arm. ``present``: the same one arm, steered only from the page opened
with the presenter's link (:mod:`armlab.lab.roles`) until the presenter hands over.
``sandbox``: a session per browser tab, built on that client's GUI and scene when it connects
(one at a time, on the builder thread) and freed when it disconnects; past ``max_sessions`` a
tab gets a "lab is full" message instead. Its arms run in the loop process (engine ``process``,
:mod:`.loop_host`), so this process only draws: each process has a core to itself. One pump
thread redraws every session from its loop's published status: the scene at 30 Hz, plots at
10 Hz, text at about 4 Hz (sandbox: 20, 10 and 2.5 Hz), each session's frame grouped into one
websocket window, skipping a tab that has not taken what it was sent (:mod:`.backlog`). It
never touches the simulation — only snapshots and the run record.
"""

from __future__ import annotations

import gc
import queue
import secrets
import sys
import threading
import time
import warnings
from collections import deque
from pathlib import Path

import rich
import viser

from ..plant import load_model
from . import ENGINES, viser_speedup
from .backlog import MAX_BACKLOG_BYTES, unsent_bytes
from .loop import LabLoop, LoopGroup
from .loop_host import LoopHost
from .memory import release_freed_memory
from .roles import ROOM_MODES, Room
from .session import LabSession
from .wake import Wakes

# Every frame and refresh is bytes on each tab's network (a classroom's Wi-Fi carries them all)
# and CPU under the one GIL: the rates are what looks smooth, not more (armlab.harness.load).
SCENE_HZ = 30.0  # the arm moves smoothly at 30 frames/s; a still arm sends none (MujocoScene)
PLOT_EVERY = 3  # scene frames per plot refresh (10 Hz)
TEXT_EVERY = 8  # scene frames per status/metrics text update (~4 Hz)
# Sandbox mode: one Python process draws every tab's page under the GIL, so each page is
# redrawn less often and its plots carry fewer points (measured with armlab.harness.load).
SANDBOX_SCENE_HZ = 20.0
SANDBOX_PLOT_EVERY = 2  # 10 Hz
SANDBOX_TEXT_EVERY = 8  # 2.5 Hz: metrics are recomputed from the run at each text update
SANDBOX_PLOT_POINTS = 500  # a whole run's points (the live window has plots.LIVE_POINTS)
SANDBOX_TICK_S = 0.005  # the loop group's turn: every session's commands and steps each 5 ms (10 ms: no less CPU)
# the loop process's turn: there the turns' own cost shows (its CPU is the arms' alone): 10 ms
# took 0.94x the CPU of 5 ms for 40 arms, and the pages draw at 20 Hz from 50 Hz news anyway
PROCESS_TICK_S = 0.010
STATIC_DIR = Path(__file__).resolve().parents[2] / "static"
MODES = ("shared", "sandbox", "present")
ONE_ARM = ROOM_MODES  # one session on the server's GUI and scene
# A tab that closes while the pump draws its page: the last messages go nowhere, as intended.
warnings.filterwarnings("ignore", message=r"Queued a \w+ on a closed connection")
# viser reports (its banner box, "Server stopped") on rich's global console, stdout by default;
# stdout carries a command's result (one JSON document with --json), so its chatter goes to
# stderr with the other logs. armlab prints its own one-line banner.
rich.get_console().stderr = True
MAX_SESSIONS = 40
BUILD_REST = 1.0  # after building a session, the builder rests this many times as long as the build took


def _shared_part(name: str) -> property:
    """``app.<name>``: that part of shared mode's one session (None in sandbox mode)."""
    return property(lambda self: getattr(self.shared, name) if self.shared else None,
                    doc=f"The shared session's ``{name}`` (None in sandbox mode).")


def _tell_failed(client: viser.ClientHandle, exc: Exception) -> None:
    """The tab whose arm could not be made reads why, rather than a page that never fills."""
    try:
        with client.gui.add_modal("Your arm could not be started"):
            client.gui.add_markdown(f"{type(exc).__name__}: {exc}\n\nReload the page to try again.")
    except Exception:  # the tab has gone meanwhile
        pass


def full_message(limit: int) -> str:
    return (f"**The lab is full ({limit} sessions).** Every student's arm runs on this one machine, "
            "and one more would slow everyone down. Ask the teacher, or try again when someone "
            "closes their tab.")


class LabApp:
    """One lab server. ``start()`` then ``url``; ``stop()`` ends every thread it started."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8080, values: dict | None = None,
                 controller: str = "constant", model_path: str | Path | None = None,
                 mode: str = "shared", max_sessions: int = MAX_SESSIONS, engine: str = "process",
                 autoplay: bool = True):
        if mode not in MODES:
            raise ValueError(f"unknown mode '{mode}'; choose from {', '.join(MODES)}")
        if engine not in ENGINES:
            raise ValueError(f"unknown engine '{engine}'; choose from {', '.join(ENGINES)}")
        if max_sessions < 1:
            raise ValueError("max_sessions must be at least 1")
        self.mode, self.max_sessions = mode, int(max_sessions)
        viser_speedup.apply()  # pages build in ~60 % of the time (measured per session)
        # alive on arrival: a tab's arm (sandbox) or the shared arm (first visitor) starts playing
        self.autoplay = bool(autoplay)
        self._started_shared = False
        self._defaults = (values, controller, model_path)
        self.refused = 0  # tabs turned away because the lab was full
        self._lock = threading.Lock()
        self._sessions: dict[int, LabSession] = {}  # client id (or -1: shared) → session
        self._building: set[int] = set()  # client ids whose session is being built
        self._gone: set[int] = set()  # clients that left while their session was being built
        # Sandbox: sessions are built one at a time on a thread of their own, not in viser's
        # callback pool, where 30 arrivals built at once and starved the running arms (see
        # _build_worker); a None in the queue stops it.
        self._to_build: queue.Queue = queue.Queue()
        self._builder = threading.Thread(target=self._build_worker, name="armlab-build", daemon=True)
        self._trim_due = threading.Event()  # a session closed: hand its memory back when idle
        self.shared: LabSession | None = None
        self.engine = engine
        self.group: LoopGroup | LoopHost | None = None
        if mode == "sandbox" and engine != "threads":
            self.group = LoopHost(PROCESS_TICK_S) if engine == "process" else LoopGroup(SANDBOX_TICK_S)
        loop = LabLoop(values, controller, model_path) if mode in ONE_ARM else None
        # present mode: the presenter's link carries this; no page is ever sent it
        self.token = secrets.token_urlsafe(16) if mode == "present" else None
        self.room: Room | None = None
        self.server = viser.ViserServer(host=host, port=port, label="armlab", verbose=False)
        try:
            self.server.gui.configure_theme(control_width="large", show_share_button=False,
                                            brand_color=(217, 72, 15))
            self.server.gui.main_panel.dock_right()
            self.server.gui.main_panel.set_width(400)  # the tab strip fits on one line
            self.model, self.index = load_model(model_path)  # the scenes' own copy: kinematics only
            if mode in ONE_ARM:
                self.room = Room(self.server, mode, self.token)
                self.shared = LabSession(self.server, loop, self.model, self.index, STATIC_DIR,
                                         room=self.room, defaults=(values, controller))
                self.room.order = self.shared.controls.status_md.order - 0.5  # just above the status line
                self._sessions[-1] = self.shared
                self.server.on_client_connect(self._on_shared_connect)
                self.server.on_client_disconnect(self.room.disconnect)
            else:
                self.server.on_client_connect(self._on_connect)
                self.server.on_client_disconnect(self._on_disconnect)
        except BaseException:  # don't leave a listening server behind a failed start
            self.server.stop()
            if self.group is not None:
                self.group.stop()
            raise
        self._stop = threading.Event()
        self._pump = threading.Thread(target=self._run, name="armlab-pump", daemon=True)
        # the pump's last passes over every session: (wall s, its CPU s) — a pass whose wall time
        # is much more than its CPU waited (for the interpreter lock, or for a core)
        self.pump_passes: deque[tuple[float, float]] = deque(maxlen=200)

    # --- shared mode's one session (what tests and the bench read) ----------------------------------
    loop = _shared_part("loop")
    controls = _shared_part("controls")
    plots = _shared_part("plots")
    scene = _shared_part("scene")
    metrics_md = _shared_part("metrics_md")
    sweep = _shared_part("sweep")

    @property
    def frames(self) -> int:
        return sum(s.frames for s in self.sessions().values())

    @property
    def plot_updates(self) -> int:
        return sum(s.plot_updates for s in self.sessions().values())

    def sessions(self) -> dict[int, LabSession]:
        """A copy of the live sessions: client id → session (shared mode: one, under id -1)."""
        with self._lock:
            return dict(self._sessions)

    @property
    def port(self) -> int:
        return self.server.get_port()

    @property
    def url(self) -> str:
        host = self.server.get_host()
        shown = "127.0.0.1" if host in ("0.0.0.0", "", "localhost") else host
        return f"http://{shown}:{self.port}"

    @property
    def presenter_url(self) -> str | None:
        """Present mode: the page that steers (keep it to yourself); None in other modes."""
        return f"{self.url}/?presenter={self.token}" if self.token else None

    def start(self) -> "LabApp":
        if self.shared is not None:
            self.shared.loop.start()
        else:
            self._builder.start()
        self._pump.start()
        return self

    def stop(self) -> None:
        """Stop the pump, every simulation and the server; safe to call twice."""
        self._stop.set()
        if self.room is not None:
            self.room.close()
        if self._pump.is_alive():
            self._pump.join(5.0)
        if self._builder.is_alive():
            self._to_build.put(None)
            self._builder.join(5.0)
        with self._lock:
            sessions = list(self._sessions.values())
            self._sessions.clear()
        for s in sessions:
            s.close()
        if self.group is not None:
            self.group.stop()
        self.server.stop()

    def _on_shared_connect(self, client: viser.ClientHandle) -> None:
        """Shared mode: the first visitor finds the arm running; later ones find it as it is."""
        with self._lock:
            first, self._started_shared = not self._started_shared, True
        if first and self.autoplay and self.shared is not None:
            self.shared.loop.play()
        if self.room is not None:
            self.room.connect(client)

    # --- sandbox mode: a session per tab --------------------------------------------------------------
    def _on_connect(self, client: viser.ClientHandle) -> None:
        """A tab arrived: reserve it a place and queue its build, or tell it the lab is full.

        Runs in viser's callback pool and returns at once, so a class arriving together neither
        fills that pool (every tab's button clicks run there too) nor builds thirty pages at once.
        """
        cid = client.client_id
        with self._lock:
            full = len(self._sessions) + len(self._building) >= self.max_sessions
            if full:
                self.refused += 1
            else:
                self._building.add(cid)
        if full:
            with client.gui.add_modal("The lab is full"):
                client.gui.add_markdown(full_message(self.max_sessions))
            return
        self._to_build.put(client)

    def _build_worker(self) -> None:
        """Build queued sessions one at a time, resting between builds; free closed ones' memory.

        Measured with ``python -m armlab.harness.storm --tabs 30 --within 5``: built in the
        callback pool, thirty builds at once held the interpreter lock so much that the arms
        already running fell up to 1.7 s behind (simulated time dropped, new arms paused, load
        average 3–9); one at a time with a rest as long as the build, none dropped, and every tab
        still worked within 5 s (median under 2 s) even at load average 15–20.
        """
        while not self._stop.is_set():
            try:
                client = self._to_build.get(timeout=0.5)
            except queue.Empty:
                if self._trim_due.is_set():  # no arrivals: now the memory of closed sessions
                    self._trim_due.clear()
                    release_freed_memory()
                continue
            if client is None:
                return
            t0 = time.perf_counter()
            self._build(client)
            # A built page is long-lived: out of the collector's sight, a full collection no longer
            # walks 40 pages' objects while every tab waits (measured: gen-2 pauses of 55–250 ms
            # in the pump at 40 sandboxes). A closed page's cycles are collected by the trim.
            gc.freeze()
            self._stop.wait(BUILD_REST * (time.perf_counter() - t0))

    def _build(self, client: viser.ClientHandle) -> None:
        cid = client.client_id
        session = None
        with self._lock:
            left = cid in self._gone
        if not left:  # a tab that closed while it waited is not built
            try:
                values, controller, model_path = self._defaults
                if isinstance(self.group, LoopHost):
                    loop = self.group.new_loop(values, controller, model_path)
                else:
                    loop = LabLoop(values, controller, model_path, tick_s=SANDBOX_TICK_S)
                session = LabSession(client, loop, self.model, self.index, STATIC_DIR,
                                     camera=self.server.initial_camera, plot_points=SANDBOX_PLOT_POINTS)
                loop.start(self.group)
                if self.autoplay:
                    loop.play()
            except Exception as exc:  # one tab's failed build must not take the server down
                print(f"armlab lab: session for client {cid} failed: {type(exc).__name__}: {exc}", file=sys.stderr)
                _tell_failed(client, exc)
        with self._lock:
            self._building.discard(cid)
            left = cid in self._gone or self._stop.is_set()
            self._gone.discard(cid)
            if session is not None and not left:
                self._sessions[cid] = session
        if session is not None and left:  # the tab closed while we built its page
            session.close()

    def _on_disconnect(self, client: viser.ClientHandle) -> None:
        cid = client.client_id
        with self._lock:
            session = self._sessions.pop(cid, None)
            if session is None and cid in self._building:
                self._gone.add(cid)
        if session is not None:
            session.close()
            del session
            self._trim_due.set()  # the builder collects once the arrivals are done, not per tab

    # --- the pump thread ---------------------------------------------------------------------------
    def _run(self) -> None:
        shared = self.mode in ONE_ARM
        period = 1.0 / (SCENE_HZ if shared else SANDBOX_SCENE_HZ)
        plot_every = PLOT_EVERY if shared else SANDBOX_PLOT_EVERY
        text_every = TEXT_EVERY if shared else SANDBOX_TEXT_EVERY
        next_t = time.perf_counter()
        n = 0
        wakes = Wakes()  # every tab's window of a pass released by one wake-up of viser's loop
        while not self._stop.is_set():
            pass_wall, pass_cpu = time.perf_counter(), time.thread_time()
            for cid, session in self.sessions().items():
                if self._stop.is_set():  # a pass over many tabs on a busy machine: stop() waits for no more
                    break
                if session.closed:
                    continue
                if cid >= 0 and unsent_bytes(self.server, cid) > MAX_BACKLOG_BYTES:
                    session.skipped += 1  # its tab is behind on the wire: this round is dropped
                    session.owed = True
                    continue
                owed, session.owed = session.owed, False  # caught up: its whole page, now
                try:
                    # one window per session and pass: each message outside it wakes viser's
                    # event loop on its own (measured: most of the pump's cost at 16 tabs)
                    with wakes.window(session.target):
                        session.draw_scene()
                        if n % plot_every == 0 or owed:
                            session.draw_plots()
                        if n % text_every == 0 or owed:
                            session.draw_text()
                except Exception as exc:  # a drawing problem (or a tab just gone) must not stop the lab
                    if not session.closed:
                        print(f"armlab lab: redraw failed: {type(exc).__name__}: {exc}", file=sys.stderr)
            wakes.wake()
            self.pump_passes.append((time.perf_counter() - pass_wall, time.thread_time() - pass_cpu))
            n += 1
            next_t += period
            delay = next_t - time.perf_counter()
            if delay < -period:  # fell behind (busy machine): skip, don't burst
                next_t = time.perf_counter()
            self._stop.wait(max(delay, 0.0))
