"""The SPARQL endpoint and the list of named queries."""

from __future__ import annotations

from flask import Blueprint, jsonify

from server.app import current_kb

sparql = Blueprint("sparql", __name__, url_prefix="/sparql")


@sparql.get("/examples")
def examples():
    """The named queries of ``queries/``: name, description, parameters and text."""
    return jsonify([
        {"name": query.name, "description": query.description,
         "parameters": query.parameters, "text": query.text}
        for query in current_kb().queries.values()
    ])
