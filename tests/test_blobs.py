"""Content-addressed blobs: round trip, corruption detection, no partial files."""

from __future__ import annotations

import os

import pytest

from kb.blobs import BlobStore, sha256_hex
from kb.errors import CorruptData, NotFound


def test_a_blob_round_trips(tmp_path):
    blobs = BlobStore(tmp_path)
    digest = blobs.put(b"P5\n2 2\n255\n\x00\xfe\xcd\x00")
    assert digest == sha256_hex(b"P5\n2 2\n255\n\x00\xfe\xcd\x00")
    assert blobs.get(digest) == b"P5\n2 2\n255\n\x00\xfe\xcd\x00"
    assert blobs.put(b"P5\n2 2\n255\n\x00\xfe\xcd\x00") == digest


def test_a_corrupted_blob_is_detected(tmp_path):
    blobs = BlobStore(tmp_path)
    digest = blobs.put(b"original bytes")
    blobs.path(digest).write_bytes(b"original bytez")
    with pytest.raises(CorruptData):
        blobs.get(digest)


def test_an_unknown_or_malformed_name_is_not_found(tmp_path):
    blobs = BlobStore(tmp_path)
    with pytest.raises(NotFound):
        blobs.get("0" * 64)
    with pytest.raises(NotFound):
        blobs.get("../../etc/passwd")


def test_a_failed_write_leaves_no_blob_and_no_temporary_file(tmp_path, monkeypatch):
    blobs = BlobStore(tmp_path)

    def crash(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(os, "fsync", crash)
    with pytest.raises(OSError):
        blobs.put(b"never stored")
    assert not blobs.exists(sha256_hex(b"never stored"))
    assert [p for p in tmp_path.rglob("*") if p.is_file()] == []
