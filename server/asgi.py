"""The production server's application: ASGI, for uvicorn (README, "Production").

``create_asgi_app()`` wraps the Flask application of :func:`server.app.create_app`:

- SPARQL queries (``GET`` and ``POST`` on ``/sparql``) are answered on the event loop:
  the request is read with the same functions as the Flask view (``server.sparql``; a
  SPARQL client's ``GET`` without building werkzeug's request: its URL parameters by
  :func:`server.app.url_parameters`, which ``ServiceRequest.args`` reads too), the
  query waits for its place and its worker's answer without holding a thread
  (:meth:`kb.knowledge.KnowledgeBase.public_answer_async`), and errors are the same JSON.
  One thread then carries every query in flight: measured on two cores, the threads of a
  WSGI server that each block on a query worker spent more CPU handing the interpreter
  lock to each other than the queries took (``benchmarks/sparql.py``). uvicorn parses
  HTTP on that same loop (httptools), so a request is never handed between threads (under
  granian, HTTP in Rust threads and the application on the Python loop, the same code
  answered a median of 6% fewer queries per second over seven interleaved runs, within
  the noise of the machine it was measured on).
- Everything else (pages, the API, a browser opening a query URL, a body without a
  length or over the upload limit) goes to Flask, in ``web_threads`` threads (a2wsgi),
  once its body has been read whole on the loop (:func:`_read_whole_body`): a client
  that trickles an upload holds no thread (``server.http1`` cuts it off in the end).

On shutdown (ASGI lifespan) the knowledge base is closed: the store flushed, the query
workers ended.

Run it with::

    uvicorn --factory --loop uvloop --http server.http1:BoundedHttpToolsProtocol \
        --no-access-log server.asgi:create_asgi_app

(:mod:`server.http1` bounds the size and the time of every request's head.)
"""

from __future__ import annotations

import asyncio
import functools
import io
import json
import logging
import tempfile
from collections.abc import Mapping
from typing import Any

from a2wsgi import WSGIMiddleware
from werkzeug.datastructures import MultiDict

from kb.errors import PayloadTooLarge, RoboEarthError
from kb.sparql.admission import QUERY_CLIENT
from server.app import ServiceRequest, client_name, create_app, url_parameters
from server.errors import error_headers
from server.sparql import (
    answer_headers,
    browser_asking,
    query_options,
    read_get_query,
    read_query_request,
)

log = logging.getLogger(__name__)

_SPARQL_PATHS = ("/sparql", "/sparql/")


def create_asgi_app(config: Mapping[str, Any] | None = None):
    """The ASGI application; ``config`` as for :func:`server.app.create_app`."""
    flask_app = create_app(config)
    knowledge_base = flask_app.extensions["roboearth"]
    pages = WSGIMiddleware(flask_app, workers=knowledge_base.settings.web_threads)
    body_limit = flask_app.config["MAX_CONTENT_LENGTH"]
    # As many bodies are read at once as Flask has threads for (at most that many uploads
    # held on disk); the others wait their turn, their body clocks running.
    reading_bodies = asyncio.Semaphore(knowledge_base.settings.web_threads)

    async def application(scope, receive, send) -> None:
        if scope["type"] == "lifespan":
            await _lifespan(receive, send, knowledge_base)
        elif (scope["type"] == "http" and scope["path"] in _SPARQL_PATHS
              and scope["method"] in ("GET", "POST")
              and await _answer_query(scope, receive, send, knowledge_base, body_limit)):
            pass
        elif scope["type"] == "http":
            replayed = await _read_whole_body(scope, receive, send, body_limit, reading_bodies)
            if replayed is receive:
                await pages(scope, receive, send)
            elif replayed is not None:
                try:
                    await pages(scope, replayed, send)
                finally:
                    replayed.close()
        else:
            await pages(scope, receive, send)

    return application


async def _lifespan(receive, send, knowledge_base) -> None:
    while True:
        message = await receive()
        if message["type"] == "lifespan.startup":
            await send({"type": "lifespan.startup.complete"})
        elif message["type"] == "lifespan.shutdown":
            await asyncio.get_running_loop().run_in_executor(None, knowledge_base.close)
            await send({"type": "lifespan.shutdown.complete"})
            return


async def _answer_query(scope, receive, send, knowledge_base, body_limit: int) -> bool:
    """Answer one SPARQL request; False, with nothing read or sent, when Flask should
    (a browser asking for the query page, a body of unknown length or over the limit)."""
    headers = _headers(scope)
    if scope["method"] == "POST":
        length = headers.get("content-length", "")
        if not length.isdigit() or int(length) > body_limit:
            return False
        body = await _body(receive, body_limit)
        if body is None:  # the client went away
            return True
    else:
        body = b""
    status, response_headers, payload = 200, [], b""
    try:
        fields = None if scope["method"] == "POST" else url_parameters(scope["query_string"])
        if fields is not None and "text/html" not in headers.get("accept", ""):
            # A GET from a SPARQL client (no browser): read without werkzeug's request.
            parameters = MultiDict(fields)
            text = read_get_query(parameters)
            address = (scope.get("client") or ("", 0))[0]
        else:
            request = ServiceRequest(_environ(scope, headers, body))
            parameters, text = read_query_request(request)
            if request.method == "GET" and browser_asking(request, parameters):
                return False
            address = request.remote_addr
        QUERY_CLIENT.set(client_name(knowledge_base, headers.get("authorization"), address))
        answer = await knowledge_base.public_answer_async(text, accept=headers.get("accept"),
                                                          **query_options(parameters))
        response_headers, payload = _answer_head(answer.media_type), answer.body
    except RoboEarthError as error:
        status, response_headers, payload = _error_answer(error)
    except Exception:
        log.exception("unhandled error")
        status = 500
        response_headers = [(b"content-type", b"application/json")]
        payload = (b'{"error":{"code":"internal_error","message":'
                   b'"internal server error; see the server log"}}\n')
    await _send_whole(send, status, response_headers, payload)
    return True


def _error_answer(error: RoboEarthError) -> tuple[int, list[tuple[bytes, bytes]], bytes]:
    """The status, headers and JSON body that answer ``error``, as the Flask side does."""
    headers = _encoded([("Content-Type", "application/json"), *error_headers(error).items()])
    return error.status, headers, json.dumps(error.to_json(), separators=(",", ":")).encode() + b"\n"


@functools.lru_cache(maxsize=64)
def _answer_head(media_type: str) -> list[tuple[bytes, bytes]]:
    """The headers of a 200 that carries an answer in ``media_type``, encoded once (the
    few media types there are)."""
    return _encoded(answer_headers(media_type))


def _encoded(headers: list[tuple[str, str]]) -> list[tuple[bytes, bytes]]:
    return [(name.lower().encode("latin-1"), value.encode("latin-1")) for name, value in headers]


async def _send_whole(send, status: int, headers: list[tuple[bytes, bytes]], payload: bytes) -> None:
    await send({"type": "http.response.start", "status": status,
                "headers": [*headers, (b"content-length", b"%d" % len(payload))]})
    await send({"type": "http.response.body", "body": payload})


#: A body held for Flask stays in memory up to this size, past it in a temporary file.
_BODY_IN_MEMORY = 1 << 20
#: The size of the pieces a held body is handed to Flask in.
_BODY_PIECE = 1 << 16


async def _read_whole_body(scope, receive, send, limit: int, turns: asyncio.Semaphore):
    """Read the request's body whole on the loop, so that a Flask thread never waits for a
    slow client (``server.http1`` bounds how slow); the ``receive`` that hands it to
    Flask, or ``None`` when it was answered here (413) or the client went away. Bodies
    are read in ``turns`` (what each holds: up to ``limit`` bytes, on disk past 1 MiB).

    A request without a body, or one whose ``Content-Length`` is over ``limit`` (Flask
    refuses it 413 without reading), is passed on as it is."""
    headers = _headers(scope)
    length = headers.get("content-length", "")
    if "transfer-encoding" not in headers and (not length.isdigit() or not 0 < int(length) <= limit):
        return receive
    held = tempfile.SpooledTemporaryFile(max_size=_BODY_IN_MEMORY)
    try:
        async with turns:
            size = await _receive_body(receive, limit, held.write)
    except PayloadTooLarge as error:  # a chunked body (a length over the limit is Flask's)
        held.close()
        status, response_headers, payload = _error_answer(error)
        await _send_whole(send, status, [*response_headers, (b"connection", b"close")], payload)
        return None
    if size is None:  # the client went away
        held.close()
        return None
    held.seek(0)
    return _HeldBody(held, size, receive)


class _HeldBody:
    """An ASGI ``receive`` that gives a body read before, then what the client sends
    (a disconnect). :meth:`close` drops what Flask did not read (its temporary file)."""

    def __init__(self, held, size: int, receive) -> None:
        self._held, self._size, self._receive = held, size, receive

    async def __call__(self):
        if self._held.closed:
            return await self._receive()
        piece = self._held.read(_BODY_PIECE)
        more = self._held.tell() < self._size
        if not more:
            self._held.close()
        return {"type": "http.request", "body": piece, "more_body": more}

    def close(self) -> None:
        self._held.close()


def _headers(scope) -> dict[str, str]:
    """The request's headers by lower-case name (repeated ones joined, as WSGI does)."""
    headers: dict[str, str] = {}
    for name, value in scope["headers"]:
        key, text = name.decode("latin-1").lower(), value.decode("latin-1")
        headers[key] = f"{headers[key]},{text}" if key in headers else text
    return headers


async def _body(receive, limit: int) -> bytes | None:
    """The request body (the server holds it to its Content-Length, checked against
    ``limit`` before); ``None`` if the client disconnected first."""
    chunks: list[bytes] = []
    size = await _receive_body(receive, limit, chunks.append)
    return None if size is None else b"".join(chunks)


async def _receive_body(receive, limit: int, write) -> int | None:
    """Hand the request's body to ``write`` as it arrives; its size, or ``None`` if the
    client disconnected first.

    Raises
    ------
    PayloadTooLarge
        The body grew past ``limit`` bytes.
    """
    size = 0
    while True:
        message = await receive()
        if message["type"] == "http.disconnect":
            return None
        chunk = message.get("body", b"")
        size += len(chunk)
        if size > limit:
            raise PayloadTooLarge(f"the request body is over the upload limit of {limit} bytes")
        write(chunk)
        if not message.get("more_body", False):
            return size


def _environ(scope, headers: dict[str, str], body: bytes) -> dict:
    """The WSGI environ of ``scope`` that werkzeug's ``Request`` reads (no more)."""
    client = scope.get("client") or ("", 0)
    server = scope.get("server") or ("localhost", 80)
    environ = {
        "REQUEST_METHOD": scope["method"],
        "SCRIPT_NAME": scope.get("root_path", ""),
        "PATH_INFO": scope["path"],
        "QUERY_STRING": scope["query_string"].decode("latin-1"),
        "SERVER_NAME": server[0],
        "SERVER_PORT": str(server[1]),
        "SERVER_PROTOCOL": f"HTTP/{scope.get('http_version', '1.1')}",
        "REMOTE_ADDR": client[0],
        "wsgi.url_scheme": scope.get("scheme", "http"),
        "wsgi.input": io.BytesIO(body),
    }
    for name, value in headers.items():
        if name == "content-type":
            environ["CONTENT_TYPE"] = value
        elif name == "content-length":
            environ["CONTENT_LENGTH"] = value
        else:
            environ["HTTP_" + name.upper().replace("-", "_")] = value
    return environ
