"""Page-side behaviour viser 1.1.1 does not offer, installed as one small script.

What viser's client does on its own (read in its source, checked in Chromium): every number
box (``add_number`` and the box beside each slider) sends a value on *every keystroke* (Mantine
``onChange``; "5", "50", "500" are three updates) and clamps to its range on blur, so a typed
500 for a 0–130 slider arrives as 500 and then 130 — applied. Sliders have no accessible name
(the label points at the slider's root, not at the ``role=slider`` thumb) and no PageUp/PageDown.
When the server goes away the page keeps showing the last state (only a small spinner in the
panel header changes).

viser renders ``add_html`` content with ``innerHTML``: a ``<script>`` does not run there, but an
element's ``onerror`` does, so an image that cannot load runs this script once per page. It:

- holds a number box's keystrokes until Enter or blur, then sends the typed value once (as a
  plain decimal, which the box's parser reads); blur does not clamp. An empty or non-numeric
  entry is refused on the page (box back to its value, a notice with the range); an out-of-range
  number goes to the server, which refuses it, says the range and sets the box back;
- names each slider thumb (and its box) and each text box after its label, for screen readers
  and tests;
- Space toggles Play/Pause when focus is not in a text box, on a button or in a list;
  PageUp/PageDown move a focused slider by a tenth of its range;
- below :data:`NARROW_PX` (and above viser's phone layout) collapses the plots area once, so the
  3D arm keeps room; the plots open again from its rail;
- watches a heartbeat the server writes every second (:data:`BEAT_ATTR`); when none arrives for
  :data:`STALE_S`, it shows "Disconnected from the lab server" across the page and in the status
  line. A reconnect replaces the page's content and the banner goes.
"""

from __future__ import annotations

import html

BEAT_ATTR = "data-armlab-beat"
STATUS_CLASS = "armlab-status"
STALE_S = 3.0  # wall seconds without a heartbeat before the page says it is disconnected
BANNER_TEXT = "Disconnected from the lab server"

_SCRIPT = r"""
(function () {
  if (window.__armlab) return;
  const A = window.__armlab = {pass: false, lastBeat: null, lastSeen: Date.now(), offline: false};
  const STALE_MS = %(stale_ms)d;
  const isNum = (el) => el && el.tagName === 'INPUT' && el.classList.contains('mantine-NumberInput-input');
  const isText = (el) => el && (el.tagName === 'INPUT' || el.tagName === 'TEXTAREA' || el.isContentEditable);
  const setNative = (el, text) => {
    Object.getOwnPropertyDescriptor(HTMLInputElement.prototype, 'value').set.call(el, text);
  };
  function sliderOf(el) {  // the slider thumb beside a slider's number box, if it is one
    const row = el.closest('.mantine-Flex-root');
    return row ? row.querySelector('[role=slider]') : null;
  }
  function rangeText(el) {
    const s = sliderOf(el);
    const lo = s ? s.getAttribute('aria-valuemin') : el.getAttribute('aria-valuemin');
    const hi = s ? s.getAttribute('aria-valuemax') : el.getAttribute('aria-valuemax');
    return (lo !== null && hi !== null) ? ('allowed ' + lo + ' to ' + hi) : 'a number is needed';
  }
  function notice(text) {
    let n = document.getElementById('armlab-notice');
    if (!n) {
      n = document.createElement('div');
      n.id = 'armlab-notice';
      n.setAttribute('role', 'alert');
      n.style.cssText = 'position:fixed;bottom:12px;left:50%%;transform:translateX(-50%%);z-index:10000;' +
        'background:#fff3bf;color:#5c3c00;border:1px solid #f0c000;border-radius:6px;padding:6px 12px;' +
        'font:14px sans-serif;box-shadow:0 2px 8px rgba(0,0,0,.2)';
      document.body.appendChild(n);
    }
    n.textContent = text;
    n.style.display = 'block';
    clearTimeout(A.noticeTimer);
    A.noticeTimer = setTimeout(() => { n.style.display = 'none'; }, 6000);
  }
  function plain(x) {  // 1.2e-7 -> "0.00000012": the box's parser reads digits, not exponents
    return x.toLocaleString('en-US', {useGrouping: false, maximumFractionDigits: 20});
  }
  function send(el, text) {
    setNative(el, text);
    A.pass = true;
    try { el.dispatchEvent(new Event('input', {bubbles: true})); } finally { A.pass = false; }
  }
  function commit(el) {
    const before = el.dataset.armlabBefore;
    const text = el.value.trim();
    if (before === undefined || text === before) return;
    const x = Number(text);
    if (text === '' || !Number.isFinite(x)) {
      setNative(el, before);
      notice('"' + text.slice(0, 20) + '" is not a number; not applied (' + rangeText(el) + ')');
      return;
    }
    el.dataset.armlabBefore = text;
    send(el, plain(x));
  }
  window.addEventListener('focusin', (e) => {
    if (isNum(e.target)) e.target.dataset.armlabBefore = e.target.value;
  }, true);
  // keystrokes stay in the box until Enter or blur
  window.addEventListener('input', (e) => {
    if (!A.pass && isNum(e.target)) e.stopImmediatePropagation();
  }, true);
  // Leaving the box commits while it still has focus (the box's parser ignores a blurred
  // input): on Tab, or a press anywhere else. Its own blur handler (which clamps) never runs.
  window.addEventListener('pointerdown', (e) => {
    const el = document.activeElement;
    if (isNum(el) && e.target !== el) commit(el);
  }, true);
  window.addEventListener('focusout', (e) => {
    if (isNum(e.target)) { commit(e.target); e.stopImmediatePropagation(); }
  }, true);
  function playButton() {
    return Array.from(document.querySelectorAll('button')).find(
      (b) => ['Play', 'Pause'].includes(b.textContent.trim()));
  }
  window.addEventListener('keydown', (e) => {
    const t = e.target;
    if (isNum(t)) {
      if (e.key === 'Enter') { commit(t); e.preventDefault(); }
      else if (e.key === 'Tab') commit(t);
      else if (e.key === 'Escape') setNative(t, t.dataset.armlabBefore || t.value);
      return;
    }
    if ((e.key === 'PageUp' || e.key === 'PageDown') && t && t.getAttribute('role') === 'slider') {
      const lo = Number(t.getAttribute('aria-valuemin')), hi = Number(t.getAttribute('aria-valuemax'));
      const now = Number(t.getAttribute('aria-valuenow'));
      const row = t.closest('.mantine-Flex-root');
      const box = row && row.querySelector('input.mantine-NumberInput-input');
      if (!box || !Number.isFinite(lo + hi + now)) return;
      const next = Math.min(hi, Math.max(lo, now + (e.key === 'PageUp' ? 1 : -1) * (hi - lo) / 10));
      send(box, plain(Number(next.toPrecision(12))));
      e.preventDefault();
      return;
    }
    if (e.key === ' ' && !e.repeat && !isText(t) && !(t && t.closest &&
        t.closest('button,[role=button],[role=combobox],[role=option],[role=checkbox],[role=tab],a,select'))) {
      const b = playButton();
      if (b) { b.click(); e.preventDefault(); }
    }
  }, true);
  function nameSliders() {
    document.querySelectorAll('[role=slider]:not([data-armlab-named])').forEach((thumb) => {
      const root = thumb.closest('[id]');
      const label = root && document.querySelector('label[for="' + CSS.escape(root.id) + '"]');
      if (!label) return;
      const name = label.textContent.trim();
      thumb.setAttribute('aria-label', name);  // Mantine leaves it empty
      thumb.dataset.armlabNamed = '1';
      const row = thumb.closest('.mantine-Flex-root');
      const box = row && row.querySelector('input.mantine-NumberInput-input');
      if (box) box.setAttribute('aria-label', name + ' value');
    });
  }
  function nameInputs() {  // text boxes: viser's label points at an id the box does not carry
    document.querySelectorAll('label[for]:not([data-armlab-named])').forEach((label) => {
      const row = label.closest('.mantine-Flex-root');
      const box = row && row.querySelector('input.mantine-TextInput-input:not([aria-label]), textarea:not([aria-label])');
      label.dataset.armlabNamed = '1';
      if (box) box.setAttribute('aria-label', label.textContent.trim());
    });
  }
  function banner(show) {
    let b = document.getElementById('armlab-offline');
    if (show && !b) {
      b = document.createElement('div');
      b.id = 'armlab-offline';
      b.setAttribute('role', 'alert');
      b.style.cssText = 'position:fixed;top:0;left:0;right:0;z-index:10001;background:#c92a2a;color:#fff;' +
        'font:600 16px sans-serif;text-align:center;padding:10px';
      b.textContent = '%(banner)s — the arm and plots are frozen; reload the page when the server is back.';
      document.body.appendChild(b);
    }
    if (b) b.style.display = show ? 'block' : 'none';
    if (show) document.querySelectorAll('.%(status)s').forEach((s) => {
      s.innerHTML = '<b>%(banner)s</b> · the last state shown is not live';
    });
  }
  function fitNarrowScreen() {  // once: below 1100 px the left (plots) area starts collapsed
    if (A.fitted) return;
    const buttons = Array.from(document.querySelectorAll('[aria-label="Collapse panel area"]'));
    if (window.innerWidth >= %(narrow)d || window.innerWidth < 600) { A.fitted = true; return; }
    if (buttons.length < 2) return;  // not built yet
    A.fitted = true;
    buttons.sort((a, b) => a.getBoundingClientRect().left - b.getBoundingClientRect().left)[0].click();
    setTimeout(() => { if (document.activeElement) document.activeElement.blur(); }, 300);  // keys go to the page
  }
  setInterval(() => {
    fitNarrowScreen();
    nameSliders();
    nameInputs();
    const beat = document.querySelector('[%(beat)s]');
    const value = beat ? beat.getAttribute('%(beat)s') : null;
    if (value !== null && value !== A.lastBeat) { A.lastBeat = value; A.lastSeen = Date.now(); }
    const offline = Date.now() - A.lastSeen > STALE_MS;
    if (offline !== A.offline) { A.offline = offline; banner(offline); }
  }, 500);
})();
"""


NARROW_PX = 1100  # narrower windows open with the plots area collapsed, so the arm stays in view


def script() -> str:
    return _SCRIPT % {"stale_ms": int(STALE_S * 1000), "beat": BEAT_ATTR, "status": STATUS_CLASS,
                      "banner": BANNER_TEXT, "narrow": NARROW_PX}


def run_once_html(js: str) -> str:
    """HTML that runs ``js`` each time viser inserts it (an image that cannot load): the script
    must guard itself against running twice."""
    return (f'<img alt="" src="data:image/x-armlab," style="display:none" '
            f'onerror="{html.escape(js, quote=True)}">')


def hook_html() -> str:
    """The HTML that runs :func:`script` once when viser inserts it."""
    return run_once_html(script())


def beat_html(n: int) -> str:
    """The heartbeat element; the page reads its attribute change as "the server is alive"."""
    return f'<span hidden {BEAT_ATTR}="{int(n)}"></span>'
