"""Public SPARQL queries in worker processes that can be ended.

pyoxigraph has no query timeout, and it computes an aggregate (``COUNT``, ``GROUP BY``,
``ORDER BY``) before it yields the first row, so a check between rows cannot stop such a
query: the thread would run on for as long as the query does. Here each query runs in a
separate process that holds its own read-only handle on the on-disk store; the server
waits for the answer at most the time limit and, past it, kills the process (SIGKILL),
which really ends the work and gives its memory back, and starts a fresh one. The same
happens to a worker whose resident memory passes the memory limit while it works.

Workers are plain ``python -m kb.sparql.workers STORE GENERATION`` subprocesses (no
``fork`` of the threaded server, no re-import of the server's ``__main__``), spoken to
over their stdin and stdout with length-prefixed pickles of plain data: only this module
sends them, to processes it started itself. A read-only pyoxigraph handle is a snapshot
taken when it is opened, so every job carries the writer's :attr:`OxigraphStore.generation`
and a worker reopens its handle (a few milliseconds) when that has moved: a query sees
every write that finished before it was sent.

Workers cannot outlive the server or reach the network, and run at a lower CPU priority
(``nice`` 10) than the server, so runaway queries never take the CPU from short requests. Each asks the kernel to kill it
when the thread that started it ends (``PR_SET_PDEATHSIG``; all workers are started by one
thread the pool owns, so that is when the pool's process ends, SIGKILL included), and
moves into a network namespace of its own (``unshare(CLONE_NEWNET)``: only a loopback
interface that is down), so even a SERVICE call that got past
:func:`kb.sparql.checks.check_public_query` cannot connect anywhere. Where either is not
available (not Linux, no privilege for a namespace) the worker logs it when it starts.

Admission is :class:`kb.sparql.admission.Admission`, one place per worker: a query that
holds a place always finds an idle worker (or starts the pool). The time limit starts when
the worker takes the query, not while it waits for its place.

The pool is started on the first query, not with the server, and :meth:`close` ends every
worker. The in-memory store cannot be shared with another process; the knowledge base
then runs queries in its own threads with only the cooperative limit (see
:meth:`kb.knowledge.KnowledgeBase.public_answer`).
"""

from __future__ import annotations

import asyncio
import ctypes
import ctypes.util
import logging
import os
import pickle
import select
import signal
import struct
import subprocess
import sys
import threading
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import NamedTuple

import kb.errors
from kb.errors import QueryTimeout, QueryTooLarge, RoboEarthError, StoreUnavailable
from kb.sparql.admission import Admission
from kb.sparql.results import Answer, Negotiated

log = logging.getLogger(__name__)

_HEADER = struct.Struct("!Q")

#: Seconds a worker gets, past the time limit, to report its own cooperative timeout
#: before it is killed.
_GRACE = 0.2
#: Seconds a new worker may take to be ready (imports, store opened) before it is killed.
_START_LIMIT = 60.0
#: Seconds between two looks at a busy worker's memory.
_MEMORY_CHECK_INTERVAL = 0.1
_PAGE_SIZE = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096
_OVER_MEMORY = object()
#: Bytes read from a worker's pipe at a time: what a pipe holds (Linux: 64 KiB), which
#: no read can pass. A larger buffer is only allocated and freed again: past malloc's
#: mmap threshold (128 KiB) each read cost an mmap, an mremap and an munmap.
_READ_SIZE = 1 << 16


class QueryJob(NamedTuple):
    """One public query, as plain data: it goes to a worker as a plain tuple (pickled
    faster than a class's instance, and unpickled without it)."""

    text: str
    formats: Negotiated
    row_limit: int
    time_limit: float
    default_graphs: tuple[str, ...] | None
    named_graphs: tuple[str, ...] | None
    generation: int
    base_iri: str | None = None


class QueryWorkerPool:
    """At most ``size`` worker processes answering queries on the store at ``store_path``.

    Thread-safe: each request thread is admitted by ``admission`` (one place per worker),
    takes an idle worker (or starts the pool), hands it the job and waits for its answer
    until the job's time limit.

    Parameters
    ----------
    memory_limit_mib:
        How much a worker's resident memory may grow while it answers one query (0: no
        limit).
    admission:
        The gate of the service's public queries, of ``size`` places (by default one
        without a queue: a query finding every worker busy is refused).
    """

    def __init__(self, store_path: str | Path, size: int, *, memory_limit_mib: int = 0,
                 admission: Admission | None = None) -> None:
        if size < 1:
            raise ValueError(f"a query worker pool needs at least one worker, got {size}")
        if admission is not None and admission.size != size:
            raise ValueError(f"the pool's {size} workers need an admission of {size} places, "
                             f"not {admission.size}")
        self.store_path = Path(store_path)
        self.size = size
        self.memory_limit_mib = memory_limit_mib  #: 0: no limit
        self.admission = admission or Admission(size, what="query workers")
        self._idle: deque[_Worker] = deque()
        self._all: set[_Worker] = set()
        self._lock = threading.Lock()
        self._closed = False
        # Every worker is started by this one thread: a worker's parent-death signal fires
        # when the thread that started it ends, and this one lives as long as the pool.
        self._spawner = ThreadPoolExecutor(max_workers=1, thread_name_prefix="query-workers")
        self.killed = 0  #: workers ended for running past the time limit (for tests, figures)

    def answer(self, job: QueryJob, client: str | None = None) -> Answer:
        """The serialised answer to ``job``, within ``job.time_limit`` seconds of a worker
        taking it; ``client`` (:data:`kb.sparql.admission.QUERY_CLIENT` if omitted) names
        who asks.

        Raises
        ------
        ServiceBusy
            The queue is full, or this client holds its share of its places already.
        QueryTimeout
            The worker did not answer within the time limit and has been killed.
        QueryTooLarge
            The worker's memory grew past ``memory_limit_mib``; it has been killed.
        RoboEarthError
            Whatever the store raised for the query (``BadInput``, ``NotAcceptable``,
            ``StoreUnavailable`` ...), re-raised here with its class, code and message.
        """
        with self.admission.admitted(client):
            worker = self._take(job.generation)
            try:
                # A new worker's start (imports, opening the store) is not the query's time.
                worker.wait_until_ready(time.monotonic() + _START_LIMIT)
                deadline = time.monotonic() + job.time_limit
                worker.send(job)
                reply = worker.receive(deadline + _GRACE, self.memory_limit_mib)
            except OSError as error:  # the worker died under us (killed by the kernel?)
                self._discard(worker, job.generation)
                raise _worker_failed(error) from None
            except BaseException:
                self._discard(worker, job.generation)
                raise
            return self._finish(worker, job, reply, self._discard)

    async def answer_async(self, job: QueryJob, client: str | None = None) -> Answer:
        """:meth:`answer` for a coroutine of the server's event loop: the query waits for
        its place and for its answer without holding a thread; the loop only writes the
        job and reads the reply (the pool's start, and a killed worker's replacement, run
        in the loop's default executor)."""
        loop = asyncio.get_running_loop()

        async def discard(worker: _Worker, generation: int) -> None:
            worker.forget_reader()  # here, on its loop: the executor's thread need not ask it
            await loop.run_in_executor(None, self._discard, worker, generation)

        async with self.admission.admitted_async(client):
            worker = self._take_idle()
            if worker is None:
                worker = await loop.run_in_executor(None, self._take, job.generation)
            try:
                if not worker.ready:
                    worker.check_ready(await worker.receive_async(time.monotonic() + _START_LIMIT))
                deadline = time.monotonic() + job.time_limit
                worker.send(job)
                reply = await worker.receive_async(deadline + _GRACE, self.memory_limit_mib)
            except OSError as error:
                await discard(worker, job.generation)
                raise _worker_failed(error) from None
            except BaseException:  # its caller went away (cancelled): the work stops too
                await discard(worker, job.generation)
                raise
            if reply is None or reply is _OVER_MEMORY:
                await discard(worker, job.generation)
            return self._finish(worker, job, reply, lambda *_: None)

    def _finish(self, worker: _Worker, job: QueryJob, reply, discard) -> Answer:
        """The answer in ``reply``, or the error it stands for; ``discard`` ends a worker
        that ran past a limit (the caller's way: at once, or already done)."""
        if reply is None or reply is _OVER_MEMORY:
            discard(worker, job.generation)
            with self._lock:
                self.killed += 1
            if reply is _OVER_MEMORY:
                raise QueryTooLarge(f"the query needed more than {self.memory_limit_mib} MiB "
                                    "(setting ROBOEARTH_QUERY_MEMORY_LIMIT) and was stopped")
            raise QueryTimeout(f"the query ran past the time limit of {job.time_limit:g} s "
                               "and was stopped")
        self._give_back(worker)
        status, *values = reply
        if status == "ok":
            body, media_type, _ = values
            return Answer(body, media_type)
        class_name, code, message, _ = values
        error_class = getattr(kb.errors, class_name, RoboEarthError)
        if not (isinstance(error_class, type) and issubclass(error_class, RoboEarthError)):
            error_class = RoboEarthError
        raise error_class(message, code=code)

    def worker_pids(self) -> list[int]:
        """The process ids of the live workers (for tests and figures)."""
        with self._lock:
            return [worker.pid for worker in self._all]

    def close(self) -> None:
        """End every worker: idle ones are asked to exit, busy ones are killed."""
        with self._lock:
            self._closed = True
            workers = list(self._all)
            idle = set(self._idle)
            self._all.clear()
            self._idle.clear()
        self.admission.close()
        for worker in workers:
            worker.stop(kill=worker not in idle)
        self._spawner.shutdown(wait=False)

    # -- the pool ---------------------------------------------------------------------

    def _take_idle(self) -> _Worker | None:
        """An idle worker for an admitted query; ``None`` if the pool must start first."""
        with self._lock:
            self._check_open()
            return self._idle.pop() if self._idle else None

    def _take(self, generation: int) -> _Worker:
        """An idle worker for an admitted query (the admission holds one place per worker,
        so there is one, or the pool has not started yet)."""
        with self._lock:
            self._check_open()
            if self._idle:
                return self._idle.pop()
            if len(self._all) >= self.size:
                raise AssertionError("an admitted query found no worker: admission and pool disagree")
            # Start the whole pool at once: spawning is cheap (the imports happen in the
            # children, in parallel), and a second query arriving while the first runs
            # should find a worker that is already warm.
            new = [self._start(generation) for _ in range(self.size - len(self._all))]
            self._all.update(new)
            self._idle.extendleft(new[1:])
            return new[0]

    def _start(self, generation: int) -> _Worker:
        return self._spawner.submit(_Worker.start, self.store_path, generation).result()

    def _check_open(self) -> None:
        if self._closed:
            raise RoboEarthError("the knowledge base is closed", code="closed")

    def _give_back(self, worker: _Worker) -> None:
        with self._lock:
            if self._closed:
                stop = True
            else:
                stop = False
                # Most recently used is taken first: a worker that answers one query after
                # another keeps its caches warm (taken in turns, four workers each cost
                # 2.5 times the CPU per short query that one does).
                self._idle.append(worker)
        if stop:
            worker.stop(kill=False)

    def _discard(self, worker: _Worker, generation: int) -> None:
        worker.stop(kill=True)
        with self._lock:
            self._all.discard(worker)
            closed = self._closed
        if closed:
            return
        # Replace it at once, so the pool is warm again by the next query.
        replacement = self._start(generation)
        with self._lock:
            if self._closed:
                stop = True
            else:
                stop = False
                self._all.add(replacement)
                self._idle.appendleft(replacement)
        if stop:
            replacement.stop(kill=True)


class _Worker:
    """One worker process and its two pipes."""

    def __init__(self, process: subprocess.Popen) -> None:
        self.process = process
        self.pid = process.pid
        self.ready = False  #: it said so: imports done, store open
        #: Its resident memory after its last answer (or when it became ready), as it
        #: reported it: what it holds between queries (imports, store, caches) is not a
        #: query's, so the memory limit counts from here.
        self.baseline_mib = 0.0
        # Replies are read as they come, never blocking: the pipe holds 64 KiB, a reply
        # may be far larger, and an event loop watching the descriptor sets it
        # non-blocking anyway (libuv does).
        self._replies = process.stdout.fileno()
        os.set_blocking(self._replies, False)
        self._frames = _Frames()
        # An event loop that read a reply keeps watching the pipe (registering and
        # unregistering it cost each answer an ioctl and epoll_ctl calls): the loop it
        # is registered with, the future of the coroutine waiting (None: none waits;
        # the reader runs only while one is suspended on it), what it read.
        self._loop: asyncio.AbstractEventLoop | None = None
        self._woken: asyncio.Future | None = None
        self._outcome: list = []  # the reply, or the error that ended the worker

    @classmethod
    def start(cls, store_path: Path, generation: int) -> _Worker:
        # Run from the directory that holds this ``kb`` package: ``-m`` puts the working
        # directory first on sys.path, so the worker runs the server's own code whether
        # that is installed or a source tree.
        process = subprocess.Popen(
            [sys.executable, "-m", "kb.sparql.workers", str(store_path.resolve()), str(generation),
             str(os.getpid())],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, bufsize=0, cwd=_ROOT,
            start_new_session=True)  # a Ctrl-C meant for the server is not the workers'
        return cls(process)

    def wait_until_ready(self, deadline: float) -> None:
        """Wait for the frame a new worker sends once it can answer.

        Raises
        ------
        RoboEarthError
            It was not ready by ``deadline``, or ended (the caller kills it).
        """
        if not self.ready:
            self.check_ready(self.receive(deadline))

    def check_ready(self, reply) -> None:
        """Take ``reply``, the first frame received from a new worker, as its ready frame."""
        if not (isinstance(reply, tuple) and reply[:1] == ("ready",)):
            raise RoboEarthError(f"a query worker did not start within {_START_LIMIT:g} s; see the "
                                 "server log", code="query_worker_failed")
        self.baseline_mib = reply[1]
        self.ready = True

    def send(self, job: QueryJob) -> None:
        _write_frame(self.process.stdin, pickle.dumps(tuple(job), protocol=pickle.HIGHEST_PROTOCOL))

    def receive(self, deadline: float, memory_limit_mib: int = 0):
        """The worker's reply; ``None`` if none began to arrive before ``deadline``;
        ``_OVER_MEMORY`` if the worker's resident memory grew past its
        :attr:`baseline_mib` by more than ``memory_limit_mib``. Once a reply has begun,
        the rest is waited for (the worker writes it in one go)."""
        # poll, not select: a busy server's descriptors may be numbered past FD_SETSIZE.
        poller = select.poll()
        poller.register(self._replies, select.POLLIN | select.POLLHUP | select.POLLERR)
        while True:
            wait = self._next_wait(deadline, memory_limit_mib)
            if wait is None:
                return None
            if poller.poll(max(1, int(wait * 1000))):
                reply = self._read_available()
                if reply is not None:
                    return reply
            elif self._over(memory_limit_mib):
                return _OVER_MEMORY

    async def receive_async(self, deadline: float, memory_limit_mib: int = 0):
        """:meth:`receive` without blocking the event loop: the loop reads the pipe as
        the reply arrives (and goes on watching it for the next: :meth:`forget_reader`)."""
        loop = asyncio.get_running_loop()
        if self._loop is not loop:
            self.forget_reader()
            loop.add_reader(self._replies, self._readable)
            self._loop = loop
        outcome = self._outcome
        outcome.clear()
        while not outcome:
            wait = self._next_wait(deadline, memory_limit_mib)
            if wait is None:
                return None
            self._woken = woken = loop.create_future()
            timer = loop.call_later(wait, _settle, woken)
            try:
                await woken
            finally:
                timer.cancel()
                self._woken = None
            if not outcome and self._over(memory_limit_mib):
                return _OVER_MEMORY
        reply = outcome.pop()
        if isinstance(reply, RoboEarthError):
            raise reply
        return reply

    def _readable(self) -> None:
        """The loop's reader: a reply for the coroutine waiting, or, when none waits (a
        thread took this worker, or it ended while idle), the end of the watch: the loop
        never reads what is not its own, nor wakes again and again for it."""
        if self._woken is None:
            self.forget_reader()
            return
        if self._outcome:
            return
        try:
            reply = self._read_available()
        except RoboEarthError as error:
            reply = error
        if reply is not None:
            self._outcome.append(reply)
            _settle(self._woken)

    def forget_reader(self) -> None:
        """Stop the event loop's watch on the pipe: on the loop's thread at once, from
        another through the loop (waiting for it, at most a second), before the pipe is
        closed: a closed descriptor's number is soon another's."""
        loop, self._loop = self._loop, None
        if loop is None or loop.is_closed():
            return
        try:
            on_loop = asyncio.get_running_loop() is loop
        except RuntimeError:  # no loop runs in this thread
            on_loop = False
        if on_loop:
            loop.remove_reader(self._replies)
            return
        done = threading.Event()

        def remove() -> None:
            loop.remove_reader(self._replies)
            done.set()

        try:
            loop.call_soon_threadsafe(remove)
        except RuntimeError:  # closed meanwhile
            return
        done.wait(1.0)

    def _next_wait(self, deadline: float, memory_limit_mib: int) -> float | None:
        """Seconds to wait for the reply before looking at the worker's memory again;
        ``None`` once ``deadline`` has passed with no reply begun (the rest of one that
        has begun is waited for past it)."""
        if self._frames.begun:
            return _MEMORY_CHECK_INTERVAL
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            return None
        return min(remaining, _MEMORY_CHECK_INTERVAL) if memory_limit_mib else remaining

    def _read_available(self):
        """Read what the pipe holds; the reply once its frame is whole, else ``None``.

        Raises
        ------
        RoboEarthError
            The worker ended (end of the pipe) before its reply was whole.
        """
        try:
            chunk = os.read(self._replies, _READ_SIZE)
        except BlockingIOError:
            return None
        if not chunk:
            raise RoboEarthError("a query worker ended without answering; see the server log",
                                 code="query_worker_failed")
        frame = self._frames.feed(chunk)
        if frame is None:
            return None
        reply = pickle.loads(frame)
        if reply[0] in ("ok", "error"):
            self.baseline_mib = reply[-1]
        return reply

    def _over(self, memory_limit_mib: int) -> bool:
        return bool(memory_limit_mib) and self.resident_mib() - self.baseline_mib > memory_limit_mib

    def resident_mib(self) -> float:
        """The worker's resident memory (Linux ``/proc``; 0 where that is missing)."""
        try:
            with open(f"/proc/{self.pid}/statm", "rb") as statm:
                return _statm_mib(statm.read())
        except OSError:
            return 0.0

    def stop(self, *, kill: bool) -> None:
        if kill:
            self.process.kill()
        else:
            try:
                self.process.stdin.close()  # end of input: the worker exits
            except OSError:
                pass
        try:
            self.process.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
        self.forget_reader()  # before the pipe it watches is closed
        for pipe in (self.process.stdin, self.process.stdout):
            try:
                pipe.close()
            except OSError:
                pass


def _settle(future: asyncio.Future) -> None:
    if not future.done():
        future.set_result(None)


class _Frames:
    """The bytes read from a pipe between the server and a worker, cut into length-prefixed
    frames (jobs one way, replies the other)."""

    def __init__(self) -> None:
        self._buffer = bytearray()

    @property
    def begun(self) -> bool:
        """Part of a frame has arrived."""
        return bool(self._buffer)

    def feed(self, data: bytes) -> bytes | None:
        """Add ``data``; the first whole frame, taken out, or ``None`` while it is not."""
        self._buffer += data
        if len(self._buffer) < _HEADER.size:
            return None
        (length,) = _HEADER.unpack_from(self._buffer)
        end = _HEADER.size + length
        if len(self._buffer) < end:
            return None
        frame = bytes(self._buffer[_HEADER.size:end])
        del self._buffer[:end]
        return frame


def _statm_mib(statm: bytes) -> float:
    """The resident size in MiB that a ``/proc/PID/statm`` text gives (0 if unreadable)."""
    try:
        return int(statm.split()[1]) * _PAGE_SIZE / 2**20
    except (IndexError, ValueError):
        return 0.0


def _worker_failed(error: OSError) -> RoboEarthError:
    return RoboEarthError(f"a query worker failed: {error}", code="query_worker_failed")


# The directory that holds the ``kb`` package.
_ROOT = str(Path(__file__).resolve().parents[2])


def _write_frame(pipe, payload: bytes) -> None:
    pipe.write(_HEADER.pack(len(payload)) + payload)
    pipe.flush()


def _read_frame(pipe, frames: _Frames) -> bytes | None:
    """The next whole frame from the blocking ``pipe``, read as it comes into ``frames``
    (a job is written in one go: one read, not one for its length and one for the rest);
    ``None`` at the end of the pipe."""
    frame = frames.feed(b"")
    while frame is None:
        chunk = pipe.read(_READ_SIZE)
        if not chunk:
            return None
        frame = frames.feed(chunk)
    return frame


# -- the worker process -----------------------------------------------------------------

_NICENESS = 10
_PR_SET_PDEATHSIG = 1
_CLONE_NEWNET = 0x40000000
_CLONE_NEWUSER = 0x10000000


def die_with_parent(parent: int) -> bool:
    """Ask the kernel to SIGKILL this process when the thread that started it ends; exit
    now if ``parent`` has ended already. False where there is no ``prctl`` (not Linux)."""
    libc = _libc()
    if libc is None or libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) != 0:
        return False
    if os.getppid() != parent:  # it ended before the signal was asked for
        os._exit(1)
    return True


def isolate_network() -> str | None:
    """Move this process into a network namespace of its own, where only a loopback
    interface exists and is down: nothing it does reaches a host, not even this one.

    Returns ``None`` when done, else why not (tried as root, then in a user namespace
    of its own, which unprivileged users may create where the kernel allows it).
    """
    libc = _libc()
    if libc is None:
        return "no C library with unshare(2) here"
    for flags in (_CLONE_NEWNET, _CLONE_NEWUSER | _CLONE_NEWNET):
        if libc.unshare(flags) == 0:
            return None
        failure = os.strerror(ctypes.get_errno())
    return f"unshare(CLONE_NEWNET) failed: {failure}"


def _libc():
    if not sys.platform.startswith("linux"):
        return None
    try:
        return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    except OSError:
        return None


def _serve(store_path: str, generation: int, parent: int) -> None:
    if not die_with_parent(parent):
        log.warning("query worker %d: no parent-death signal here; it may outlive a killed server",
                    os.getpid())
    # Below the server in the CPU's queue: however many runaway queries compute, the
    # server's threads (health checks, downloads, kept answers) are scheduled first.
    os.nice(_NICENESS)
    refused = isolate_network()
    if refused is not None:
        log.warning("query worker %d keeps the network (%s): SERVICE is refused by the query "
                    "check only", os.getpid(), refused)

    import rdflib.plugins.sparql.parser  # noqa: F401  (the query check's parser, loaded before the first job)

    from kb.store import OxigraphStore

    # The protocol owns the real stdout; anything printed goes to stderr (the server's log).
    replies = os.fdopen(os.dup(sys.stdout.fileno()), "wb", buffering=0)
    os.dup2(sys.stderr.fileno(), sys.stdout.fileno())
    jobs = os.fdopen(os.dup(sys.stdin.fileno()), "rb", buffering=0)
    frames = _Frames()

    store = OxigraphStore(store_path, read_only=True)
    opened_at = generation
    try:  # kept open: each reply says how much memory the worker holds after it
        statm = os.open("/proc/self/statm", os.O_RDONLY)
    except OSError:
        statm = None

    def resident() -> float:
        return 0.0 if statm is None else _statm_mib(os.pread(statm, 256, 0))

    _write_frame(replies, pickle.dumps(("ready", resident()), protocol=pickle.HIGHEST_PROTOCOL))
    while True:
        frame = _read_frame(jobs, frames)
        if frame is None:
            return
        job = QueryJob(*pickle.loads(frame))
        try:
            if job.generation != opened_at:
                store.reopen()
                opened_at = job.generation
            try:
                answer = _answer(store, job)
            except StoreUnavailable:
                # A table file of this snapshot went away under it (the writer compacted
                # it; see OxigraphStore._open_read_only): a fresh snapshot, and once more.
                store.reopen()
                answer = _answer(store, job)
            reply = ("ok", answer.body, answer.media_type)
        except RoboEarthError as error:
            reply = ("error", type(error).__name__, error.code, error.message)
        except Exception as error:  # a bug: tell the caller, keep serving
            log.exception("query worker failed")
            reply = ("error", "RoboEarthError", "internal_error", f"the query worker failed: {error}")
        _write_frame(replies, pickle.dumps(reply + (resident(),), protocol=pickle.HIGHEST_PROTOCOL))


def _answer(store, job: QueryJob) -> Answer:
    return store.answer(job.text, formats=job.formats, row_limit=job.row_limit,
                        time_limit=job.time_limit, default_graphs=job.default_graphs,
                        named_graphs=job.named_graphs, base_iri=job.base_iri)


if __name__ == "__main__":
    _serve(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]))
