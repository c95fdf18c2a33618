"""The exceptions the knowledge base raises, each with the HTTP status it means.

``kb/`` raises these; ``server/`` renders every one of them the same way
(``{"error": {"code": ..., "message": ...}}`` with :attr:`RoboEarthError.status`).
Anything else escaping ``kb/`` is a bug and is answered as a 500.
"""

from __future__ import annotations


class RoboEarthError(Exception):
    """Base class: a failure the service can explain to its caller.

    Parameters
    ----------
    message:
        What went wrong and, where it helps, what to change. Shown to the caller.
    code:
        A short stable machine-readable code; defaults to the class's ``code``.
    details:
        Optional JSON-serialisable extra information (for example the list of
        environments an ambiguous query matched).
    """

    status: int = 500
    code: str = "internal_error"

    def __init__(self, message: str, *, code: str | None = None, details: object = None) -> None:
        super().__init__(message)
        self.message = message
        if code is not None:
            self.code = code
        self.details = details

    def to_json(self) -> dict:
        """The error body every surface answers with."""
        body: dict = {"code": self.code, "message": self.message}
        if self.details is not None:
            body["details"] = self.details
        return {"error": body}


class BadInput(RoboEarthError):
    """The input is malformed or inconsistent (400)."""

    status = 400
    code = "bad_input"


class Unauthorized(RoboEarthError):
    """A write came without a valid token (401)."""

    status = 401
    code = "unauthorized"


class Forbidden(RoboEarthError):
    """The token is known but may not do this, for example it was revoked (403)."""

    status = 403
    code = "forbidden"


class NotFound(RoboEarthError):
    """No such resource (404)."""

    status = 404
    code = "not_found"


class NotAcceptable(RoboEarthError):
    """None of the media types the client accepts can be produced (406)."""

    status = 406
    code = "not_acceptable"


class Conflict(RoboEarthError):
    """The request contradicts what is stored, or is ambiguous (409)."""

    status = 409
    code = "conflict"


class PayloadTooLarge(RoboEarthError):
    """An upload exceeds the configured size limit (413)."""

    status = 413
    code = "payload_too_large"


class UnsupportedMediaType(RoboEarthError):
    """The request body's media type is not one this route reads (415)."""

    status = 415
    code = "unsupported_media_type"


class QueryTimeout(RoboEarthError):
    """A query ran past the configured time limit and was stopped (503)."""

    status = 503
    code = "query_timeout"


class QueryTooLarge(RoboEarthError):
    """A query needed more memory than a query worker may use and was stopped (503)."""

    status = 503
    code = "query_memory_limit"


class ServiceBusy(RoboEarthError):
    """Every process the work needs is busy; the caller may try again later (503).

    ``retry_after`` is the number of seconds a client should wait (the ``Retry-After`` header).
    """

    status = 503
    code = "busy"

    def __init__(self, message: str, *, code: str | None = None, details: object = None,
                 retry_after: float = 1.0) -> None:
        super().__init__(message, code=code, details=details)
        self.retry_after = retry_after


class StorageUnavailable(RoboEarthError):
    """The blob store cannot be reached or refuses the service (503): the bucket is
    missing, the credentials are refused, the server does not answer."""

    status = 503
    code = "storage_unavailable"


class CorruptData(RoboEarthError):
    """Stored bytes no longer match their hash: the data directory is damaged (500)."""

    status = 500
    code = "corrupt_data"


class StoreUnavailable(RoboEarthError):
    """The store failed or cannot be opened: the service's fault, not the caller's (503)."""

    status = 503
    code = "store_unavailable"
