"""Stop a run within seconds when its Prefect server goes away (`ivmp server stop` mid-run).

Without a server Prefect's client retries every state change and event for minutes (an
EventsWorker error every 7 s, then `ConnectError` after ~6 min) and the run fails with its
report unwritten. The stages' outputs are already safe: a stage is stored whole or not at all
and run.json lists every finished stage. So a watcher thread probes the server once a second;
after a few consecutive *refused* connections (the server process is gone; a slow answer on a
loaded machine does not count) it records the run as interrupted, prints one line saying how to
finish it (`ivmp rerun RUN --from STAGE`) and ends the process: a stage cut off mid-way leaves
only its temporary folder, which the store cleans (`tasks.storage.store`), and the compute workers exit
with their parent (`tasks.parallel.compute_pool`).
"""

from __future__ import annotations

import os
import sys
import threading
import urllib.error
import urllib.request
from collections.abc import Callable

EXIT_SERVER_LOST = 2  # the CLI's code for an error the user can act on


def refused(api_url: str, timeout_s: float = 5.0) -> bool:
    """True when nothing listens at the API's address (connection refused or reset)."""
    try:
        with urllib.request.urlopen(f"{api_url.rstrip('/')}/health", timeout=timeout_s):
            return False
    except urllib.error.URLError as exc:
        return isinstance(exc.reason, ConnectionRefusedError | ConnectionResetError)
    except (ConnectionRefusedError, ConnectionResetError):
        return True
    except OSError:
        return False  # a timeout or another failure: not proof that the server is gone


class ServerWatch:
    """A daemon thread calling `on_lost()` (which returns the line to print) and exiting the
    process with `EXIT_SERVER_LOST` once `probe(api_url)` is True `misses` times in a row."""

    def __init__(
        self,
        api_url: str,
        on_lost: Callable[[], str],
        period_s: float = 1.0,
        misses: int = 3,
        probe: Callable[[str], bool] = refused,
        exit_process: Callable[[int], object] = os._exit,
    ) -> None:
        self.api_url, self.on_lost, self.period_s, self.misses = api_url, on_lost, period_s, misses
        self.probe, self.exit_process = probe, exit_process
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._watch, name="ivmp-server-watch", daemon=True)

    def __enter__(self) -> ServerWatch:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()

    def _watch(self) -> None:
        count = 0
        while not self._stop.wait(self.period_s):
            count = count + 1 if self.probe(self.api_url) else 0
            if count >= self.misses and not self._stop.is_set():
                try:
                    line = self.on_lost()
                except Exception as exc:  # the exit matters more than the record
                    line = f"the Prefect server at {self.api_url} stopped ({exc})"
                print(f"ivmp: error: {line}", file=sys.stderr, flush=True)
                self.exit_process(EXIT_SERVER_LOST)
                return
