"""SPARQL servers started on loopback for the tests: Oxigraph server and Virtuoso.

Each is started once per test session (the ``engine_servers`` fixture in conftest.py) in
a temporary folder and stopped at the end. Where an engine is not installed the tests
that need it skip with the reason, except under ``ROBOEARTH_REQUIRE_SHARED=1`` (CI:
`.ci/run` installs both), where they fail (conftest's ``required``).
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import time
import urllib.error
import urllib.request
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from tests.live_server import free_port

#: Seconds the engines themselves give a query (the service's own limit may be shorter).
ENGINE_TIME_LIMIT = 5


@dataclass
class Engine:
    name: str
    query_url: str
    update_url: str
    process: subprocess.Popen


def oxigraph_binary() -> str | None:
    beside = Path(sys.executable).parent / "oxigraph"
    return str(beside) if beside.exists() else shutil.which("oxigraph")


def missing(name: str) -> str | None:
    """Why engine ``name`` cannot be started here, or ``None``."""
    if name == "oxigraph-server" and oxigraph_binary() is None:
        return "the oxigraph server is not installed (pip install oxigraph)"
    if name == "virtuoso" and not (shutil.which("virtuoso-t") and shutil.which("isql-vt")):
        return "Virtuoso is not installed (apt-get install virtuoso-opensource)"
    return None


def _wait_for(url: str, process: subprocess.Popen, log: Path, seconds: float = 60.0) -> None:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise RuntimeError(f"{process.args[0]} exited at start: {log.read_text(errors='replace')[-2000:]}")
        try:
            with urllib.request.urlopen(url + "?query=ASK%7B%7D", timeout=2):
                return
        except (urllib.error.URLError, OSError):
            time.sleep(0.1)
    raise RuntimeError(f"{url} did not answer within {seconds} s")


@contextmanager
def oxigraph_server(folder: Path, *, location: Path | None = None):
    """``oxigraph serve`` on a free loopback port over ``location`` (a new store in ``folder``)."""
    port = free_port()
    location = location or folder / "oxigraph"
    log = folder / "oxigraph.log"
    command = [oxigraph_binary(), "serve", "--location", str(location), "--bind", f"127.0.0.1:{port}",
               "--timeout-s", str(ENGINE_TIME_LIMIT)]
    with log.open("wb") as output:
        process = subprocess.Popen(command, stdout=output, stderr=subprocess.STDOUT)
    try:
        base = f"http://127.0.0.1:{port}"
        _wait_for(base + "/query", process, log)
        yield Engine("oxigraph-server", base + "/query", base + "/update", process)
    finally:
        _stop(process)


VIRTUOSO_INI = """\
[Database]
DatabaseFile = {folder}/virtuoso.db
ErrorLogFile = {folder}/virtuoso.log
LockFile = {folder}/virtuoso.lck
TransactionFile = {folder}/virtuoso.trx
xa_persistent_file = {folder}/virtuoso.pxa
[TempDatabase]
DatabaseFile = {folder}/virtuoso-temp.db
TransactionFile = {folder}/virtuoso-temp.trx
[Parameters]
ServerPort = 127.0.0.1:{sql_port}
DisableUnixSocket = 1
NumberOfBuffers = 20000
MaxDirtyBuffers = 12000
DirsAllowed = .
[HTTPServer]
ServerPort = 127.0.0.1:{http_port}
ServerRoot = {folder}
ServerThreads = 10
MaxKeepAlives = 10
KeepAliveTimeout = 10
[SPARQL]
ResultSetMaxRows = 1000000
MaxQueryExecutionTime = {time_limit}
"""

#: What the service needs of a new Virtuoso database: updates through /sparql, and the
#: graphs a fresh database fills for itself emptied (so the union holds only our data and
#: Virtuoso's schema graph virtrdf#, which the store hides).
VIRTUOSO_SETUP = ('GRANT SPARQL_UPDATE TO "SPARQL"; '
                  "DB.DBA.RDF_DEFAULT_USER_PERMS_SET ('nobody', 7); "
                  "SPARQL CLEAR GRAPH <http://www.w3.org/ns/ldp#>; "
                  "SPARQL CLEAR GRAPH <http://localuriqaserver/sparql>;")


@contextmanager
def virtuoso(folder: Path):
    """``virtuoso-t`` in the foreground with a new database in ``folder``, on loopback."""
    folder.mkdir(parents=True, exist_ok=True)
    sql_port, http_port = free_port(), free_port()
    (folder / "virtuoso.ini").write_text(VIRTUOSO_INI.format(
        folder=folder, sql_port=sql_port, http_port=http_port, time_limit=ENGINE_TIME_LIMIT))
    log = folder / "virtuoso.out"
    with log.open("wb") as output:
        process = subprocess.Popen(["virtuoso-t", "-f", "-c", str(folder / "virtuoso.ini")], cwd=folder,
                                   stdout=output, stderr=subprocess.STDOUT)
    try:
        url = f"http://127.0.0.1:{http_port}/sparql"
        _wait_for(url, process, log)
        subprocess.run(["isql-vt", str(sql_port), "dba", "dba", f"exec={VIRTUOSO_SETUP}"], check=True,
                       stdout=subprocess.DEVNULL, timeout=60)
        yield Engine("virtuoso", url, url, process)
    finally:
        _stop(process)


def _stop(process: subprocess.Popen) -> None:
    if process.poll() is None:
        process.terminate()
        try:
            process.wait(10)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


def clear(store) -> None:
    """Drop every graph the store knows, its generation graph included (between tests)."""
    from kb.store.sparql_http import SERVICE_GRAPH

    for graph in store.graph_names() + [SERVICE_GRAPH]:
        store.drop_graph(graph)
