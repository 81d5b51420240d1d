"""``armlab serve``: the browser lab, until Ctrl-C."""

from __future__ import annotations

import argparse
import ipaddress
import signal
import sys
import threading

LOOPBACK_NAMES = ("localhost",)


def is_loopback(host: str) -> bool:
    if host in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def register_cli(subparsers) -> None:
    p = subparsers.add_parser("serve", help="open the interactive lab in a browser")
    p.add_argument("--host", default="127.0.0.1",
                   help="interface to listen on (default 127.0.0.1: this machine only)")
    p.add_argument("--port", type=int, default=8080, help="port (default 8080; 0 = any free port)")
    p.add_argument("--preset", help="start from a named parameter set (see `armlab presets`)")
    p.add_argument("--controller", help="start with this controller (default: the preset's, else epc-gsc)")
    p.add_argument("--model", help="MJCF path (default: models/elbow.xml)")
    p.add_argument("--mode", choices=("shared", "sandbox"), default="shared",
                   help="shared: one arm every browser sees and controls (default); "
                        "sandbox: every browser tab its own arm, controls and plots")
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
        print(f"armlab: warning: listening on {args.host}: anyone who can reach this machine can "
              f"{'open a session on' if args.mode == 'sandbox' else 'control'} the lab", file=sys.stderr)
    app = LabApp(host=args.host, port=args.port, values=values, controller=controller, model_path=args.model,
                 mode=args.mode, max_sessions=args.max_sessions, autoplay=not args.paused)
    app.start()
    bound = app.server.get_host()
    where = f" (bound to {bound}:{app.port})" if bound not in ("127.0.0.1", "localhost") else ""
    how = (f"sandbox: every tab its own arm, at most {app.max_sessions}" if args.mode == "sandbox"
           else "shared: one arm for every browser")
    print(f"armlab lab: {app.url}{where}  ({how}; Ctrl-C to stop)", flush=True)
    done = threading.Event()
    previous = signal.signal(signal.SIGTERM, lambda *_: done.set())
    try:
        while not done.wait(0.5):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGTERM, previous)
        print("armlab lab: stopping", flush=True)
        app.stop()
    return 0

