"""The blob store's interface: content-addressed bytes, named by their sha256.

Every backend (:mod:`kb.blobs.folder`, :mod:`kb.blobs.s3`) keeps a blob under the same
relative name, ``ab/abcdef…`` for a sha256 ``abcdef…``, so a folder copied into a bucket
(or back) is a valid store as it is. A name says what the bytes are, so writing one twice
is a no-op and concurrent writers of one name agree; reads check the hash, and a blob
whose bytes no longer match its name is :class:`~kb.errors.CorruptData`, never served.
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Protocol

from kb.errors import CorruptData, NotFound

#: Bytes a download is read and sent in. A blob of at most this size is read whole and
#: checked before :meth:`BlobStore.open` returns; a larger one streams in chunks of it.
CHUNK_BYTES = 1024 * 1024

_SHA256 = re.compile(r"[0-9a-f]{64}")  # fullmatch only: "$" also matches before a final "\n"


def sha256_hex(data: bytes) -> str:
    """The lower-case hex sha256 of ``data``: a blob's name."""
    return hashlib.sha256(data).hexdigest()


def blob_key(digest: str) -> str:
    """The relative name of blob ``digest`` in every backend: ``ab/abcdef…``.

    Raises
    ------
    NotFound
        ``digest`` is not a lower-case hex sha256 (so no name ever leaves the store's root).
    """
    if not isinstance(digest, str) or not _SHA256.fullmatch(digest):
        raise NotFound(f"not a sha256 name: {str(digest)[:80]!r}")
    return f"{digest[:2]}/{digest}"


def digest_of_key(key: str) -> str | None:
    """The digest a relative name ``ab/abcdef…`` stands for, or ``None`` if it is not one
    (a temporary file, anything else kept beside the blobs)."""
    folder, _, name = key.rpartition("/")
    return name if _SHA256.fullmatch(name) and folder == name[:2] else None


class BlobReader:
    """One blob opened for reading: its ``size`` in bytes, and its bytes as chunks.

    Iterating yields the bytes in chunks of at most :data:`CHUNK_BYTES`, hashing them as
    they pass; the last chunk is only yielded once the whole content matched the name,
    else :class:`~kb.errors.CorruptData` is raised instead. So a corrupted blob is never
    handed out whole: a download of one ends short of its ``Content-Length``, and one that
    fits in a chunk fails before its first byte. :meth:`close` releases the backend's
    stream (a WSGI server calls it at the end of a response, even an aborted one).
    """

    def __init__(self, digest: str, size: int, chunks: Iterator[bytes],
                 release: Callable[[], None]) -> None:
        self.digest = digest
        self.size = size
        self._release = release
        self._chunks = self._checked(chunks)

    def __iter__(self) -> BlobReader:
        return self

    def __next__(self) -> bytes:
        return next(self._chunks)

    def read(self) -> bytes:
        """The whole content, checked (for callers that need it at once)."""
        try:
            return b"".join(self)
        finally:
            self.close()

    def close(self) -> None:
        self._chunks.close()
        self._release()

    def _checked(self, chunks: Iterator[bytes]) -> Iterator[bytes]:
        hasher = hashlib.sha256()
        held = b""
        for chunk in chunks:
            hasher.update(chunk)
            if held:
                yield held
            held = chunk
        if hasher.hexdigest() != self.digest:
            raise CorruptData(f"stored file {self.digest} is corrupted: its content hash differs")
        if held:
            yield held


def read_ahead(reader: BlobReader) -> BlobReader:
    """``reader`` with a blob of at most one chunk already read and checked, so that its
    corruption raises here, before any byte is sent; larger blobs are left streaming."""
    if reader.size > CHUNK_BYTES:
        return reader
    try:
        content = b"".join(reader)
    finally:
        reader.close()
    return BlobReader(reader.digest, len(content), iter((content,)), _nothing)


def _nothing() -> None:
    return None


class BlobStore(Protocol):
    """Content-addressed bytes beside the RDF store, one module per backend.

    Every method that takes a ``digest`` raises :class:`~kb.errors.NotFound` for a name
    that is not a sha256 or names no stored blob.
    """

    def put(self, data: bytes) -> str:
        """Store ``data`` (a no-op if a blob of that name is there) and return its sha256.

        When it returns the blob is durable: a crash never leaves a partial blob under
        its real name.
        """
        ...

    def put_many(self, items: Sequence[bytes]) -> list[str]:
        """Store several blobs at once (a map's files) and return their sha256s, in order."""
        ...

    def get(self, digest: str) -> bytes:
        """The bytes named ``digest``, checked against the name (raises
        :class:`~kb.errors.CorruptData` if they no longer hash to it)."""
        ...

    def open(self, digest: str) -> BlobReader:
        """The blob ``digest`` opened for a streamed read (see :class:`BlobReader`); one
        of at most :data:`CHUNK_BYTES` is checked already, raising
        :class:`~kb.errors.CorruptData` here."""
        ...

    def exists(self, digest: str) -> bool:
        """Whether a blob of that name is stored (its content is not read)."""
        ...

    def digests(self) -> Iterator[str]:
        """The name of every stored blob, once each, in no promised order."""
        ...


def put_in_parallel(put_one: Callable[[bytes], str], items: Sequence[bytes]) -> list[str]:
    """``[put_one(item) for item in items]`` with up to four writes at once: each waits on
    a disk's fsync or a network round trip, and a map's files are written together before
    its graph is committed."""
    if len(items) == 1:
        return [put_one(items[0])]
    with ThreadPoolExecutor(max_workers=max(1, min(len(items), 4))) as pool:
        return list(pool.map(put_one, items))


def chunks_of(read: Callable[[int], bytes]) -> Iterable[bytes]:
    """Successive ``read(CHUNK_BYTES)`` until one returns nothing."""
    return iter(lambda: read(CHUNK_BYTES), b"")
