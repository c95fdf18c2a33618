"""Blobs as files in a folder: ``root/ab/abcdef…`` for a sha256 ``abcdef…``.

A blob is written to a temporary file in its final directory, flushed to disk and
renamed into place (the directory fsynced too), so a crash leaves at worst a stray
temporary file, never a partial blob under a real name; two writers of one blob each
rename a complete copy of the same bytes, so either wins. Reads check the hash.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path

from kb.blobs.base import BlobReader, blob_key, chunks_of, digest_of_key, put_in_parallel, read_ahead, sha256_hex
from kb.errors import NotFound


class FolderBlobStore:
    """A :class:`~kb.blobs.base.BlobStore` of files under ``root``."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)

    def __repr__(self) -> str:
        return f"FolderBlobStore({str(self.root)!r})"

    def put(self, data: bytes) -> str:
        return self._put(data)

    def put_many(self, items: Sequence[bytes]) -> list[str]:
        return put_in_parallel(self._put, items)

    def _put(self, data: bytes) -> str:
        digest = sha256_hex(data)
        path = self.path(digest)
        if path.exists():
            return digest
        path.parent.mkdir(parents=True, exist_ok=True)
        handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=".incoming-")
        try:
            with os.fdopen(handle, "wb") as stream:
                stream.write(data)
                stream.flush()
                os.fsync(stream.fileno())
            os.replace(temporary, path)
            _fsync_directory(path.parent)  # so the rename, too, survives a power loss
        except BaseException:
            Path(temporary).unlink(missing_ok=True)
            raise
        return digest

    def get(self, digest: str) -> bytes:
        return self.open(digest).read()

    def open(self, digest: str) -> BlobReader:
        path = self.path(digest)
        try:
            stream = path.open("rb")
        except FileNotFoundError:
            raise NotFound(f"no stored file with sha256 {digest}") from None
        try:
            size = os.fstat(stream.fileno()).st_size
            return read_ahead(BlobReader(digest, size, iter(chunks_of(stream.read)), stream.close))
        except BaseException:
            stream.close()
            raise

    def exists(self, digest: str) -> bool:
        return self.path(digest).exists()

    def digests(self) -> Iterator[str]:
        for folder in sorted(self.root.iterdir()):
            if folder.is_dir() and len(folder.name) == 2:
                for entry in sorted(folder.iterdir()):
                    digest = digest_of_key(f"{folder.name}/{entry.name}")
                    if digest is not None and entry.is_file():
                        yield digest

    def path(self, digest: str) -> Path:
        """Where the blob ``digest`` lives (whether or not it exists)."""
        return self.root / blob_key(digest)


def _fsync_directory(folder: Path) -> None:
    descriptor = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(descriptor)
    finally:
        os.close(descriptor)
