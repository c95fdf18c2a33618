"""Write tokens: ``roboearth token create NAME`` prints one once; only its sha256 is kept.

Tokens are credentials, not knowledge, so they live in ``<data>/tokens.json`` beside
the store rather than in it (where a public SPARQL query could read their hashes). With a
remote store, every service process names the same data folder, so they share the tokens.
The file is rewritten atomically; the server rereads it when it changes, so a token
created or revoked from the command line takes effect without a restart.
"""

from __future__ import annotations

import copy
import hashlib
import hmac
import json
import os
import secrets
import tempfile
from datetime import datetime, timezone
from pathlib import Path

from kb.errors import Conflict, CorruptData, Forbidden, NotFound, Unauthorized
from kb.identifiers import check_uid
from kb.locks import SharedLock


def _digest(token: str) -> str:
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


class TokenRegistry:
    """The named write tokens of one data directory."""

    def __init__(self, data_dir: str | Path) -> None:
        self.path = Path(data_dir) / "tokens.json"
        # Every process that shares the data folder rereads the file when it changes, and
        # a create or revoke (read, change, replace) runs in one process at a time.
        self._lock = SharedLock(Path(data_dir) / "locks" / "tokens.lock")
        self._cache: tuple[float, dict] | None = None

    def create(self, name: str) -> str:
        """Mint a token called ``name`` and return it; it is not kept in clear anywhere.

        Raises
        ------
        Conflict
            A token of that name exists (revoked or not).
        """
        check_uid(name, "token name")
        with self._lock:
            tokens = self._read()
            if name in tokens:
                raise Conflict(f"a token named {name!r} exists already", code="token_exists")
            token = secrets.token_urlsafe(32)
            tokens[name] = {"sha256": _digest(token), "revoked": False,
                            "created": datetime.now(timezone.utc).isoformat(timespec="seconds")}
            self._write(tokens)
        return token

    def revoke(self, name: str) -> None:
        with self._lock:
            tokens = self._read()
            if name not in tokens:
                raise NotFound(f"no token named {name!r}")
            tokens[name]["revoked"] = True
            self._write(tokens)

    def names(self) -> dict[str, dict]:
        """Name -> {created, revoked} of every token (never the hashes)."""
        return {name: {"created": entry["created"], "revoked": entry["revoked"]}
                for name, entry in self._read().items()}

    def authenticate(self, authorization: str | None) -> str:
        """The name of the token in an ``Authorization: Bearer …`` header value.

        Raises
        ------
        Unauthorized
            No header, not a bearer token, or an unknown token.
        Forbidden
            The token was revoked.
        """
        if not authorization:
            raise Unauthorized("this request writes: send 'Authorization: Bearer TOKEN' "
                               "(make one with 'roboearth token create NAME')")
        scheme, _, token = authorization.partition(" ")
        if scheme.lower() != "bearer" or not token.strip():
            raise Unauthorized("the Authorization header must be 'Bearer TOKEN'")
        digest = _digest(token.strip())
        for name, entry in self._read().items():
            if hmac.compare_digest(entry["sha256"], digest):
                if entry["revoked"]:
                    raise Forbidden(f"token {name!r} has been revoked", code="token_revoked")
                return name
        raise Unauthorized("unknown token")

    def _read(self) -> dict:
        try:
            status = self.path.stat()
        except FileNotFoundError:
            return {}
        # The file is replaced, never edited in place: a new inode tells a new version even
        # when two writes fall in one tick of the file system's clock.
        version = (status.st_ino, status.st_mtime_ns, status.st_size)
        if self._cache is not None and self._cache[0] == version:
            return copy.deepcopy(self._cache[1])
        try:
            tokens = json.loads(self.path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as error:
            raise CorruptData(f"cannot read the token file {self.path}: {error}", code="bad_token_file") from None
        self._cache = (version, tokens)
        return copy.deepcopy(tokens)

    def _write(self, tokens: dict) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        handle, temporary = tempfile.mkstemp(dir=self.path.parent, prefix=".tokens-")
        try:
            with os.fdopen(handle, "w", encoding="utf-8") as stream:
                json.dump(tokens, stream, indent=2, sort_keys=True)
                stream.flush()
                os.fsync(stream.fileno())
            os.chmod(temporary, 0o600)
            os.replace(temporary, self.path)
        except BaseException:
            Path(temporary).unlink(missing_ok=True)
            raise
        self._cache = None
