"""The production server bounds every request's head (server.http1): its size and the time
it may take to arrive. Each attack is sent for real to uvicorn serving server.asgi on
loopback, and the server must answer others meanwhile, its memory flat.
"""

from __future__ import annotations

import json
import socket
import threading
import time
import urllib.request

import pytest

from tests.live_server import rss_mib, running_server, wait_until_settled

HEAD_LIMIT = 16 * 1024
HEAD_TIMEOUT = 1.5


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    root = tmp_path_factory.mktemp("heads")
    environment = {"ROBOEARTH_HTTP_HEAD_LIMIT": str(HEAD_LIMIT),
                   "ROBOEARTH_HTTP_HEAD_TIMEOUT": str(HEAD_TIMEOUT)}
    with running_server(root / "data", root / "server.log", environment=environment,
                        production=True) as live:
        host, port = live.url.removeprefix("http://").rsplit(":", 1)
        live.address = (host, int(port))
        # What a new server loads in the background (numba's map kernels, the forkserver:
        # some 50 MiB) is in before a test takes its memory as the baseline.
        wait_until_settled(live.pid)
        yield live


def _healthz(server) -> float:
    started = time.monotonic()
    with urllib.request.urlopen(server.url + "/healthz", timeout=10) as response:
        assert response.status == 200
    return time.monotonic() - started


def _answer(connection: socket.socket, timeout: float = 10) -> bytes:
    """Everything the server sends until it closes the connection."""
    connection.settimeout(timeout)
    received = b""
    try:
        while chunk := connection.recv(65536):
            received += chunk
    except (ConnectionResetError, BrokenPipeError):
        pass
    return received


def _responses(connection: socket.socket, count: int) -> list[bytes]:
    """The next ``count`` answers on a kept connection (each by its Content-Length)."""
    connection.settimeout(10)
    received, answers = b"", []
    while len(answers) < count:
        end = received.find(b"\r\n\r\n")
        if end >= 0:
            length = next(int(line.split(b":")[1]) for line in received[:end].split(b"\r\n")
                          if line.lower().startswith(b"content-length:"))
            if len(received) >= end + 4 + length:
                answers.append(received[:end + 4 + length])
                received = received[end + 4 + length:]
                continue
        chunk = connection.recv(65536)
        assert chunk, received
        received += chunk
    return answers


def _flood(server, piece: bytes, start: bytes = b"GET /healthz HTTP/1.1\r\nHost: x\r\n") -> tuple[bytes, int]:
    """Send ``start``, then ``piece`` over and over (up to 64 MiB) until the server stops
    taking it; its answer, and how much was sent."""
    connection = socket.create_connection(server.address)
    sent = 0
    try:
        connection.sendall(start)
        connection.settimeout(10)
        while sent < 64 * 2**20:
            connection.sendall(piece)
            sent += len(piece)
    except (BrokenPipeError, ConnectionResetError, TimeoutError):
        pass
    try:
        return _answer(connection), sent
    finally:
        connection.close()


@pytest.mark.parametrize("piece", [b"X-Padding: " + b"a" * 1000 + b"\r\n",  # endless header lines
                                   b"a" * 4096],                            # one endless value
                         ids=["header lines", "one header"])
def test_an_endless_head_is_refused_with_431_and_memory_stays_flat(server, piece):
    before = rss_mib(server.pid)
    meanwhile: list[float] = []
    done = threading.Event()

    def probe():
        while not done.is_set():
            meanwhile.append(_healthz(server))
            time.sleep(0.05)

    prober = threading.Thread(target=probe)
    prober.start()
    try:
        answer, sent = _flood(server, piece, b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Long: "
                              if piece.startswith(b"a") else b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
    finally:
        done.set()
        prober.join()
    assert answer.startswith(b"HTTP/1.1 431 "), answer[:200]
    assert b"over 16384 bytes" in answer
    assert sent < 8 * 2**20  # the server stopped reading long before the 64 MiB
    assert rss_mib(server.pid) - before < 30
    assert meanwhile and max(meanwhile) < 2


def test_a_head_sent_a_byte_at_a_time_is_cut_off_with_408(server):
    connection = socket.create_connection(server.address)
    started = time.monotonic()
    meanwhile = []
    try:
        for byte in b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Slow: " + b"s" * 100:
            try:
                connection.sendall(bytes([byte]))
            except (BrokenPipeError, ConnectionResetError):
                break
            meanwhile.append(_healthz(server))
            time.sleep(0.1)
            if time.monotonic() - started > HEAD_TIMEOUT + 5:
                break
        answer = _answer(connection)
    finally:
        connection.close()
    elapsed = time.monotonic() - started
    assert answer.startswith(b"HTTP/1.1 408 "), answer[:200]
    assert HEAD_TIMEOUT - 0.2 < elapsed < HEAD_TIMEOUT + 3
    assert max(meanwhile) < 2  # others were answered all along


def test_a_connection_that_sends_nothing_is_closed_after_the_head_timeout(server):
    with socket.create_connection(server.address) as connection:
        started = time.monotonic()
        answer = _answer(connection)
        assert answer.startswith(b"HTTP/1.1 408 ")
        assert HEAD_TIMEOUT - 0.2 < time.monotonic() - started < HEAD_TIMEOUT + 3


def test_heads_under_the_limit_bodies_of_any_size_and_pipelined_requests_are_served(server):
    # A head just under the limit; then a body far over it (the body is not the head);
    # then two requests in one write on a kept connection, the second past the first's
    # head timeout (each request's head has its own clock).
    padding = b"X-Padding: " + b"p" * (HEAD_LIMIT - 200) + b"\r\n"
    body = b"query=" + b"ASK%7B%7D" + b"&x=" + b"b" * (4 * HEAD_LIMIT)
    with socket.create_connection(server.address) as connection:
        connection.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n" + padding + b"\r\n")
        (answer,) = _responses(connection, 1)
        assert answer.startswith(b"HTTP/1.1 200 "), answer[:300]
        connection.sendall(b"POST /sparql HTTP/1.1\r\nHost: x\r\nAccept: text/csv\r\n"
                           b"Content-Type: application/x-www-form-urlencoded\r\n"
                           b"Content-Length: %d\r\n\r\n%s" % (len(body), body))
        (answer,) = _responses(connection, 1)
        assert answer.startswith(b"HTTP/1.1 200 ") and answer.endswith(b"true"), answer[:300]
        time.sleep(HEAD_TIMEOUT + 0.5)  # idle, between requests: the keep-alive's time, not the head's
        connection.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\nGET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        assert all(answer.startswith(b"HTTP/1.1 200 ") for answer in _responses(connection, 2))


# -- a response's head goes out with its body (server.http1._HeadWithBody) ----------------

def _writes(pid: int) -> int:
    """How many write system calls ``pid`` has made (``/proc/PID/io``: write, writev ...)."""
    with open(f"/proc/{pid}/io") as io:
        return next(int(line.split()[1]) for line in io if line.startswith("syscw:"))


def test_an_answer_is_written_to_its_client_in_one_system_call(server):
    # uvicorn alone writes the head and the body in two. A short query costs the server's
    # process two writes: the job to its query worker, and the whole answer to the client.
    query = b"GET /sparql?query=ASK%7B%7D HTTP/1.1\r\nHost: x\r\nAccept: text/csv\r\n\r\n"
    with socket.create_connection(server.address) as connection:
        for _ in range(5):  # the query workers started
            connection.sendall(query)
            _responses(connection, 1)
        wait_until_settled(server.pid)
        before = _writes(server.pid)
        for _ in range(50):
            connection.sendall(query)
            (answer,) = _responses(connection, 1)
            assert answer.startswith(b"HTTP/1.1 200 ") and answer.endswith(b"true"), answer[:300]
        assert (_writes(server.pid) - before) / 50 < 2.5


def test_large_answers_head_requests_and_chunked_streams_are_whole(server):
    rows = 5000  # a JSON answer of some 200 KB: the head and the body are handed over apart
    values = "%20".join(str(number) for number in range(rows))
    with socket.create_connection(server.address) as connection:
        connection.sendall(b"GET /sparql?query=SELECT%20%3Fi%20%7BVALUES%20%3Fi%20%7B" + values.encode()
                           + b"%7D%7D HTTP/1.1\r\nHost: x\r\nAccept: application/sparql-results+json\r\n\r\n")
        (answer,) = _responses(connection, 1)
        head, body = answer.split(b"\r\n\r\n", 1)
        assert head.startswith(b"HTTP/1.1 200 ") and len(body) > 64 * 1024
        assert len(json.loads(body)["results"]["bindings"]) == rows
        # A HEAD's answer is a head alone, and the connection goes on.
        connection.sendall(b"HEAD /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        received = b""
        while b"\r\n\r\n" not in received:
            received += connection.recv(65536)
        assert received.startswith(b"HTTP/1.1 200 ") and received.endswith(b"\r\n\r\n")
        connection.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        (answer,) = _responses(connection, 1)
        assert answer.startswith(b"HTTP/1.1 200 ")
    # A stream (chunked, no length) has its head sent before any of its body: the event
    # stream of changes answers with its head at once and its events as they come.
    request = urllib.request.Request(server.url + "/api/events", headers={"Accept": "text/event-stream"})
    started = time.monotonic()
    with urllib.request.urlopen(request, timeout=10) as response:
        assert response.status == 200 and response.headers["Content-Type"].startswith("text/event-stream")
        assert time.monotonic() - started < 5
