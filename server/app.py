"""The Flask application factory."""

from __future__ import annotations

import atexit
import codecs
import time
from collections.abc import Mapping
from typing import Any

from flask import Flask, Request, current_app, g, jsonify, request
from werkzeug.datastructures import ImmutableMultiDict
from werkzeug.utils import cached_property

import kb
from kb.errors import BadInput, Forbidden, Unauthorized
from kb.knowledge import KnowledgeBase
from kb.service.descriptions import description_runner
from kb.service.requests import map_service
from kb.settings import Settings
from kb.sparql.admission import QUERY_CLIENT
from server.errors import register_error_handlers

_EXTENSION = "roboearth"


def init_knowledge_base(app: Flask, knowledge_base: KnowledgeBase) -> None:
    """Attach ``knowledge_base`` to ``app``; views reach it with :func:`current_kb`."""
    app.extensions[_EXTENSION] = knowledge_base


def current_kb() -> KnowledgeBase:
    """The knowledge base of the application handling the current request."""
    return current_app.extensions[_EXTENSION]


def client_name(knowledge_base: KnowledgeBase, authorization: str | None, address: str | None) -> str:
    """Who sends a request, for the per-client share of public queries: by write token
    when it carries a valid one, else by address. An invalid token names nobody, or a
    client could be a new one with every request."""
    if authorization:
        try:
            return "token:" + knowledge_base.tokens.authenticate(authorization)
        except (Unauthorized, Forbidden):
            pass
    return f"address:{address}"


class ServiceRequest(Request):
    """Flask's request, with its URL parameters read faster, and a query string that is
    not UTF-8 refused as the caller's error (werkzeug raises UnicodeDecodeError: a 500).

    A query text in a URL is mostly percent-escapes, which :func:`urllib.parse.unquote`
    decodes one by one in Python: 18 us for ``benchmarks/sparql.py``'s short SELECT, of
    the 52 us reading its whole request took.
    """

    @cached_property
    def args(self) -> ImmutableMultiDict:
        """The parameters werkzeug reads, decoded by :func:`url_parameters` where it can;
        else werkzeug's own."""
        fields = url_parameters(self.query_string)
        if fields is not None:
            return self.parameter_storage_class(fields)
        try:
            return super().args
        except UnicodeDecodeError as error:
            raise BadInput(f"the URL's query string is not valid UTF-8: {error}",
                           code="bad_encoding") from None


def url_parameters(query_string: bytes) -> list[tuple[str, str]] | None:
    """The parameters of a URL's query string as werkzeug reads them (``parse_qsl``:
    fields split at ``&``, ``+`` a space, percent-escapes decoded as UTF-8), decoded in C;
    ``None`` where that does not apply (a byte that is not ASCII, a ``%`` that escapes
    nothing, escapes that do not spell UTF-8): werkzeug's reading decides then."""
    try:
        return [(_unescaped(name), _unescaped(value))
                for name, _, value in (field.partition("=")
                                       for field in query_string.decode("ascii").split("&") if field)]
    except ValueError:  # UnicodeDecodeError included
        return None


def _unescaped(text: str) -> str:
    """``text`` with ``+`` as a space and its ``%XX`` escapes decoded as UTF-8.

    Raises
    ------
    ValueError
        A ``%`` not followed by two hex digits, or escapes that do not spell UTF-8.
    """
    text = text.replace("+", " ")
    if "%" not in text:
        return text
    # Each %XX as \xXX, every other backslash doubled: the C escape decoder then turns the
    # escapes, and only them, into bytes (and refuses a \x without two hex digits).
    escaped = text.replace("\\", "\\\\").replace("%", "\\x").encode("ascii")
    return codecs.escape_decode(escaped)[0].decode("utf-8")


def create_app(config: Mapping[str, Any] | None = None) -> Flask:
    """Build the application: defaults, then ``ROBOEARTH_*`` variables, then ``config``.

    ``config`` may hold setting names (see :mod:`kb.settings`), Flask's own keys
    (upper case), and ``KNOWLEDGE_BASE``: a ready :class:`KnowledgeBase` to serve
    (tests pass an in-memory one).
    """
    config = dict(config or {})
    ready = config.pop("KNOWLEDGE_BASE", None)
    flask_keys = {key: value for key, value in config.items() if key.isupper()}
    setting_values = {key: value for key, value in config.items() if not key.isupper()}

    app = Flask(__name__)
    app.request_class = ServiceRequest
    app.config.update(flask_keys)
    knowledge_base = ready if ready is not None else KnowledgeBase(Settings.load(setting_values))
    if ready is None:
        # A knowledge base made here is this process's to close: flush the store and end
        # the query workers when the server exits (uvicorn's, `roboearth serve`).
        atexit.register(knowledge_base.close)
        # Uploaded descriptions are read in children of a forkserver: start it now, so that
        # the first upload does not wait for its imports.
        knowledge_base.component(description_runner).warm()
        # And the first map it makes should not wait for the kernels maps are made with.
        map_service(knowledge_base).warm()
    # Werkzeug refuses bodies over this before a view reads them (answered as 413). Flask's
    # own defaults hold the key (as None), so setdefault would leave every body unbounded.
    if "MAX_CONTENT_LENGTH" not in flask_keys:
        app.config["MAX_CONTENT_LENGTH"] = knowledge_base.settings.max_upload_bytes + 64 * 1024
    init_knowledge_base(app, knowledge_base)
    if ready is None:
        from kb.service.background import background_work

        # Remaking maps, webhook deliveries and expiry run in this process's threads
        # (ROBOEARTH_BACKGROUND_WORKERS=0 for none); they take their work from the store.
        # A ready knowledge base (a test's) starts them itself when it wants them.
        background_work(knowledge_base).start()  # knowledge_base.close() stops them

    from server.api import api
    from server.sparql import sparql
    from server.ui import ui

    app.register_blueprint(api)
    app.register_blueprint(sparql)
    app.register_blueprint(ui)
    register_error_handlers(app)

    @app.before_request
    def name_the_client():
        g.started = time.perf_counter()
        # Public queries are shared out per client (kb.sparql.admission).
        QUERY_CLIENT.set(client_name(current_kb(), request.headers.get("Authorization"),
                                     request.remote_addr))

    @app.after_request
    def server_timing(response):
        # The application's own time (W3C Server-Timing), until the answer starts: what a
        # client's clock adds (connection, queueing in the server) is not in it.
        started = g.get("started")
        if started is not None:
            response.headers["Server-Timing"] = f"app;dur={1000 * (time.perf_counter() - started):.2f}"
        return response

    @app.get("/openapi.json")
    def openapi():
        from server.openapi import openapi_document

        return jsonify(openapi_document())

    @app.get("/healthz")
    def healthz():
        # A probe that touches the store but stays O(1): counting graphs grew with the data.
        current_kb().store.query("ASK { GRAPH ?g { ?s ?p ?o } }")
        return jsonify({"status": "ok", "version": kb.__version__})

    return app
