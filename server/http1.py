"""HTTP/1.1 for the production server: uvicorn's httptools protocol, with the bounds it lacks.

uvicorn (``--http server.http1:BoundedHttpToolsProtocol``) reads a request's head into
memory for as long as it keeps coming and waits for it for as long as the client likes: a
client sending endless header lines grew the server by 200 MiB in a few seconds, and one
sending a byte every few seconds holds its connection forever. Here a request's head
(request line and headers) is at most ``http_head_limit`` bytes (431, then the connection
is closed) and must arrive within ``http_head_timeout`` seconds of the connection opening
or the request's first byte (408, then closed). Bytes are counted as they are handed to
the parser while the head is incomplete: at most one read (256 KiB) more than the limit is
ever held.

A body must arrive within ``http_body_timeout`` seconds of the head's end plus one second
for every ``http_body_min_rate`` bytes received (Apache's ``mod_reqtimeout`` rule; 408,
then closed): a client that trickles an upload is cut off, and :mod:`server.asgi` reads a
body whole before a thread takes the request, so meanwhile it holds none.

uvicorn also writes a response's head and its body with two ``send`` calls: two segments,
and on loopback two wake-ups of the client, which reads the head and then waits for the
body. A head whose ``Content-Length`` is known is held here until the body's first write
and goes out with it (:class:`_HeadWithBody`): for ``benchmarks/sparql.py``'s short
queries, one system call and one wake-up of the client fewer per answer.
"""

from __future__ import annotations

import asyncio
import functools

from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

from kb.settings import Settings


@functools.cache
def _bounds() -> tuple[int, float, float, int]:
    settings = Settings.load()
    return (settings.http_head_limit, settings.http_head_timeout,
            settings.http_body_timeout, settings.http_body_min_rate)


class BoundedHttpToolsProtocol(HttpToolsProtocol):
    """:class:`HttpToolsProtocol` whose requests' heads are bounded in size and time."""

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._head_limit, self._head_timeout, self._body_timeout, self._body_min_rate = _bounds()
        self._in_head = True  # until the parser has read the whole head
        self._head_bytes = 0
        self._head_timer: asyncio.TimerHandle | None = None
        self._head_deadline = 0.0
        self._in_body = False  # from the head's end until the message's
        self._body_began = 0.0
        self._body_bytes = 0
        self._body_timer: asyncio.TimerHandle | None = None
        self._start_head_clock()

    def connection_lost(self, exc: Exception | None) -> None:
        self._stop_head_clock()
        self._stop_body_clock()
        super().connection_lost(exc)

    def data_received(self, data: bytes) -> None:
        super().data_received(data)
        if self._in_head:
            if not self.transport.is_closing():
                self._head_bytes += len(data)
                if self._head_bytes > self._head_limit:
                    self._refuse(431, b"Request Header Fields Too Large",
                                 f"the request's head is over {self._head_limit} bytes")
        elif self._in_body and self._body_timer is None and not self.transport.is_closing():
            # Started only for a body still to come, in the read that ended the head: a
            # request whose whole message came in one read (every GET) costs no clock.
            self._body_began = self.loop.time()
            self._body_timer = self.loop.call_at(self._body_deadline(), self._body_too_slow)

    def on_body(self, body: bytes) -> None:
        self._body_bytes += len(body)
        super().on_body(body)

    def on_message_complete(self) -> None:
        self._in_body = False
        self._stop_body_clock()
        super().on_message_complete()

    def on_message_begin(self) -> None:
        super().on_message_begin()
        self._in_head = True
        self._head_bytes = 0
        self._start_head_clock()

    def on_headers_complete(self) -> None:
        self._in_head = False  # the head clock's timer, if it fires, finds nothing to do
        self._in_body = True
        self._body_bytes = 0
        super().on_headers_complete()
        # Not for an upgrade (no new cycle), nor for HEAD: uvicorn writes no body for it.
        if self.cycle is not None and self.cycle.scope is self.scope and self.scope["method"] != "HEAD":
            self.cycle.transport = _HeadWithBody(self.transport, self.cycle)

    def _start_head_clock(self) -> None:
        # One timer a connection, not one a request: it is moved on when it fires before
        # the head's deadline (a later request's), and dropped when no head is awaited.
        self._head_deadline = self.loop.time() + self._head_timeout
        if self._head_timer is None:
            self._head_timer = self.loop.call_at(self._head_deadline, self._head_too_slow)

    def _stop_head_clock(self) -> None:
        if self._head_timer is not None:
            self._head_timer.cancel()
            self._head_timer = None

    def _head_too_slow(self) -> None:
        self._head_timer = None
        if not self._in_head or self.transport.is_closing():
            return
        if self.loop.time() < self._head_deadline:  # a later request's head: its own time
            self._head_timer = self.loop.call_at(self._head_deadline, self._head_too_slow)
        else:
            self._refuse(408, b"Request Timeout",
                         f"the request's head did not arrive within {self._head_timeout:g} s")

    def _body_deadline(self) -> float:
        """When the body must be whole by, at the bytes received so far."""
        return self._body_began + self._body_timeout + self._body_bytes / self._body_min_rate

    def _stop_body_clock(self) -> None:
        if self._body_timer is not None:
            self._body_timer.cancel()
            self._body_timer = None

    def _body_too_slow(self) -> None:
        self._body_timer = None
        if not self._in_body or self.transport.is_closing():
            return
        deadline = self._body_deadline()
        if self.loop.time() < deadline:  # it kept coming: more time
            self._body_timer = self.loop.call_at(deadline, self._body_too_slow)
            return
        message = (f"the request's body came slower than {self._body_min_rate} bytes/s after "
                   f"its first {self._body_timeout:g} s")
        if self.cycle is not None and self.cycle.response_started:
            self.transport.close()  # an answer is on its way: it cannot be replaced
        else:
            self._refuse(408, b"Request Timeout", message)

    def _refuse(self, status: int, reason: bytes, message: str) -> None:
        self._stop_head_clock()
        body = message.encode("ascii")
        self.transport.write(b"HTTP/1.1 %d %s\r\ncontent-type: text/plain; charset=utf-8\r\n"
                             b"content-length: %d\r\nconnection: close\r\n\r\n%s"
                             % (status, reason, len(body), body))
        self.transport.close()


#: Up to this size a held head and the body's first write are joined into one buffer;
#: past it they are handed over as two (one ``writev`` under uvloop), not copied.
_JOINED = 64 * 1024


class _HeadWithBody:
    """A response cycle's view of the connection's transport: the head of a response with
    a ``Content-Length`` (uvicorn's first write once the response has started, with
    ``chunked_encoding`` False) waits for the next write or for the connection's close
    and goes out with it. A chunked response (a stream, whose body may come much later)
    and anything written before the response starts (``100 Continue``) pass at once."""

    __slots__ = ("_transport", "_cycle", "_head", "_head_seen")

    def __init__(self, transport: asyncio.Transport, cycle) -> None:
        self._transport = transport
        self._cycle = cycle
        self._head: bytes | None = None
        self._head_seen = False

    def write(self, data: bytes) -> None:
        head = self._head
        if head is not None:
            self._head = None
            if len(head) + len(data) <= _JOINED:
                self._transport.write(b"".join((head, data)))
            else:
                self._transport.writelines((head, data))
        elif (not self._head_seen and self._cycle.response_started
              and self._cycle.chunked_encoding is False):
            self._head_seen = True
            self._head = data
        else:
            self._transport.write(data)

    def close(self) -> None:
        self._flush()
        self._transport.close()

    def _flush(self) -> None:
        if self._head is not None:
            head, self._head = self._head, None
            self._transport.write(head)

    def __getattr__(self, name: str):  # is_closing, get_extra_info, ...
        return getattr(self._transport, name)
