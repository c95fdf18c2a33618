"""The production server bounds every request's head (server.http1): its size and the time
it may take to arrive; and a body's pace, read whole before a thread takes the request. Each attack is sent for real to uvicorn serving server.asgi on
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
BODY_TIMEOUT = 2.5
BODY_MIN_RATE = 1000
WEB_THREADS = 4


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    root = tmp_path_factory.mktemp("heads")
    environment = {"ROBOEARTH_HTTP_HEAD_LIMIT": str(HEAD_LIMIT),
                   "ROBOEARTH_HTTP_HEAD_TIMEOUT": str(HEAD_TIMEOUT),
                   "ROBOEARTH_HTTP_BODY_TIMEOUT": str(BODY_TIMEOUT),
                   "ROBOEARTH_HTTP_BODY_MIN_RATE": str(BODY_MIN_RATE),
                   "ROBOEARTH_WEB_THREADS": str(WEB_THREADS)}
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


def _trickled_head(connection: socket.socket, between=lambda: None) -> tuple[bytes, float]:
    """Send a head a byte every 0.1 s (calling ``between`` after each) until the server
    stops taking it or its timeout is well past; its answer, and the seconds from the
    first byte to the answer."""
    started = time.monotonic()
    for byte in b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Slow: " + b"s" * 100:
        try:
            connection.sendall(bytes([byte]))
        except (BrokenPipeError, ConnectionResetError):
            break
        between()
        time.sleep(0.1)
        if time.monotonic() - started > HEAD_TIMEOUT + 5:
            break
    answer = _answer(connection)
    return answer, time.monotonic() - started


def test_a_head_sent_a_byte_at_a_time_is_cut_off_with_408(server):
    connection = socket.create_connection(server.address)
    meanwhile = []
    try:
        answer, elapsed = _trickled_head(connection, lambda: meanwhile.append(_healthz(server)))
    finally:
        connection.close()
    assert answer.startswith(b"HTTP/1.1 408 "), answer[:200]
    assert HEAD_TIMEOUT - 0.2 < elapsed < HEAD_TIMEOUT + 3
    assert max(meanwhile) < 2  # others were answered all along


def test_on_a_kept_connection_each_heads_clock_starts_with_its_first_byte(server):
    # One timer serves a connection's heads: armed for the first request's head, it fires
    # while the second's (begun a second later) trickles in, and waits for that one's own
    # deadline before refusing it.
    connection = socket.create_connection(server.address)
    try:
        connection.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        (answer,) = _responses(connection, 1)
        assert answer.startswith(b"HTTP/1.1 200 ")
        time.sleep(1.0)
        answer, elapsed = _trickled_head(connection)
    finally:
        connection.close()
    assert answer.startswith(b"HTTP/1.1 408 "), answer[:200]
    assert HEAD_TIMEOUT - 0.2 < elapsed < HEAD_TIMEOUT + 3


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


# -- bodies: read whole on the loop, at a bounded pace ------------------------------------

_UPLOAD_HEAD = (b"POST /validate HTTP/1.1\r\nHost: x\r\nContent-Type: multipart/form-data; boundary=XX\r\n"
                b"Content-Length: 100000\r\n\r\n--XX\r\nContent-Disposition: form-data; name=\"description\"; "
                b"filename=\"robot.owl\"\r\n\r\n<rdf:RDF")


def test_trickled_uploads_hold_no_thread_and_are_cut_off_with_408(server):
    # Twice as many uploads as the server has threads for pages, each stalled after its
    # first bytes (the public /validate page reads its body): before, they stopped every
    # page, /healthz and map request until they ended, which they never did.
    stalled = [socket.create_connection(server.address) for _ in range(2 * WEB_THREADS)]
    started = time.monotonic()
    try:
        for connection in stalled:
            connection.sendall(_UPLOAD_HEAD)
        time.sleep(0.3)
        meanwhile = [_healthz(server) for _ in range(5)]
        with urllib.request.urlopen(server.url + "/validate", timeout=10) as page:
            assert page.status == 200
        # Long before the uploads are cut off (a thread held by one would be freed then).
        assert time.monotonic() - started < BODY_TIMEOUT - 0.5 and max(meanwhile) < 0.5
        answers = [_answer(connection) for connection in stalled]
    finally:
        for connection in stalled:
            connection.close()
    assert all(answer.startswith(b"HTTP/1.1 408 ") for answer in answers), answers[0][:300]
    assert b"slower than 1000 bytes/s" in answers[0]
    assert BODY_TIMEOUT - 0.2 < time.monotonic() - started < BODY_TIMEOUT + 5


def test_a_body_that_keeps_its_pace_is_read_whole_however_long_it_takes(server):
    # 4,000 bytes over four seconds, past the body timeout: each second's 1,000 bytes buy
    # a second more, so the upload is read and the page answers it.
    body = _upload_body(3700)
    step = len(body) // 4 + 1
    pieces = [body[index:index + step] for index in range(0, len(body), step)]
    with socket.create_connection(server.address) as connection:
        connection.sendall(b"POST /validate HTTP/1.1\r\nHost: x\r\nContent-Type: multipart/form-data; "
                           b"boundary=XX\r\nContent-Length: %d\r\n\r\n" % len(body))
        for piece in pieces:
            connection.sendall(piece)
            time.sleep(1.0)
        (answer,) = _responses(connection, 1)
    assert answer.startswith(b"HTTP/1.1 200 "), answer[:300]  # the page validated it


def _upload_body(size: int) -> bytes:
    document = (b'<?xml version="1.0"?><rdf:RDF xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#">'
                + b"<!-- " + b"p" * size + b" -->" + b"</rdf:RDF>")
    return (b'--XX\r\nContent-Disposition: form-data; name="description"; filename="robot.owl"\r\n\r\n'
            + document + b"\r\n--XX--\r\n")


def test_a_body_past_a_mebibyte_is_held_in_a_file_and_reaches_flask_whole(server):
    # 3 MB: over what is kept in memory, so it is read into a temporary file first.
    request = urllib.request.Request(server.url + "/validate", data=_upload_body(3_000_000),
                                     headers={"Content-Type": "multipart/form-data; boundary=XX"})
    with urllib.request.urlopen(request, timeout=30) as response:
        assert response.status == 200
        assert b"choose a file" not in response.read()


def test_a_chunked_upload_over_the_limit_is_refused_413_on_the_loop(server):
    limit = 64 * 1024 * 1024  # the default upload limit
    piece = b"%x\r\n%s\r\n" % (1 << 20, b"c" * (1 << 20))
    with socket.create_connection(server.address) as connection:
        connection.sendall(b"POST /validate HTTP/1.1\r\nHost: x\r\nContent-Type: multipart/form-data; "
                           b"boundary=XX\r\nTransfer-Encoding: chunked\r\n\r\n")
        try:
            for _ in range(limit // (1 << 20) + 2):
                connection.sendall(piece)
        except (BrokenPipeError, ConnectionResetError):
            pass
        answer = _answer(connection)
    assert answer.startswith(b"HTTP/1.1 413 "), answer[:300]
    assert b"payload_too_large" in answer or b"upload limit" in answer
