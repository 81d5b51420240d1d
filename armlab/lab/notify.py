"""Telling one browser tab something: a notification, a file download, who sees a target."""

from __future__ import annotations

import sys

import viser


def tell(client, title: str, body: str, color: str) -> None:
    """A notification for one tab (none when ``client`` is None); red ones stay until closed."""
    if client is not None:
        client.add_notification(title, body, color=color, auto_close_seconds=None if color == "red" else 6.0)


def send_download(client, filename: str, content: bytes) -> None:
    if client is None:
        return
    try:
        client.send_file_download(filename, content, save_immediately=True)
    except Exception as exc:  # the tab closed mid-download: nobody to send it to
        print(f"armlab lab: download {filename} not sent: {type(exc).__name__}: {exc}", file=sys.stderr)


def audience(target) -> list:
    """The browser tabs that see ``target``: every client of a server, or the one client."""
    if isinstance(target, viser.ViserServer):
        return list(target.get_clients().values())
    return [target]
