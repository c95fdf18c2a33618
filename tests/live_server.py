"""A real server on loopback, as a subprocess, and the /proc figures the tests read from it.

``roboearth serve`` (werkzeug, threads) or uvicorn serving ``server.asgi`` (one process by
default), the way README says production runs. The server closes its knowledge base when it is stopped, so
its query workers end with it; :func:`running_server` checks that they did.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
import urllib.request
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from tests.conftest import REPOSITORY

LAUNCHER = "import sys; from server.cli import main; sys.exit(main())"
#: uvicorn's options for server.asgi, as README's "Production" gives them.
PRODUCTION_OPTIONS = ("--factory", "--loop", "uvloop", "--http", "server.http1:BoundedHttpToolsProtocol",
                      "--no-access-log", "--timeout-graceful-shutdown", "5")


@dataclass
class LiveServer:
    url: str
    process: subprocess.Popen

    @property
    def pid(self) -> int:
        """The server's process: with one production process (uvicorn) or ``roboearth
        serve``, the one that holds the knowledge base and starts the query workers."""
        return self.process.pid


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@contextmanager
def running_server(data_dir: Path, log_path: Path, *, environment: Mapping[str, str] | None = None,
                   production: bool = False, workers: int = 1) -> Iterator[LiveServer]:
    """Serve ``data_dir`` on 127.0.0.1 until the block ends; then stop it and its workers.

    ``production``: uvicorn with ``workers`` processes, as README's "Production" starts
    it (with one, the server's own process holds the knowledge base; with more, each of
    its children does); else ``roboearth serve``.
    """
    port = free_port()
    env = {**os.environ, "PYTHONPATH": str(REPOSITORY), "ROBOEARTH_DATA": str(data_dir),
           **(environment or {})}
    if production:
        command = [sys.executable, "-m", "uvicorn", *PRODUCTION_OPTIONS, "--workers", str(workers),
                   "--host", "127.0.0.1", "--port", str(port), "server.asgi:create_asgi_app"]
    else:
        command = [sys.executable, "-c", LAUNCHER, "serve", "--data", str(data_dir), "--port", str(port)]
    with log_path.open("wb") as log:
        process = subprocess.Popen(command, cwd=REPOSITORY, env=env, stdout=log, stderr=subprocess.STDOUT)
        server = LiveServer(f"http://127.0.0.1:{port}", process)
        workers: set[int] = set()
        try:
            wait_until_up(server.url + "/healthz", process)
            yield server
            workers = set(descendants(process.pid))
        finally:
            process.terminate()
            try:
                process.wait(timeout=15)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
    deadline = time.monotonic() + 10
    while any(alive(pid) for pid in workers) and time.monotonic() < deadline:
        time.sleep(0.05)
    left = [pid for pid in workers if alive(pid)]
    assert not left, f"query workers {left} outlived the server; see {log_path}"


def wait_until_up(url: str, process: subprocess.Popen, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while True:
        if process.poll() is not None:
            raise RuntimeError(f"the server exited with {process.returncode} before answering")
        try:
            with urllib.request.urlopen(url, timeout=5) as response:
                response.read()
                return
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)


def descendants(pid: int) -> list[int]:
    """The processes whose parent chain leads to ``pid`` (the server's worker process, query workers)."""
    parents: dict[int, int] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                stat = Path(f"/proc/{entry}/stat").read_text()
            except OSError:
                continue
            # The command name is in parentheses and may hold spaces; the ppid follows it.
            parents[int(entry)] = int(stat.rsplit(")", 1)[1].split()[1])
    found, frontier = [], [pid]
    while frontier:
        parent = frontier.pop()
        children = [child for child, ppid in parents.items() if ppid == parent]
        found.extend(children)
        frontier.extend(children)
    return found


def command_line(pid: int) -> bytes:
    """The process's command line, its arguments joined by NUL (empty once it is gone)."""
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return b""


def query_workers(pid: int) -> list[int]:
    """The SPARQL query workers below ``pid`` (not the forkserver of description work, nor
    multiprocessing's resource tracker)."""
    return [child for child in descendants(pid) if b"kb.sparql.workers" in command_line(child)]


def description_children(pid: int) -> list[int]:
    """The children of the forkserver below ``pid``: the processes reading descriptions."""
    return [child for forkserver in descendants(pid) if b"forkserver" in command_line(forkserver)
            for child in descendants(forkserver)]


def assert_bounded_work_dies_with_the_server(server: LiveServer, send_work) -> None:
    """Start ``send_work()`` (a request whose work runs in a bounded child; it may fail
    once the server is gone) in a thread, SIGKILL the server once the child is working,
    as the OOM killer would, and assert that the child and the forkserver end with it."""
    import signal
    import threading

    work = threading.Thread(target=send_work)
    work.start()
    deadline = time.monotonic() + 20
    while not description_children(server.pid) and time.monotonic() < deadline:
        time.sleep(0.02)
    assert description_children(server.pid), "the work never reached a child process"
    working = description_children(server.pid) + descendants(server.pid)  # and the forkserver
    server.process.send_signal(signal.SIGKILL)
    server.process.wait()
    deadline = time.monotonic() + 10
    while any(alive(pid) for pid in working) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not any(alive(pid) for pid in working), "a child process outlived the killed server"
    work.join()


def wait_until_settled(pid: int, *, busy: float = 0.1, timeout: float = 60.0) -> None:
    """Wait until ``pid`` and its descendants (query workers, the forkserver) use less than
    ``busy`` of one core over half a second: what a server does once when it starts (numba's
    kernels loaded, workers importing) is over, and what is measured next is its steady state."""
    def cpu_seconds() -> float:
        total = 0
        for process in (pid, *descendants(pid)):
            try:
                fields = Path(f"/proc/{process}/stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            total += int(fields[11]) + int(fields[12])
        return total / os.sysconf("SC_CLK_TCK")

    deadline = time.monotonic() + timeout
    last = cpu_seconds()
    while time.monotonic() < deadline:
        time.sleep(0.5)
        now = cpu_seconds()
        if now - last < busy * 0.5:
            return
        last = now


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def rss_mib(pid: int) -> float:
    """Resident memory of ``pid`` in MiB (0 if it is gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def seed_demo_data(data_dir: Path) -> tuple[str, str]:
    """Store the demo environment and robot in ``data_dir``, make their maps and a write
    token; return the token and the URL path of the localization map's PGM download."""
    from kb.knowledge import KnowledgeBase
    from kb.service.demo import DEMO_ENVIRONMENT, DEMO_ROBOT, seed_demo
    from kb.service.requests import MapRequest, map_service
    from kb.settings import Settings

    knowledge_base = KnowledgeBase(Settings.load({"data": str(data_dir)}, environ={}))
    try:
        seed_demo(knowledge_base)
        answer = map_service(knowledge_base).request(MapRequest(environment=DEMO_ENVIRONMENT, robot=DEMO_ROBOT))
        token = knowledge_base.tokens.create("tester")
    finally:
        knowledge_base.close()
    return token, next(entry["links"]["pgm"] for entry in answer["maps"] if entry["kind"] == "localization")
