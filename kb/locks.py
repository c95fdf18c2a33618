"""Locks that hold across the service's processes: a thread lock plus ``flock`` on a file.

Several service processes (uvicorn ``--workers N``) share one remote store and one data folder.
A check-then-write (does this uid exist? then store it) and the making of one map must run
in one process at a time, or two processes make the same map twice. ``flock`` on a file
in the shared data folder excludes other processes; the kernel releases it when its
holder dies, even by SIGKILL, so a killed process never leaves a lock held. (``flock``
locks of separately opened files exclude each other even within one process; the thread
lock in front makes waiting threads cheap.)
"""

from __future__ import annotations

import fcntl
import os
import threading
from pathlib import Path


class SharedLock:
    """A reentrant lock shared by the threads of this process and by every process that
    locks the same file ``path``."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._thread_lock = threading.RLock()
        self._depth = 0
        self._descriptor: int | None = None

    def __enter__(self) -> SharedLock:
        self._thread_lock.acquire()
        try:
            if self._depth == 0:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                descriptor = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o600)
                try:
                    fcntl.flock(descriptor, fcntl.LOCK_EX)
                except BaseException:
                    os.close(descriptor)
                    raise
                self._descriptor = descriptor
            self._depth += 1
        except BaseException:
            self._thread_lock.release()
            raise
        return self

    def __exit__(self, *exc_info) -> None:
        self._depth -= 1
        if self._depth == 0 and self._descriptor is not None:
            os.close(self._descriptor)  # closing the file releases the flock
            self._descriptor = None
        self._thread_lock.release()
