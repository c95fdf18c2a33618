"""The SPARQL endpoint (SPARQL 1.1 Protocol, queries only) and the list of named queries.

This module only reads the protocol's request forms; running, limiting and serialising
the query is :meth:`kb.knowledge.KnowledgeBase.public_answer`'s job. Under the production
server the same requests are answered by ``server.asgi`` on its event loop, with this
module's :func:`read_query_request`, :func:`browser_asking` and :func:`answer_headers`.
"""

from __future__ import annotations

from flask import Blueprint, Response, jsonify, redirect, request, url_for
from werkzeug.datastructures import MultiDict
from werkzeug.wrappers import Request

from kb.errors import BadInput, UnsupportedMediaType
from server.app import current_kb

sparql = Blueprint("sparql", __name__, url_prefix="/sparql")

_FORM = "application/x-www-form-urlencoded"
_QUERY = "application/sparql-query"
_UPDATE = "application/sparql-update"

#: Parameters some clients add to name the result format (SPARQLWrapper sends all three).
_FORMAT_PARAMETERS = ("format", "output", "results")

_READ_ONLY = "SPARQL Update is not accepted: this endpoint is read-only"


@sparql.route("", methods=["GET", "POST"])
@sparql.route("/", methods=["GET", "POST"])
def endpoint():
    """Answer one SPARQL query given by ``GET ?query=``, a form ``POST`` or a direct ``POST``.

    Flask answers other methods with 405 and an ``Allow`` header.
    """
    parameters, text = read_query_request(request)
    if request.method == "GET" and browser_asking(request, parameters):
        # A person who opened a query URL gets the query page with the answer as a table.
        return redirect(url_for("ui.query", query=text), code=303)
    answer = current_kb().public_answer(text, accept=request.headers.get("Accept"),
                                        **query_options(parameters))
    return Response(answer.body, status=200, headers=answer_headers(answer.media_type))


def query_options(parameters: MultiDict) -> dict:
    """The protocol's parameters besides the query, as
    :meth:`kb.knowledge.KnowledgeBase.public_answer` takes them."""
    return {"format_hints": [value for name in _FORMAT_PARAMETERS for value in parameters.getlist(name)],
            "default_graphs": parameters.getlist("default-graph-uri") or None,
            "named_graphs": parameters.getlist("named-graph-uri") or None}


def answer_headers(media_type: str) -> list[tuple[str, str]]:
    """The headers of a 200 that carries an answer in ``media_type``."""
    content_type = media_type
    if content_type.startswith("text/"):
        content_type += "; charset=utf-8"
    return [("Content-Type", content_type), ("Vary", "Accept")]


def browser_asking(request: Request, parameters: MultiDict) -> bool:
    """True when the client names HTML first (a browser) and no format parameter."""
    accept = request.headers.get("Accept", "")
    if "text/html" not in accept:  # every SPARQL client: answered without parsing anything
        return False
    if any(parameters.getlist(name) for name in _FORMAT_PARAMETERS):
        return False
    return request.accept_mimetypes.best == "text/html"


def read_query_request(request: Request) -> tuple[MultiDict, str]:
    """The request's parameters and its one query text (``request``: Flask's, or the
    one ``server.asgi`` builds).

    Raises
    ------
    BadInput
        No query, more than one, an update body, or a body that is not UTF-8.
    UnsupportedMediaType
        A ``POST`` whose body is neither a form nor ``application/sparql-query``.
    """
    if request.method == "GET":
        parameters = MultiDict(request.args)
        return parameters, read_get_query(parameters)
    media_type = request.mimetype
    if media_type == _FORM:
        # The protocol's test suite puts default-graph-uri in the URL of a form POST too.
        parameters = MultiDict(request.args)
        for name, values in request.form.lists():
            parameters.setlist(name, parameters.getlist(name) + values)
        if "update" in parameters:
            raise BadInput(_READ_ONLY, code="update_refused")
        return parameters, _one_query(parameters)
    if media_type == _UPDATE:
        raise BadInput(_READ_ONLY, code="update_refused")
    if media_type == _QUERY:
        charset = request.mimetype_params.get("charset", "utf-8").lower()
        if charset not in ("utf-8", "utf8"):
            raise UnsupportedMediaType(f"{_QUERY} must be UTF-8, not {charset}", code="bad_charset")
        try:
            text = request.get_data(cache=False).decode("utf-8")
        except UnicodeDecodeError as error:
            raise BadInput(f"the query is not valid UTF-8: {error}", code="bad_encoding") from None
        parameters = MultiDict(request.args)
        if "query" in parameters:
            raise BadInput("give the query either in the body or as ?query=, not both",
                           code="multiple_queries")
        return parameters, text
    raise UnsupportedMediaType(
        f"POST a query as {_FORM} (query=...) or as {_QUERY}, not as {media_type or 'an untyped body'}")


def read_get_query(parameters: MultiDict) -> str:
    """The one query text of a ``GET`` request's URL ``parameters``.

    Raises
    ------
    BadInput
        No query, more than one, or an update.
    """
    if "update" in parameters:
        raise BadInput(_READ_ONLY, code="update_refused")
    return _one_query(parameters)


def _one_query(parameters: MultiDict) -> str:
    queries = parameters.getlist("query")
    if not queries:
        raise BadInput("no query: pass it as ?query=..., as a form field 'query', or POST it "
                       f"as {_QUERY}", code="missing_query")
    if len(queries) > 1:
        raise BadInput(f"exactly one query per request, got {len(queries)}", code="multiple_queries")
    return queries[0]


@sparql.get("/examples")
def examples():
    """The named queries of ``queries/``: name, description, parameters and text."""
    return jsonify([
        {"name": query.name, "description": query.description,
         "parameters": query.parameters, "text": query.text}
        for query in current_kb().queries.values()
    ])
