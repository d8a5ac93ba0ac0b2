"""`ivmp server start|stop|status|reset`: the local Prefect server (`flows.server`)."""

from __future__ import annotations

import argparse

NAME = "server"
HELP = "the local Prefect server: start | stop | status | reset (corrupt database)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("action", choices=["start", "stop", "status", "reset"])
    p.add_argument(
        "--no-ui", action="store_true", help="start: API only, no Prefect web UI (default: UI on)"
    )


def run(args: argparse.Namespace) -> int:
    """`ivmp server start|stop|status|reset`."""
    from flows.server import foreign_server_note, reset, start, status, stop, ui_note

    action = args.action
    if action == "start":
        info = start(ui=not getattr(args, "no_ui", False))
        print(
            f"Prefect server running at {info.api_url} (pid {info.pid}, database {info.database});"
            f" {ui_note(info.api_url)}"
        )
    elif action == "reset":
        print(reset())
    elif action == "stop":
        print(
            "Prefect server stopped" if stop() else "no Prefect server started by ivmp is running"
        )
    else:
        info_or_none = status()
        if info_or_none is None:
            note = foreign_server_note()
            print(f"no Prefect server of this home reachable{'; ' + note if note else ''}")
            return 1
        pid = f" (pid {info_or_none.pid})" if info_or_none.pid else ""
        print(
            f"Prefect server reachable at {info_or_none.api_url}{pid}; {ui_note(info_or_none.api_url)}"
        )
    return 0
