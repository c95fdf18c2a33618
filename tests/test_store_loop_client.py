"""The event loop's HTTP client to a remote engine (kb.store.sparql_http._LoopConnections),
against a scripted engine on loopback: what Oxigraph server does not do on its own.

Oxigraph server answers in chunks and keeps connections open; these cases are the other
shapes of HTTP/1.1 an engine (or a proxy in front of one) may answer with: a body by
Content-Length, a body to the connection's end, an idle connection closed by the engine
(the next request on it is sent once more on a new one), and no answer at all (the
query's deadline).
"""

from __future__ import annotations

import asyncio
import socket
import threading
import time

import pytest

from kb.errors import BadInput, QueryTimeout
from kb.sparql.results import negotiate
from kb.store.sparql_http import SparqlHttpStore

TSV = b"?x\n\"one\"\n\"two\"\n"


class ScriptedEngine:
    """Answers each request with the next of ``replies`` (bytes of a whole HTTP answer, a
    list of its pieces sent one by one, or None: read the request and never answer), then closes the connection if the
    reply says ``close_after``; counts the connections it accepted."""

    def __init__(self, replies):
        self.replies = list(replies)
        self.connections = 0
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.url = f"http://127.0.0.1:{self.listener.getsockname()[1]}/query"
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self):
        while self.replies:
            try:
                connection, _ = self.listener.accept()
            except OSError:
                return
            self.connections += 1
            threading.Thread(target=self._answer, args=(connection,), daemon=True).start()

    def _answer(self, connection):
        reader = connection.makefile("rb")
        with connection:
            while self.replies:
                head = b""
                while not head.endswith(b"\r\n\r\n"):
                    byte = reader.read(1)
                    if not byte:
                        return
                    head += byte
                length = next((int(line.split(b":")[1]) for line in head.split(b"\r\n")
                               if line.lower().startswith(b"content-length:")), 0)
                reader.read(length)
                reply, close_after = self.replies.pop(0)
                if reply is None:
                    threading.Event().wait(5)
                    return
                try:
                    for piece in (reply if isinstance(reply, list) else [reply]):
                        connection.sendall(piece)
                        if isinstance(reply, list):
                            time.sleep(0.01)  # a piece at a time: the client parses what it has
                except (BrokenPipeError, ConnectionResetError):  # the client hung up mid-answer
                    return
                if close_after:
                    return

    def close(self):
        self.replies.clear()
        self.listener.close()


def _answer(body: bytes, *, length: bool = True, close: bool = False) -> bytes:
    headers = b"HTTP/1.1 200 OK\r\nServer: Oxigraph/0.5\r\nContent-Type: text/tab-separated-values\r\n"
    if length:
        headers += b"Content-Length: %d\r\n" % len(body)
    if close:
        headers += b"Connection: close\r\n"
    return headers + b"\r\n" + body


_TRUE = b'{"head":{},"boolean":true}'
ASK = (b"HTTP/1.1 200 OK\r\nServer: Oxigraph/0.5\r\nContent-Type: application/sparql-results+json\r\n"
       b"Content-Length: %d\r\n\r\n%s" % (len(_TRUE), _TRUE))


def _query(store, time_limit: float = 5.0):
    return store.answer_async("SELECT ?x WHERE { ?s ?p ?x }", formats=negotiate("text/csv"),
                              row_limit=10, time_limit=time_limit)


@pytest.fixture
def engine_with(request):
    engines = []

    def start(replies):
        engine = ScriptedEngine(replies)
        engines.append(engine)
        return engine
    yield start
    for engine in engines:
        engine.close()


def test_a_connection_the_engine_closed_while_idle_is_replaced_and_the_query_answered(engine_with):
    # The engine-detection ASK (a thread's connection), then two queries on the loop: the
    # engine closes the first loop connection after its answer, without saying so.
    engine = engine_with([(ASK, False), (_answer(TSV), True), (_answer(TSV), False)])
    store = SparqlHttpStore(engine.url)

    async def two_queries():
        try:
            return [await _query(store), await _query(store)]
        finally:
            store.close()  # on the loop: its connections are closed on it

    first, second = asyncio.run(two_queries())
    assert first.body == second.body == b"x\r\none\r\ntwo\r\n"
    assert engine.connections == 3  # the ASK's, then a loop connection, then its replacement


def test_an_answer_to_the_connections_end_is_read_whole(engine_with):
    engine = engine_with([(ASK, False), (_answer(TSV, length=False, close=True), True)])
    store = SparqlHttpStore(engine.url)

    async def one_query():
        try:
            return await _query(store)
        finally:
            store.close()

    assert asyncio.run(one_query()).body == b"x\r\none\r\ntwo\r\n"


def test_an_engine_that_never_answers_is_a_timeout_at_the_querys_limit(engine_with):
    engine = engine_with([(ASK, False), (None, False)])
    store = SparqlHttpStore(engine.url)

    async def timed():
        loop = asyncio.get_running_loop()
        started = loop.time()
        try:
            with pytest.raises(QueryTimeout) as raised:
                await _query(store, time_limit=0.5)
            return raised.value, loop.time() - started
        finally:
            store.close()

    error, elapsed = asyncio.run(timed())
    assert error.code == "query_timeout" and 0.4 < elapsed < 3


def _chunked(body: bytes, size: int, trailer: bytes = b"") -> list[bytes]:
    """An answer in chunks of ``size`` bytes, cut into pieces that end anywhere (inside a
    size line, a chunk, the last chunk's CRLF)."""
    head = (b"HTTP/1.1 100 Continue\r\n\r\n"
            b"HTTP/1.1 200 OK\r\nContent-Type: text/tab-separated-values\r\nTransfer-Encoding: chunked\r\n\r\n")
    chunks = b"".join(b"%x\r\n%s\r\n" % (len(body[at:at + size]), body[at:at + size])
                      for at in range(0, len(body), size))
    whole = head + chunks + b"0\r\n" + trailer + b"\r\n"
    return [whole[at:at + 7] for at in range(0, len(whole), 7)]


def test_a_chunked_answer_in_pieces_after_a_continue_and_with_a_trailer_is_read_whole(engine_with):
    engine = engine_with([(ASK, False), (_chunked(TSV, 5, b"X-Checksum: 1\r\nX-Rows: 2\r\n"), False),
                          (_chunked(TSV, 64), False)])
    store = SparqlHttpStore(engine.url)

    async def two_queries():
        try:
            return [await _query(store), await _query(store)]
        finally:
            store.close()

    first, second = asyncio.run(two_queries())
    assert first.body == second.body == b"x\r\none\r\ntwo\r\n"
    assert engine.connections == 2  # the second on the first's kept connection


def test_a_chunked_answer_past_the_row_limit_is_refused_while_it_arrives(engine_with):
    rows = b"?x\n" + b"".join(b'"%d"\n' % number for number in range(50))
    engine = engine_with([(ASK, False), (_chunked(rows, 16), False)])
    store = SparqlHttpStore(engine.url)

    async def one_query():
        try:
            return await _query(store)  # a row limit of 10
        finally:
            store.close()

    with pytest.raises(BadInput) as raised:
        asyncio.run(one_query())
    assert raised.value.code == "too_many_rows"
