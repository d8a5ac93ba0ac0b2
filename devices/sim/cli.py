"""Run every device simulator on pseudo-terminals: `run_simulators(config)` and `main()`.

The command line of the simulators (`python -m devices.sim.cli`, wired as `ivmp sim start`):
`main()` prints one port path per line (the path's last component is the bus name) and runs until
SIGINT/SIGTERM. The simulators themselves are `devices.sim.simulator_set`.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path

from devices.config import load_devices_config
from devices.sim.simulator_set import DEFAULT_CONFIG_DIR, run_simulators


def main(argv: list[str] | None = None) -> int:
    """`ivmp sim start`: run the simulators, print port paths, run until SIGINT/SIGTERM."""
    parser = argparse.ArgumentParser(prog="ivmp sim start", description=__doc__.splitlines()[0])
    parser.add_argument(
        "--config", type=Path, default=DEFAULT_CONFIG_DIR, help="device config directory"
    )
    parser.add_argument("--seed", type=int, default=None)
    parser.add_argument(
        "--time-scale", type=float, default=None, help="simulated seconds per wall second"
    )
    parser.add_argument("--dir", type=Path, default=None, help="where to put the port symlinks")
    parser.add_argument(
        "--truth-log", type=Path, default=None, help="append true poses at each fire (JSON lines)"
    )
    args = parser.parse_args(argv)
    try:
        config = load_devices_config(args.config)
    except Exception as exc:  # noqa: BLE001 - one line for the operator, never a traceback
        print(f"error: {exc}".splitlines()[0], file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    with run_simulators(
        config, seed=args.seed, time_scale=args.time_scale, directory=args.dir
    ) as sims:
        stream = args.truth_log.open("a") if args.truth_log else None
        sims.truth_stream = stream
        for bus in sims:
            print(sims[bus], flush=True)
        while not stop.wait(0.2):
            pass
        if stream is not None:
            stream.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
