"""One cell per folder: a lock held for the life of ``cell run`` beside its control socket.

A second ``cell run`` with the same socket would fight the first for the devices (one robot
connection, one serial line) and unlink its socket; it refuses with one line instead.  The lock
is ``flock`` on ``<socket>.lock``: the kernel drops it when the process dies however it dies, so
a killed cell never leaves a stale lock behind.
"""
from __future__ import annotations

import fcntl
import os
from pathlib import Path
from typing import IO


class AlreadyRunning(Exception):
    """Another cell holds the lock; ``str()`` is the line to print."""


def hold_instance_lock(socket_path: Path) -> IO[str]:
    """Take the lock (keep the returned file open while the cell runs) or raise
    :class:`AlreadyRunning` naming the other process."""
    path = Path(str(socket_path) + ".lock")
    path.parent.mkdir(parents=True, exist_ok=True)
    f = open(path, "a+", encoding="utf-8")
    try:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.seek(0)
        pid = f.read().strip() or "?"
        f.close()
        raise AlreadyRunning(f"another cell is already running with socket {socket_path} (pid {pid}): "
                             f"stop it first (`cell stop`, or `systemctl stop cell`)") from None
    f.seek(0)
    f.truncate()
    f.write(f"{os.getpid()}\n")
    f.flush()
    return f
