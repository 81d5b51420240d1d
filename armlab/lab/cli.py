"""``armlab serve``: the browser lab, until Ctrl-C."""

from __future__ import annotations

import argparse
import ipaddress
import signal
import socket
import sys
import threading

from . import ENGINES

LOOPBACK_NAMES = ("localhost",)
DEFAULT_PORT = 8080


def is_loopback(host: str) -> bool:
    if host in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def port_in_use(host: str, port: int) -> bool:
    """Whether a server could not listen on ``host``:``port`` now (as viser would: address reuse
    on, so a port in TIME_WAIT counts as free)."""
    try:
        infos = socket.getaddrinfo(host or None, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except socket.gaierror:
        return False  # not ours to judge: the server's own bind reports a bad host
    for family, kind, proto, _, address in infos:
        with socket.socket(family, kind, proto) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.bind(address)
            except OSError:
                return True
    return False


def port_taken_message(port: int) -> str:
    return f"port {port} is in use; choose another or --port 0 for any free one"


def register_cli(subparsers) -> None:
    p = subparsers.add_parser("serve", help="open the interactive lab in a browser")
    p.add_argument("--host", default="127.0.0.1",
                   help="interface to listen on (default 127.0.0.1: this machine only)")
    p.add_argument("--port", type=int, default=None,
                   help=f"port (0 = any free one); if busy, fail. Default {DEFAULT_PORT}, or the next free one")
    p.add_argument("--preset", help="start from a named parameter set (see `armlab presets`)")
    p.add_argument("--controller", help="start with this controller (default: the preset's, else epc-gsc)")
    p.add_argument("--model", help="MJCF path (default: models/elbow.xml)")
    p.add_argument("--mode", choices=("shared", "sandbox", "present"), default="shared",
                   help="shared: one arm every browser sees and controls (default); "
                        "sandbox: every browser tab its own arm, controls and plots; "
                        "present: one arm everyone watches, steered from the presenter's link")
    p.add_argument("--engine", choices=ENGINES, default="process",
                   help="sandbox: where the arms run — a loop process of their own (default: the lab "
                        "then has two cores), one thread of the lab's process, or a thread each")
    p.add_argument("--max-sessions", type=int, default=40,
                   help="sandbox mode: tabs served at once; the next one is told the lab is full (default 40)")
    p.add_argument("--paused", action="store_true",
                   help="the arm waits for Play (default: it runs as soon as a page opens)")
    p.set_defaults(func=cmd_serve, sets=[])


def cmd_serve(args: argparse.Namespace) -> int:
    from ..cli import _fail, preset_controller, resolve_values
    from ..controllers import CONTROLLERS
    from .app import LabApp

    values = resolve_values(args)
    # epc-gsc by default: a newcomer who moves the target slider sees the arm follow it
    controller = args.controller or preset_controller(args.preset) or "epc-gsc"
    if controller not in CONTROLLERS:
        return _fail(f"unknown controller '{controller}'; choose from {', '.join(CONTROLLERS)}")
    if args.max_sessions < 1:
        return _fail("--max-sessions must be at least 1")
    if not is_loopback(args.host):
        can = {"sandbox": "open a session on", "present": "watch"}.get(args.mode, "control")
        print(f"armlab: warning: listening on {args.host}: anyone who can reach this machine can "
              f"{can} the lab", file=sys.stderr)
    asked = args.port  # given explicitly, a busy port is an error: it may already be on the board
    if asked is not None and not 0 <= asked <= 65535:
        return _fail(f"--port must be in [0, 65535], got {asked}")
    if asked and port_in_use(args.host, asked):
        return _fail(port_taken_message(asked))
    port = DEFAULT_PORT if asked is None else asked
    app = LabApp(host=args.host, port=port, values=values, controller=controller, model_path=args.model,
                 mode=args.mode, max_sessions=args.max_sessions, autoplay=not args.paused,
                 engine=args.engine)
    if port and app.port != port:  # viser moves to the next free port by itself
        if asked:  # taken between our check and viser's bind
            app.stop()
            return _fail(port_taken_message(asked))
        print(f"armlab: warning: port {port} is in use; serving on {app.port} instead", file=sys.stderr)
    app.start()
    bound = app.server.get_host()
    where = f" (bound to {bound}:{app.port})" if bound not in ("127.0.0.1", "localhost") else ""
    how = {"sandbox": f"sandbox: every tab its own arm, at most {app.max_sessions}",
           "present": "present: every browser watches one arm, the presenter steers"}.get(
        args.mode, "shared: one arm for every browser")
    print(f"armlab lab: {app.url}{where}  ({how}; Ctrl-C to stop)", flush=True)
    if app.presenter_url:  # its own line: the one link not to put on the board
        print(f"armlab lab: presenter {app.presenter_url}  (open it yourself; keep it off the board)",
              flush=True)
    serve_until_stopped(app)
    return 0


def serve_until_stopped(app) -> None:
    """Keep ``app`` up until Ctrl-C, SIGTERM or SIGHUP (a closed terminal), then stop it and every
    thread and worker process it started (a SIGKILL leaves the workers to armlab.lifeline)."""
    done = threading.Event()
    stoppers = (signal.SIGTERM, signal.SIGHUP)
    previous = {sig: signal.signal(sig, lambda *_: done.set()) for sig in stoppers}
    try:
        while not done.wait(0.5):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        print("armlab lab: stopping", file=sys.stderr, flush=True)
        app.stop()

