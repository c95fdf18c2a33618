"""Blobs as objects in an S3-compatible bucket: ``PREFIX/ab/abcdef…`` (boto3).

Configured by ``ROBOEARTH_BLOBS=s3://BUCKET/PREFIX``, ``ROBOEARTH_S3_ENDPOINT_URL`` (a
server other than AWS: SeaweedFS, MinIO, Ceph) and boto3's own credential chain
(``AWS_ACCESS_KEY_ID`` / ``AWS_SECRET_ACCESS_KEY``, ``AWS_PROFILE``, an instance role).

An S3 PUT is atomic (an object is seen whole or not at all), so a crash leaves no partial
blob. Each PUT carries the blob's sha256 as ``x-amz-checksum-sha256``, so the server
refuses bytes damaged on the way; a blob already there is not sent again; two writers of
one name send the same bytes, so either wins. Reads check the hash as they stream.
"""

from __future__ import annotations

import base64
import functools
import re
from collections.abc import Iterator, Sequence
from contextlib import contextmanager

import boto3
import botocore.loaders
import botocore.session
from botocore.config import Config
from botocore.exceptions import BotoCoreError, ClientError
from botocore.response import StreamingBody

from kb.blobs.base import BlobReader, CHUNK_BYTES, blob_key, digest_of_key, put_in_parallel, read_ahead, sha256_hex
from kb.errors import NotFound, StorageUnavailable

# AWS's bucket naming rules (3-63 lower-case letters, digits, dots and hyphens).
_BUCKET = re.compile(r"^[a-z0-9][a-z0-9.-]{1,61}[a-z0-9]$")
_MISSING = {"404", "NoSuchKey", "NotFound"}
_REFUSED = {"403", "AccessDenied", "SignatureDoesNotMatch", "InvalidAccessKeyId"}
_HINTS = {"NoSuchBucket": "create the bucket first (the service never creates one)",
          **{code: "check AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY" for code in _REFUSED}}


def parse_s3_location(location: str) -> tuple[str, str]:
    """``s3://BUCKET/PREFIX`` as ``(bucket, prefix)``; the prefix has no slash at either end
    and may be empty.

    Raises
    ------
    ValueError
        Not an ``s3://`` URL, or a bucket name S3 does not allow.
    """
    if not location.startswith("s3://"):
        raise ValueError(f"expected s3://BUCKET/PREFIX, got {location!r}")
    bucket, _, prefix = location[len("s3://"):].partition("/")
    if not _BUCKET.match(bucket):
        raise ValueError(f"{bucket!r} is not an S3 bucket name (3-63 lower-case letters, "
                         f"digits, dots and hyphens)")
    prefix = prefix.strip("/")
    if prefix and any(part in ("", ".", "..") for part in prefix.split("/")):
        raise ValueError(f"the prefix {prefix!r} has an empty, '.' or '..' segment")
    return bucket, prefix


@functools.cache
def _model_loader() -> botocore.loaders.Loader:
    """One loader of botocore's service models per process: it reads S3's (~0.5 s) once."""
    return botocore.session.Session().get_component("data_loader")


def _session() -> boto3.session.Session:
    """A new session, so it reads the credentials as they are now (a session is not safe
    to share across threads; the client it makes is), over the process's model loader."""
    core = botocore.session.Session()
    core.register_component("data_loader", _model_loader())
    return boto3.session.Session(botocore_session=core)


class S3BlobStore:
    """A :class:`~kb.blobs.base.BlobStore` in ``bucket`` under ``prefix``.

    Parameters
    ----------
    bucket, prefix:
        Where the blobs live; the bucket must exist (the service never creates one).
    endpoint_url:
        The S3 server, for anything but AWS itself (path-style addressing is then used,
        which every S3-compatible server understands).
    connections:
        Size of the client's pool of kept-alive connections: the service's threads share
        one client.
    """

    def __init__(self, bucket: str, prefix: str = "", *, endpoint_url: str | None = None,
                 connections: int = 32) -> None:
        self.bucket = bucket
        self.prefix = prefix.strip("/")
        self.endpoint_url = endpoint_url or None
        # Bounded waits: with a volume server down SeaweedFS's gateway keeps a write
        # waiting (replication 001 needs both copies), and a request must not hang for
        # minutes. 15 s is the longest silence between bytes, not a transfer's whole time.
        config = Config(
            max_pool_connections=connections, connect_timeout=5, read_timeout=15,
            retries={"max_attempts": 2, "mode": "standard"},
            s3={"addressing_style": "path"} if self.endpoint_url else {})
        self._client = _session().client("s3", endpoint_url=self.endpoint_url, config=config)

    def __repr__(self) -> str:
        where = f" at {self.endpoint_url}" if self.endpoint_url else ""
        return f"S3BlobStore('s3://{self.bucket}/{self.prefix}'{where})"

    def put(self, data: bytes) -> str:
        return self._put(data)

    def put_many(self, items: Sequence[bytes]) -> list[str]:
        return put_in_parallel(self._put, items)

    def _put(self, data: bytes) -> str:
        digest = sha256_hex(data)
        if self.exists(digest):
            return digest
        checksum = base64.b64encode(bytes.fromhex(digest)).decode("ascii")
        with self._errors(digest):
            self._client.put_object(Bucket=self.bucket, Key=self._key(digest), Body=data,
                                    ChecksumSHA256=checksum)
        return digest

    def get(self, digest: str) -> bytes:
        return self.open(digest).read()

    def open(self, digest: str) -> BlobReader:
        key = self._key(digest)
        with self._errors(digest):
            answer = self._client.get_object(Bucket=self.bucket, Key=key)
        body = answer["Body"]
        try:
            return read_ahead(BlobReader(digest, int(answer["ContentLength"]),
                                         self._chunks(body, digest), body.close))
        except BaseException:
            body.close()
            raise

    def _chunks(self, body: StreamingBody, digest: str) -> Iterator[bytes]:
        with self._errors(digest):
            yield from body.iter_chunks(CHUNK_BYTES)

    def exists(self, digest: str) -> bool:
        key = self._key(digest)
        try:
            with self._errors(digest):
                self._client.head_object(Bucket=self.bucket, Key=key)
        except NotFound:
            return False
        return True

    def digests(self) -> Iterator[str]:
        start = f"{self.prefix}/" if self.prefix else ""
        pages = self._client.get_paginator("list_objects_v2").paginate(Bucket=self.bucket, Prefix=start)
        with self._errors(None):
            for page in pages:
                for entry in page.get("Contents", ()):
                    digest = digest_of_key(entry["Key"][len(start):])
                    if digest is not None:
                        yield digest

    def _key(self, digest: str) -> str:
        key = blob_key(digest)
        return f"{self.prefix}/{key}" if self.prefix else key

    @contextmanager
    def _errors(self, digest: str | None) -> Iterator[None]:
        """Turns boto3's exceptions into the knowledge base's: a missing object is
        :class:`NotFound`; anything else (no bucket, refused credentials, an unreachable
        server) is :class:`StorageUnavailable` naming the store and the server's answer."""
        try:
            yield
        except ClientError as error:
            answer = error.response.get("Error", {})
            code = str(answer.get("Code", ""))
            if code in _MISSING and digest is not None:
                raise NotFound(f"no stored file with sha256 {digest}") from None
            said = "; ".join(part for part in (answer.get("Message"), _HINTS.get(code)) if part)
            raise StorageUnavailable(f"the blob store {self!r} answered {code or 'an error'}"
                                     + (f": {said}" if said else "")) from error
        except BotoCoreError as error:
            raise StorageUnavailable(f"the blob store {self!r} cannot be used: {error}") from error
