"""One writer per run folder: an exclusive lock on ``RUN/.lock`` held while a panel runs in it.

The lock is an advisory ``flock`` on the file, so the operating system releases it when its process
dies however it dies; the file itself says who took it and when (PID, host, time), which is what a
refusal names. A lock file left by a process that is gone is taken over, and the taking says so.
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
import socket
import time
from pathlib import Path

from geot2v.errors import InputError

log = logging.getLogger(__name__)


class RunInUse(InputError):
    """Another process holds the run folder's lock."""


class RunLock:
    """``with RunLock(run):`` holds ``run/.lock`` exclusively, or raises :class:`RunInUse` naming
    the holder (``RUN is in use by PID N on HOST since T``); re-entrant within one process."""

    _held: dict[str, int] = {}  # path -> depth, for nested runs of one process on one folder

    def __init__(self, run):
        self.run = Path(run)
        self.path = self.run / ".lock"
        self.fd: int | None = None

    def __enter__(self) -> RunLock:
        key = str(self.path.resolve())
        if RunLock._held.get(key):
            RunLock._held[key] += 1
            return self
        self.run.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _read_holder(fd)
            os.close(fd)
            raise RunInUse(
                self.run,
                f"in use by PID {holder.get('pid', '?')} on {holder.get('host', '?')} since "
                f"{holder.get('since', '?')} (one writer per run folder; wait for it or "
                f"stop it)",
            ) from None
        old = _read_holder(fd)
        if old.get("pid") and old.get("pid") != os.getpid():
            log.warning(
                "%s: took over the lock left by PID %s (since %s), which no longer holds it",
                self.run,
                old.get("pid"),
                old.get("since"),
            )
        os.ftruncate(fd, 0)
        os.pwrite(
            fd,
            json.dumps(
                {
                    "pid": os.getpid(),
                    "host": socket.gethostname(),
                    "since": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
                }
            ).encode(),
            0,
        )
        self.fd = fd
        RunLock._held[key] = 1
        return self

    def __exit__(self, *exc) -> None:
        key = str(self.path.resolve())
        RunLock._held[key] -= 1
        if RunLock._held[key] or self.fd is None:
            return
        del RunLock._held[key]
        os.ftruncate(self.fd, 0)
        fcntl.flock(self.fd, fcntl.LOCK_UN)
        os.close(self.fd)
        self.fd = None


def _read_holder(fd: int) -> dict:
    try:
        return json.loads(os.pread(fd, 4096, 0).decode() or "{}")
    except (ValueError, OSError):
        return {}
