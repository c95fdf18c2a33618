"""The blob store's contract, on a folder and on S3 (a real SeaweedFS cluster): round
trip, idempotent and concurrent writes, every digest listed, the hash checked on read
(whole and streamed), no partial files; and the backend the settings choose."""

from __future__ import annotations

import hashlib
import os
import threading

import pytest

from kb.blobs import CHUNK_BYTES, FolderBlobStore, open_blob_store, sha256_hex
from kb.errors import BadInput, CorruptData, NotFound, StorageUnavailable
from kb.settings import Settings
from tests.seaweedfs import BUCKET

#: A blob of more than two chunks, so that a download of it streams.
LARGE = hashlib.sha256(b"seed").digest() * ((5 * CHUNK_BYTES // 2) // 32)


@pytest.fixture(params=["folder", "s3"])
def blobs(request, tmp_path):
    if request.param == "folder":
        return FolderBlobStore(tmp_path / "blobs")
    location = request.getfixturevalue("s3_location")
    return open_blob_store(Settings.load({"data": str(tmp_path), "blobs": location}))


def overwrite(blobs, digest: str, data: bytes) -> None:
    """Replace the stored bytes of ``digest`` behind the store's back (a damaged disk)."""
    if isinstance(blobs, FolderBlobStore):
        blobs.path(digest).write_bytes(data)
    else:
        blobs._client.put_object(Bucket=blobs.bucket, Key=blobs._key(digest), Body=data)


def test_a_blob_round_trips_and_a_second_write_is_a_no_op(blobs):
    pgm = b"P5\n2 2\n255\n\x00\xfe\xcd\x00"
    digest = blobs.put(pgm)
    assert digest == sha256_hex(pgm)
    assert blobs.get(digest) == pgm
    assert blobs.exists(digest)
    assert blobs.put(pgm) == digest
    assert list(blobs.digests()) == [digest]


def test_put_many_answers_in_order_and_every_digest_is_listed_once(blobs):
    items = [b"yaml", b"pgm", b"yaml", b"png", LARGE]
    digests = blobs.put_many(items)
    assert digests == [sha256_hex(item) for item in items]
    assert sorted(blobs.digests()) == sorted(set(digests))
    assert [blobs.get(digest) for digest in digests] == items


def test_a_large_blob_streams_in_chunks(blobs):
    digest = blobs.put(LARGE)
    reader = blobs.open(digest)
    assert reader.size == len(LARGE)
    chunks = list(reader)
    reader.close()
    assert len(chunks) >= 3 and max(map(len, chunks)) <= CHUNK_BYTES
    assert b"".join(chunks) == LARGE


def test_a_corrupted_blob_is_never_served(blobs):
    small = blobs.put(b"original bytes")
    overwrite(blobs, small, b"original bytez")
    with pytest.raises(CorruptData):
        blobs.get(small)
    with pytest.raises(CorruptData):
        blobs.open(small)  # one chunk: checked before a byte is handed out

    large = blobs.put(LARGE)
    overwrite(blobs, large, LARGE[:-1] + b"!")
    with pytest.raises(CorruptData):
        blobs.get(large)
    reader = blobs.open(large)
    served = []
    with pytest.raises(CorruptData):
        for chunk in reader:
            served.append(chunk)
    reader.close()
    # The last chunk is held back until the hash matched: the download ends short.
    assert 0 < sum(map(len, served)) < len(LARGE)


def test_an_unknown_or_malformed_name_is_not_found(blobs):
    for call in (blobs.get, blobs.open):
        with pytest.raises(NotFound):
            call("0" * 64)
        with pytest.raises(NotFound):
            call("../../etc/passwd")
    assert not blobs.exists("0" * 64)


def test_concurrent_writers_of_one_blob_agree(blobs):
    barrier = threading.Barrier(8)
    answers = []

    def write():
        barrier.wait()
        answers.append(blobs.put(LARGE))

    threads = [threading.Thread(target=write) for _ in range(8)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert answers == [sha256_hex(LARGE)] * 8
    assert blobs.get(answers[0]) == LARGE
    assert list(blobs.digests()) == [answers[0]]


def test_a_failed_write_leaves_no_blob_and_no_temporary_file(tmp_path, monkeypatch):
    blobs = FolderBlobStore(tmp_path)

    def crash(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(os, "fsync", crash)
    with pytest.raises(OSError):
        blobs.put(b"never stored")
    assert not blobs.exists(sha256_hex(b"never stored"))
    assert [p for p in tmp_path.rglob("*") if p.is_file()] == []
    assert list(blobs.digests()) == []


def test_the_folder_store_lists_only_blobs(tmp_path):
    blobs = FolderBlobStore(tmp_path)
    digest = blobs.put(b"kept")
    (tmp_path / digest[:2] / ".incoming-x").write_bytes(b"half")
    (tmp_path / "ff").mkdir()
    (tmp_path / "ff" / digest).write_bytes(b"kept")  # a blob's name in the wrong folder
    assert list(blobs.digests()) == [digest]


def test_the_settings_choose_the_backend(tmp_path, monkeypatch):
    default = open_blob_store(Settings.load({"data": str(tmp_path)}, environ={}))
    assert isinstance(default, FolderBlobStore) and default.root == tmp_path / "blobs"
    elsewhere = open_blob_store(Settings.load({"data": str(tmp_path), "blobs": str(tmp_path / "x")}, environ={}))
    assert isinstance(elsewhere, FolderBlobStore) and elsewhere.root == tmp_path / "x"
    s3 = open_blob_store(Settings.load(
        environ={"ROBOEARTH_BLOBS": "s3://maps-bucket/robo/earth/", "ROBOEARTH_DATA": str(tmp_path),
                 "ROBOEARTH_S3_ENDPOINT_URL": "http://127.0.0.1:1"}))
    assert (s3.bucket, s3.prefix, s3.endpoint_url) == ("maps-bucket", "robo/earth", "http://127.0.0.1:1")
    for bad in ("s3://", "s3://A_bucket/x", "s3://ok-bucket/a//b", "s3://ok-bucket/../x"):
        with pytest.raises(BadInput, match="ROBOEARTH_BLOBS"):
            open_blob_store(Settings.load({"data": str(tmp_path), "blobs": bad}, environ={}))
    with pytest.raises(BadInput, match="ROBOEARTH_S3_ENDPOINT_URL"):
        Settings.load(environ={"ROBOEARTH_S3_ENDPOINT_URL": "127.0.0.1:8333"})


def test_an_unusable_s3_store_says_why(seaweedfs, monkeypatch, tmp_path):
    for name, value in seaweedfs.environment.items():
        monkeypatch.setenv(name, value)

    def store(location: str, endpoint: str = seaweedfs.endpoint_url):
        return open_blob_store(Settings.load({"data": str(tmp_path), "blobs": location,
                                              "s3_endpoint_url": endpoint}, environ={}))

    with pytest.raises(StorageUnavailable, match="no-such-bucket.*NoSuchBucket.*create the bucket"):
        store("s3://no-such-bucket/x").put(b"lost")
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "wrong")
    with pytest.raises(StorageUnavailable, match="check AWS_ACCESS_KEY_ID"):
        store(f"s3://{BUCKET}/x").put(b"refused")
    closed = f"http://127.0.0.1:{_closed_port()}"
    with pytest.raises(StorageUnavailable, match="cannot be used"):
        store(f"s3://{BUCKET}/x", closed).get("0" * 64)


def _closed_port() -> int:
    from tests.live_server import free_port

    return free_port()


def test_s3_refuses_bytes_that_do_not_match_the_name_they_are_sent_under(s3_location, tmp_path, monkeypatch):
    import kb.blobs.s3

    blobs = open_blob_store(Settings.load({"data": str(tmp_path), "blobs": s3_location}))
    # As if the bytes were damaged between hashing and sending: the checksum sent with
    # the PUT is the name's, so the server refuses them and nothing is stored.
    monkeypatch.setattr(kb.blobs.s3, "sha256_hex", lambda data: sha256_hex(data + b"!"))
    with pytest.raises(StorageUnavailable, match="BadDigest"):
        blobs.put(b"damaged on the way")
    assert list(blobs.digests()) == []
