"""One way to render every error: ``{"error": {"code", "message"}}`` with its status."""

from __future__ import annotations

import logging

from flask import Flask, jsonify
from werkzeug.exceptions import HTTPException

from kb.errors import PayloadTooLarge, RoboEarthError

log = logging.getLogger(__name__)


def error_response(status: int, code: str, message: str, details: object = None):
    body: dict = {"code": code, "message": message}
    if details is not None:
        body["details"] = details
    response = jsonify({"error": body})
    response.status_code = status
    return response


def error_headers(error: RoboEarthError) -> dict[str, str]:
    """The headers an error's answer carries besides its JSON body (``Retry-After``)."""
    retry_after = getattr(error, "retry_after", None)
    return {} if retry_after is None else {"Retry-After": str(max(1, round(retry_after)))}


def register_error_handlers(app: Flask) -> None:
    @app.errorhandler(RoboEarthError)
    def knowledge_base_error(error: RoboEarthError):
        response = jsonify(error.to_json())
        response.status_code = error.status
        response.headers.update(error_headers(error))
        return response

    @app.errorhandler(HTTPException)
    def http_error(error: HTTPException):
        if error.code == 413:
            limit = app.config.get("MAX_CONTENT_LENGTH")
            return error_response(413, PayloadTooLarge.code,
                                  f"the request body is over the upload limit of {limit} bytes "
                                  "(setting ROBOEARTH_MAX_UPLOAD_BYTES)")
        code = (error.name or "error").lower().replace(" ", "_")
        response = error_response(error.code or 500, code, error.description or error.name)
        allow = dict(error.get_headers()).get("Allow")
        if allow:  # a 405 must say which methods are allowed
            response.headers["Allow"] = allow
        return response

    @app.errorhandler(Exception)
    def unexpected_error(error: Exception):
        log.exception("unhandled error")
        return error_response(500, "internal_error", "internal server error; see the server log")
