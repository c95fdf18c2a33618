"""Work a caller decides the cost of, run in a child process that is killed at its limits.

Parsing and reasoning over an untrusted description is pure Python and Rust that holds the
GIL: in the server's own process it would stop every other request for as long as it
runs, and it could not be stopped. :class:`BoundedRunner` runs such a function in a child
process instead and waits for its answer on a pipe (a wait that holds no lock and not the
GIL), killing the child (SIGKILL) when it passes the time limit or its memory grows past
the memory limit. The child's answer, or the :class:`~kb.errors.RoboEarthError` it
raised, comes back as a pickle.

Children are forked from multiprocessing's *forkserver*: one clean process per server
process, started on first use, that has imported :data:`PRELOAD` once, so a child costs a
fork (a few milliseconds), not an interpreter start and the imports (about a second).
The threaded server itself never forks (forking a threaded process can deadlock). Every
child asks the kernel for SIGKILL when its parent, the forkserver, ends
(``PR_SET_PDEATHSIG``), and the forkserver ends when the server process does (its "alive"
pipe from the server closes; each child closes its own copy of that pipe first), so no
child outlives the server, however the server ends.

Memory is measured as the child's private memory (``/proc/PID/smaps_rollup``:
``Private_Clean + Private_Dirty``), which is what the child has grown by since the fork:
the pages it shares with the forkserver (the imported libraries) are not its cost.
"""

from __future__ import annotations

import logging
import multiprocessing
import multiprocessing.forkserver
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from functools import lru_cache
from typing import Any, TypeVar

from kb.errors import PayloadTooLarge, RoboEarthError, ServiceBusy

log = logging.getLogger(__name__)

T = TypeVar("T")

#: Modules the forkserver imports once, so that children start with them loaded (the
#: readers, the reasoner, the validator's SHACL engine, the OctoMap fusion and scan insertion
#: with their compiled kernels).
PRELOAD = ("kb.service.robots", "kb.service.environments", "kb.service.scans", "kb.mapping.warmup",
           "kb.robot.validate", "reasonable", "pyshacl")
#: Seconds between two looks at a working child's memory.
_MEMORY_CHECK_INTERVAL = 0.05
_PR_SET_PDEATHSIG = 1


class BoundedRunner:
    """Runs functions in child processes, at most ``concurrency`` at a time, each killed
    past ``time_limit`` seconds or ``memory_limit_mib`` MiB of its own memory (0: no limit).

    ``what`` names the work in refusals ("reading the description"); ``time_setting`` and
    ``memory_setting`` name the settings of the two limits, so that a refusal says which one
    to raise. Thread-safe.
    """

    def __init__(self, *, time_limit: float, memory_limit_mib: int, concurrency: int,
                 what: str = "the work", time_setting: str = "", memory_setting: str = "") -> None:
        if concurrency < 1:
            raise ValueError(f"a bounded runner needs a concurrency of at least 1, got {concurrency}")
        self.time_limit = time_limit
        self.memory_limit_mib = memory_limit_mib
        self.concurrency = concurrency
        self.what = what
        self.time_setting = time_setting
        self.memory_setting = memory_setting
        self._slots = threading.BoundedSemaphore(concurrency)
        self._lock = threading.Lock()
        self.killed = 0  #: children ended at a limit (for tests and figures)

    def run(self, function: Callable[..., T], *args: Any) -> T:
        """``function(*args)``, computed in a child process within the limits.

        ``function`` and ``args`` must be picklable (a module-level function, plain data),
        and so must its result.

        Raises
        ------
        PayloadTooLarge
            The child ran past the time limit or grew past the memory limit; it has been
            killed. The message names the limit and its value.
        ServiceBusy
            ``concurrency`` children stayed busy for the whole time limit.
        RoboEarthError
            Whatever ``function`` raised of the kind (re-raised here as it was), or a
            ``bounded_work_failed`` error if the child died otherwise.
        """
        if not self._slots.acquire(timeout=self.time_limit):
            raise ServiceBusy(f"{self.concurrency} children were busy with {self.what} for "
                              f"{self.time_limit:g} s; try again later", retry_after=self.time_limit)
        try:
            return self._run(function, args)
        finally:
            self._slots.release()

    def warm(self) -> None:
        """Start the forkserver now, in the background (it imports :data:`PRELOAD`, about a
        second), so that the first :meth:`run` does not wait for it."""
        _context()
        threading.Thread(target=multiprocessing.forkserver.ensure_running, name="forkserver start",
                         daemon=True).start()

    def _run(self, function: Callable[..., T], args: tuple) -> T:
        context = _context()
        receiver, sender = context.Pipe(duplex=False)
        process = context.Process(target=_child, args=(function, args, sender, os.getpid()),
                                  name=f"bounded {getattr(function, '__name__', 'work')}", daemon=True)
        process.start()
        sender.close()  # the child holds the only writing end: EOF if it dies
        deadline = time.monotonic() + self.time_limit
        try:
            while True:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    self._stop(process)
                    raise PayloadTooLarge(
                        f"{self.what} took longer than the time limit of {self.time_limit:g} s "
                        f"({self.time_setting}) and was stopped", code="time_limit")
                if receiver.poll(min(remaining, _MEMORY_CHECK_INTERVAL)):
                    try:
                        status, value = receiver.recv()
                    except EOFError:
                        process.join(5)
                        raise RoboEarthError(f"the child process for {self.what} ended without an "
                                             f"answer (exit code {process.exitcode}); see the server log",
                                             code="bounded_work_failed") from None
                    break
                if self.memory_limit_mib and private_mib(process.pid) > self.memory_limit_mib:
                    self._stop(process)
                    raise PayloadTooLarge(
                        f"{self.what} needed more than the memory limit of {self.memory_limit_mib} MiB "
                        f"({self.memory_setting}) and was stopped", code="memory_limit")
        finally:
            receiver.close()
            process.join(5)
            if process.is_alive():
                _kill(process)
            process.close()
        if status == "error":
            raise value
        return value

    def _stop(self, process) -> None:
        _kill(process)
        with self._lock:
            self.killed += 1


def _kill(process) -> None:
    try:
        process.kill()
        process.join(5)
    except (ValueError, OSError):  # already closed or gone
        pass


@lru_cache(maxsize=1)
def _context():
    context = multiprocessing.get_context("forkserver")
    # Not '__main__' (the default): the server's main module (uvicorn's, pytest's) is no
    # business of a child's, and running it again could start a second server.
    context.set_forkserver_preload(list(PRELOAD))
    return context


def private_mib(pid: int) -> float:
    """A process's private memory in MiB (Linux; its resident memory where smaps_rollup is
    missing, 0 once it is gone)."""
    try:
        with open(f"/proc/{pid}/smaps_rollup") as rollup:
            private = sum(int(line.split()[1]) for line in rollup
                          if line.startswith(("Private_Clean:", "Private_Dirty:")))
        return private / 1024
    except OSError:
        pass
    try:
        with open(f"/proc/{pid}/statm") as statm:
            return int(statm.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, IndexError, ValueError):
        return 0.0


def die_with_parent() -> None:
    """Ask the kernel for SIGKILL when this process's parent ends (Linux; nothing elsewhere)."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) != 0:
        log.warning("prctl(PR_SET_PDEATHSIG) failed: errno %d", ctypes.get_errno())


def _release_forkserver() -> None:
    """Close this child's copy of the forkserver's "alive" pipe.

    multiprocessing hands every child of the forkserver the writing end of the pipe whose
    end-of-file tells the forkserver that the server has gone (so that children could start
    children of their own). Held by a working child, it would keep the forkserver, and so
    the child's parent-death signal, alive after the server died.
    """
    server = getattr(multiprocessing.forkserver, "_forkserver", None)
    descriptor = getattr(server, "_forkserver_alive_fd", None)
    if descriptor is not None:
        try:
            os.close(descriptor)
        except OSError:
            pass
        server._forkserver_alive_fd = None


def _child(function: Callable, args: Sequence, sender, server_pid: int) -> None:
    _release_forkserver()
    die_with_parent()
    # The server may have ended between the fork and the prctl: then nobody waits for us.
    try:
        os.kill(server_pid, 0)
    except ProcessLookupError:
        os._exit(1)
    try:
        reply = ("ok", function(*args))
    except RoboEarthError as error:
        reply = ("error", error)
    except Exception as error:  # a bug: tell the caller, with the traceback in the log
        log.exception("bounded work failed")
        reply = ("error", RoboEarthError(f"the child process failed: {type(error).__name__}: {error}",
                                         code="bounded_work_failed"))
    sender.send(reply)
    sender.close()
