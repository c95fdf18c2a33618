"""Content-addressed bytes beside the store: OctoMaps, PGM, YAML, PNG, named by sha256.

A blob is written to a temporary file in its final directory, flushed to disk and
renamed into place, so a crash leaves at worst a stray temporary file, never a
partial blob under a real name. Reads check the hash.
"""

from __future__ import annotations

import hashlib
import os
import re
import tempfile
from collections.abc import Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from kb.errors import CorruptData, NotFound

_SHA256 = re.compile(r"^[0-9a-f]{64}$")


def sha256_hex(data: bytes) -> str:
    """The lower-case hex sha256 of ``data``: a blob's name."""
    return hashlib.sha256(data).hexdigest()


class BlobStore:
    """Bytes under ``root``, at ``root/ab/abcdef…`` for a sha256 ``abcdef…``."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)

    def put(self, data: bytes) -> str:
        """Store ``data`` (a no-op if already there) and return its sha256."""
        return self.put_many([data])[0]

    def put_many(self, items: Sequence[bytes]) -> list[str]:
        """Store several blobs and return their sha256s, in order.

        Their fsyncs run in parallel: each waits on the disk, and a map's files are
        written together before its graph is committed.
        """
        if len(items) == 1:
            return [self._put(items[0])]
        with ThreadPoolExecutor(max_workers=min(len(items), 4)) as pool:
            return list(pool.map(self._put, items))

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
        """The bytes named ``digest``.

        Raises
        ------
        NotFound
            No blob has that name.
        CorruptData
            The file's content no longer hashes to its name.
        """
        path = self.path(digest)
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            raise NotFound(f"no stored file with sha256 {digest}") from None
        if sha256_hex(data) != digest:
            raise CorruptData(f"stored file {digest} is corrupted: its content hash differs")
        return data

    def exists(self, digest: str) -> bool:
        return self.path(digest).exists()

    def digests(self) -> Iterator[str]:
        """The sha256 of every stored blob (in no particular order)."""
        for folder in sorted(self.root.iterdir()):
            if folder.is_dir() and len(folder.name) == 2:
                for path in folder.iterdir():
                    if _SHA256.match(path.name) and path.name.startswith(folder.name):
                        yield path.name

    def path(self, digest: str) -> Path:
        """Where the blob ``digest`` lives (whether or not it exists)."""
        if not _SHA256.match(digest):
            raise NotFound(f"not a sha256 name: {digest!r}")
        return self.root / digest[:2] / digest


def _fsync_directory(folder: Path) -> None:
    descriptor = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(descriptor)
    finally:
        os.close(descriptor)
