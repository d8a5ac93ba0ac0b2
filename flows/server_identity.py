"""Whose Prefect server is this? Identity checks before the CLI adopts or signals a process.

A pid in a state file can be stale (the server died, the pid was reused), and a server on the
default port can be another checkout's or another home's. So the CLI adopts a server, or sends it
a signal, only when the process is this home's: its command line is `prefect server start ...
--port PORT`, its environment has this home's `PREFECT_HOME`, and it leads its own process group
(the CLI starts it with a new session, so the group is one the CLI created). Linux `/proc` is
read directly; where it cannot be read, the answer is "not ours" (never signal on a guess).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class ProcessInfo:
    pid: int
    cmdline: tuple[str, ...]
    prefect_home: str | None  # None: environment unreadable or not set

    @property
    def is_prefect_server(self) -> bool:
        args = list(self.cmdline)
        return "prefect" in " ".join(args) and "server" in args and "start" in args

    def port_arg(self) -> str | None:
        args = list(self.cmdline)
        return args[args.index("--port") + 1] if "--port" in args[:-1] else None

    def describe(self) -> str:
        cmd = " ".join(self.cmdline)
        cmd = cmd if len(cmd) <= 100 else cmd[:97] + "..."
        home = f", PREFECT_HOME={self.prefect_home}" if self.prefect_home else ""
        return f"pid {self.pid} ({cmd}{home})"


def process_info(pid: int) -> ProcessInfo | None:
    """Command line and PREFECT_HOME of a live process, or None if it is gone or unreadable."""
    if pid <= 0:
        return None
    proc = Path(f"/proc/{pid}")
    try:
        raw = (proc / "cmdline").read_bytes()
    except OSError:
        return None
    cmdline = tuple(a.decode(errors="replace") for a in raw.split(b"\0") if a)
    home = None
    try:
        for item in (proc / "environ").read_bytes().split(b"\0"):
            if item.startswith(b"PREFECT_HOME="):
                home = item.split(b"=", 1)[1].decode(errors="replace")
    except OSError:
        pass
    return ProcessInfo(pid, cmdline, home)


def is_home_server(pid: int, port: int, home: Path) -> bool:
    """True only if `pid` is the Prefect server of `home` on `port`, leading its own group."""
    info = process_info(pid)
    if info is None or not info.is_prefect_server or info.port_arg() != str(port):
        return False
    if info.prefect_home is None or Path(info.prefect_home).resolve() != home.resolve():
        return False
    try:
        return os.getpgid(pid) == pid
    except OSError:
        return False


def _listening_inodes(port: int) -> set[str]:
    inodes = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            fields = line.split()
            if (
                len(fields) > 9
                and fields[3] == "0A"
                and int(fields[1].rsplit(":", 1)[1], 16) == port
            ):
                inodes.add(fields[9])
    return inodes


def port_holder(port: int) -> ProcessInfo | None:
    """The process listening on TCP `port` (this user's processes only), if it can be found."""
    inodes = _listening_inodes(port)
    if not inodes:
        return None
    targets = {f"socket:[{i}]" for i in inodes}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fds = list((entry / "fd").iterdir())
        except OSError:
            continue
        for fd in fds:
            try:
                if os.readlink(fd) in targets:
                    return process_info(int(entry.name))
            except OSError:
                continue
    return None


def describe_port_holder(port: int) -> str:
    """One phrase for what holds `port`, for error messages."""
    holder = port_holder(port)
    if holder is None:
        return "a process this user cannot see (another user's, or another container's)"
    if holder.is_prefect_server:
        return f"another Prefect server, {holder.describe()}"
    return holder.describe()


__all__ = ["ProcessInfo", "describe_port_holder", "is_home_server", "port_holder", "process_info"]
