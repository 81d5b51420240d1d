"""Who may steer the one arm of shared and present mode, and telling the room who changed what.

``shared``: every page steers; when one changes a value, the others get a short notice.
``present``: only the presenter's page steers; the others watch, their controls greyed out, until
the presenter hands over (then it is as shared mode) and takes back.

The presenter's page is the one opened with the server's random token (``?presenter=<token>``).
viser 1.1.1 does not tell the server a page's address (its websocket drops the query), so every
page proves what it holds: the server gives each page a nonce in its own role line; the page
script (:data:`SCRIPT`) reads its address and writes what it found to the browser's
localStorage under that nonce; the server reads it back through viser's localStorage API and
compares it with the token. The token is never sent to any page; the script takes it out of the
address bar (a projected screen would show it) and keeps it for reloads in that tab only.

What a viewer may do is decided in one place: a gate in front of viser's message dispatch drops
every message from a page that may not steer except the ones that change nothing (its camera,
answers to the server's own requests). A viewer's slider, button, upload or drag on the arm
never reaches a shared control or the simulation, however the page was altered; the page
script greys the controls out so the viewer sees why.
"""

from __future__ import annotations

import html
import secrets
import threading
import time
from dataclasses import dataclass, field

import viser
from viser import _messages

from .notify import tell
from .page_hook import run_once_html

ROOM_MODES = ("shared", "present")  # the modes with one arm for every page
CLAIM_KEY = "armlab.claim."  # + the page's nonce; viser's localStorage API prefixes its own
CLAIM_WAIT_S = 30.0  # how long the server asks a page for its claim before taking it as a viewer
CLAIM_POLL_S = 0.3
MAX_CLAIM_CHARS = 200
SETTLE_S = 0.6  # a value is announced once it has not changed for this long (a drag is one notice)
# What a viewer's page may send: nothing here changes the lab.
HARMLESS = (_messages.ViewerCameraMessage, _messages.LocalStorageGetItemResponseMessage,
            _messages.GetRenderResponseMessage)

WATCHING = "Watching the presenter"
LINES = {  # (role, handed over) → the page's "who steers" line
    ("viewer", False): f"<b>{WATCHING}</b> · the controls are theirs",
    ("viewer", True): "<b>The presenter handed over</b> · everyone may steer",
    ("presenter", False): "<b>You are presenting</b> · only this page steers",
    ("presenter", True): "<b>You handed over</b> · everyone may steer",
}
HAND_OVER, TAKE_BACK = "Let everyone steer", "Take back control"

SCRIPT = r"""
(function () {
  if (window.__armlabRoles) return;
  const R = window.__armlabRoles = {claimed: {}, readonly: false, free: new Set()};
  const KEY = 'armlab.presenter';
  const q = new URLSearchParams(location.search);
  if (q.has('presenter')) {  // keep it for this tab's reloads; off the (projected) address bar
    try { sessionStorage.setItem(KEY, q.get('presenter')); } catch (e) {}
    q.delete('presenter');
    const rest = q.toString();
    history.replaceState(null, '', location.pathname + (rest ? '?' + rest : '') + location.hash);
  }
  const held = () => { try { return sessionStorage.getItem(KEY) || ''; } catch (e) { return ''; } };
  const CONTROLS = 'input,textarea,select,button,[role=slider],[role=combobox],[role=checkbox],[role=switch]';
  // viser gives each GUI element its handle's uuid as id (or as its label's "for"); tabs,
  // folders, notifications and viser's own menus carry none and stay usable
  const UUID = /^[0-9a-f]{8}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{12}$/;
  const STOP = '.mantine-Paper-root,.mantine-Stack-root,.mantine-ScrollArea-content,[role=tab]';
  function lockable(el) {
    const c = el && el.closest && el.closest(CONTROLS);
    if (!c || c.closest('[role=tab]')) return false;
    for (let a = c, i = 0; a && i < 12 && !(a !== c && a.matches(STOP)); a = a.parentElement, i++) {
      if (a.id && UUID.test(a.id)) return !R.free.has(a.id);
      if (a.classList.contains('mantine-Flex-root') &&
          Array.from(a.querySelectorAll('label[for]')).some((l) => UUID.test(l.getAttribute('for')))) return true;
    }
    return false;
  }
  const style = document.createElement('style');
  style.textContent = '[data-armlab-locked]{opacity:.55;cursor:not-allowed!important}';
  document.head.appendChild(style);
  function apply() {
    document.querySelectorAll('[data-armlab-page]').forEach((line) => {
      const nonce = line.getAttribute('data-armlab-page');
      if (R.claimed[nonce]) return;
      R.claimed[nonce] = true;
      try { localStorage.setItem('viser-user:%(key)s' + nonce, held() || '-'); } catch (e) {}
    });
    const line = document.querySelector('[data-armlab-role]');
    R.readonly = !!line && line.getAttribute('data-armlab-role') === 'watch';
    R.free = new Set(((line && line.getAttribute('data-armlab-free')) || '').split(' ').filter(Boolean));
    if (R.readonly) {
      document.querySelectorAll(CONTROLS).forEach((el) => {
        if (el.hasAttribute('data-armlab-locked') || !lockable(el)) return;
        const native = 'disabled' in el && !el.disabled;
        el.setAttribute('data-armlab-locked', native ? 'native' : 'aria');
        el.setAttribute('aria-disabled', 'true');
        if (native) el.disabled = true;
      });
    } else {
      document.querySelectorAll('[data-armlab-locked]').forEach((el) => {
        if (el.getAttribute('data-armlab-locked') === 'native') el.disabled = false;
        el.removeAttribute('aria-disabled');
        el.removeAttribute('data-armlab-locked');
      });
    }
  }
  // a viewer's press, key or typing on a control goes nowhere (the server drops it anyway)
  const block = (e) => {
    if (R.readonly && lockable(e.target)) { e.preventDefault(); e.stopImmediatePropagation(); }
  };
  ['pointerdown', 'mousedown', 'touchstart', 'click', 'keydown', 'input', 'change', 'wheel'].forEach(
    (kind) => window.addEventListener(kind, block, {capture: true, passive: false}));
  new MutationObserver(() => { if (!R.pending) { R.pending = true; requestAnimationFrame(() => { R.pending = false; apply(); }); } })
    .observe(document.body, {childList: true, subtree: true, attributes: true, attributeFilter: ['data-armlab-role']});
  apply();
})();
"""


def script() -> str:
    return SCRIPT % {"key": CLAIM_KEY}


@dataclass
class _Page:
    client: viser.ClientHandle
    nonce: str
    role: str = "viewer"  # or "presenter", once its claim matched the token
    line: object = None  # the page's own "who steers" html
    button: object = None  # the presenter's hand-over button
    gone: threading.Event = field(default_factory=threading.Event)


class Room:
    """The pages that share one arm: who may steer (:meth:`may_steer`), and the change notices."""

    def __init__(self, server: viser.ViserServer, mode: str = "shared", token: str | None = None):
        if mode not in ROOM_MODES:
            raise ValueError(f"unknown room mode '{mode}'; choose from {', '.join(ROOM_MODES)}")
        if mode == "present" and not token:
            raise ValueError("present mode needs the presenter's token")
        self.server, self.mode, self.token = server, mode, token
        self.handed_over = False
        self.order = 0.0  # where a page's role line goes in the panel (set by the app)
        self._lock = threading.Lock()
        self._pages: dict[int, _Page] = {}
        self._pending: dict[str, tuple[int | None, str, float]] = {}  # what → (by whom, text, when)
        self._closed = threading.Event()
        self._open_to_viewers: set[str] = set()  # GUI elements a viewer may press (downloads)
        if mode == "present":
            install_gate(server, self.may_steer, self._open_to_viewers)

    # --- who steers --------------------------------------------------------------------------------
    def may_steer(self, client_id: int) -> bool:
        """Whether a message from this page may change the lab (called on viser's event loop)."""
        if self.mode == "shared" or self.handed_over:
            return True
        page = self._pages.get(client_id)
        return page is not None and page.role == "presenter"

    def open_to_viewers(self, *handles) -> None:
        """Let viewers press these buttons too: ones that only send the asking page something (a
        download) and change nothing in the lab."""
        self._open_to_viewers.update(h._impl.uuid for h in handles)

    def role(self, client_id: int) -> str | None:
        page = self._pages.get(client_id)
        return page.role if page is not None else None

    @property
    def notices_on(self) -> bool:
        return self.mode == "shared" or self.handed_over

    def connect(self, client: viser.ClientHandle) -> None:
        """A page arrived: present mode gives it its role line (a viewer's) and asks its claim."""
        if self.mode != "present" or self._closed.is_set():
            return
        page = _Page(client, secrets.token_urlsafe(12))
        with self._lock:
            self._pages[client.client_id] = page
        page.line = client.gui.add_html(self._line_html(page), order=self.order)
        threading.Thread(target=self._claim, args=(page,), name="armlab-claim", daemon=True).start()

    def disconnect(self, client: viser.ClientHandle) -> None:
        with self._lock:
            page = self._pages.pop(client.client_id, None)
        if page is not None:
            page.gone.set()

    def close(self) -> None:
        self._closed.set()
        with self._lock:
            pages = list(self._pages.values())
        for page in pages:
            page.gone.set()

    def _line_html(self, page: _Page) -> str:
        role = "watch" if not self.may_steer(page.client.client_id) else "steer"
        text = LINES[(page.role, self.handed_over)]
        free = html.escape(" ".join(sorted(self._open_to_viewers)))
        return (f'<div class="armlab-role" data-armlab-role="{role}" data-armlab-page="{html.escape(page.nonce)}" '
                f'data-armlab-free="{free}" '
                f'style="margin:0 0.75em;padding:0.2em 0.5em;border-left:3px solid #d9480f">{text}</div>' + run_once_html(script()))

    def _claim(self, page: _Page) -> None:
        """Ask the page what its address carried until it answers (a claim thread per page)."""
        key = CLAIM_KEY + page.nonce
        end = time.monotonic() + CLAIM_WAIT_S
        while time.monotonic() < end and not (page.gone.is_set() or self._closed.is_set()):
            try:
                value = page.client.local_storage.get_item(key, timeout=CLAIM_POLL_S * 4)
            except TimeoutError:
                continue
            except RuntimeError:  # the tab closed (or blocks storage): it stays a viewer
                return
            if value is None:  # its script has not run yet
                page.gone.wait(CLAIM_POLL_S)
                continue
            page.client.local_storage.remove_item(key)
            self._judge(page, value)
            return

    def _judge(self, page: _Page, claim: str) -> None:
        claim = claim[:MAX_CLAIM_CHARS]
        if claim == "-":
            return  # no token: a viewer, as it already is
        if not secrets.compare_digest(claim.encode(), self.token.encode()):
            tell(page.client, "Not the presenter's link",
                 "this page watches the presenter; the controls are theirs", "yellow")
            return
        with self._lock:
            if page.gone.is_set():
                return
            page.role = "presenter"
        self._redraw(page)  # the page unlocks its controls before its own button arrives
        page.button = page.client.gui.add_button(
            TAKE_BACK if self.handed_over else HAND_OVER, icon=viser.Icon.USERS, order=self.order + 0.01,
            hint="let every page steer the arm (and change values), or take control back")
        page.button.on_click(lambda e: self.hand_over(not self.handed_over))

    def hand_over(self, on: bool) -> None:
        """The presenter lets every page steer (``on``), or takes control back."""
        with self._lock:
            self.handed_over = bool(on)
            pages = list(self._pages.values())
        for page in pages:
            self._redraw(page)
            if page.role != "presenter":
                tell(page.client, "You may steer now" if on else WATCHING,
                     "the presenter handed over the controls" if on else "the presenter took control back",
                     "green" if on else "blue")

    def _redraw(self, page: _Page) -> None:
        try:
            page.line.content = self._line_html(page)
            if page.button is not None:
                page.button.label = TAKE_BACK if self.handed_over else HAND_OVER
        except Exception:  # the tab just closed
            pass

    # --- telling the others -------------------------------------------------------------------------
    def changed(self, client, what: str, text: str) -> None:
        """A page changed ``what`` (``text`` says so); the others hear once it settles."""
        if not self.notices_on or client is None:
            return
        with self._lock:
            self._pending[what] = (client.client_id, text, time.monotonic())

    def tick(self) -> None:
        """Send the settled notices (the app's pump calls this a few times a second)."""
        if not self._pending:
            return
        now = time.monotonic()
        with self._lock:
            due = [(k, v) for k, v in self._pending.items() if now - v[2] >= SETTLE_S]
            for k, _ in due:
                del self._pending[k]
        if not due:
            return
        clients = list(self.server.get_clients().values())
        for _, (by, text, _) in due:
            for client in clients:
                if client.client_id != by:
                    tell(client, text, "Reset to defaults (Run tab) brings back the starting values.", "blue")


def install_gate(server: viser.ViserServer, may_steer, open_uuids=frozenset()) -> None:
    """Drop every message but :data:`HARMLESS` (and presses of the buttons in ``open_uuids``)
    from a page ``may_steer(client_id)`` refuses, before viser applies it to any control or
    scene handler.

    viser 1.1.1 has no public hook for this: the gate wraps its server's dispatch method (the
    test ``test_lab_presenter`` proves in Chromium that a viewer's change is dropped, so a viser
    that moves this method fails there, not silently).
    """
    ws = server._websock_server
    dispatch = ws._handle_incoming_message

    async def gated(client_id, message):
        if (isinstance(message, HARMLESS) or may_steer(client_id)
                or (isinstance(message, _messages.GuiUpdateMessage) and message.uuid in open_uuids
                    and set(message.updates) <= {"value"})):
            await dispatch(client_id, message)

    ws._handle_incoming_message = gated
