"""Content-addressed bytes (OctoMaps, PGM, YAML, PNG, ZIP) beside the store: the
:class:`BlobStore` interface (:mod:`kb.blobs.base`) and one module per backend.

:mod:`kb.blobs.folder` keeps them in a folder of files named by their sha256 (the
default: ``blobs/`` beside the store), :mod:`kb.blobs.s3` in an S3-compatible bucket.
:func:`open_blob_store` picks one from the ``blobs`` setting.
"""

from __future__ import annotations

from pathlib import Path

from kb.blobs.base import CHUNK_BYTES, BlobReader, BlobStore, sha256_hex
from kb.blobs.folder import FolderBlobStore
from kb.errors import BadInput
from kb.settings import Settings

__all__ = ["BlobReader", "BlobStore", "CHUNK_BYTES", "FolderBlobStore", "open_blob_store", "sha256_hex"]


def open_blob_store(settings: Settings) -> BlobStore:
    """The blob store ``settings.blobs`` names: ``s3://BUCKET/PREFIX`` (at
    ``settings.s3_endpoint_url``, or AWS), else a folder path; empty means ``blobs/``
    under ``settings.data``.

    Raises
    ------
    BadInput
        A malformed ``s3://`` location, or one without boto3 installed (the ``s3`` extra).
    """
    location = settings.blobs
    if location.startswith("s3://"):
        try:
            from kb.blobs.s3 import S3BlobStore, parse_s3_location
        except ImportError as error:
            raise BadInput(f"ROBOEARTH_BLOBS={location!r} needs boto3, which is not installed "
                           f"(pip install 'roboearth[s3]'): {error}", code="bad_setting") from None
        try:
            bucket, prefix = parse_s3_location(location)
        except ValueError as error:
            raise BadInput(f"setting ROBOEARTH_BLOBS={location!r} is invalid: {error}",
                           code="bad_setting") from None
        return S3BlobStore(bucket, prefix, endpoint_url=settings.s3_endpoint_url or None)
    return FolderBlobStore(Path(location) if location else Path(settings.data) / "blobs")
