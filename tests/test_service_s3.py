"""The service with its files on S3 (a real SeaweedFS cluster), over a real HTTP server:
uploads land in the bucket, maps are made from and stored into it, downloads stream with
their hash checked, and a map still downloads after a volume server is SIGKILLed."""

from __future__ import annotations

import hashlib
import http.client
import json
import urllib.request
from pathlib import Path

import pytest

from kb.blobs import CHUNK_BYTES, open_blob_store
from kb.settings import Settings
from tests.conftest import require_weed, shared_file
from tests.robots_for_tests import mobile_robot_urdf
from tests.seaweedfs import seaweed_cluster
from tests.service_client import ServiceServer, cli


def serve_on_s3(data: Path, location: str, cluster) -> tuple[ServiceServer, str]:
    """A server over ``data`` whose blobs are at ``location``, and a write token for it."""
    env = {**cluster.environment, "ROBOEARTH_BLOBS": location}
    token = cli("token", "create", "s3-e2e", "--data", str(data), env=env).strip()
    return ServiceServer(data, env=env), token


def make_maps(server: ServiceServer, token: str) -> dict[str, dict]:
    """geb079 and a small robot uploaded, maps requested: every map of the answer by kind."""
    status, body = server.upload("/api/environments", {"uid": "geb079", "label": "FR-079"},
                                 {"octomap": ("geb079.bt", shared_file("octomaps/geb079.bt").read_bytes())},
                                 token)
    assert status == 201, body
    robot = mobile_robot_urdf("scout", 0.30, 1.2)
    status, body = server.upload("/api/robots", {"uid": "scout"}, {"description": ("scout.urdf", robot)}, token)
    assert status == 201, body
    status, answer = server.json("POST", "/api/map-requests", {"environment": "geb079", "robot": "scout"})
    assert status == 200, answer
    return {entry["kind"]: entry for entry in answer["maps"]}


def download_all(server: ServiceServer, maps: dict[str, dict]) -> dict[str, bytes]:
    """Every file of every map, each checked against its ETag and Content-Length."""
    files = {}
    for entry in maps.values():
        for role, link in entry["links"].items():
            if role == "self":
                continue
            status, headers, body = server.request("GET", link)
            assert status == 200, (link, body[:200])
            assert headers["ETag"] == f'"{hashlib.sha256(body).hexdigest()}"'
            assert int(headers["Content-Length"]) == len(body)
            files[link] = body
    return files


def test_the_service_keeps_its_files_on_s3(tmp_path, s3_location, seaweedfs):
    data = tmp_path / "data"
    campus = shared_file("octomaps/fr_campus.bt").read_bytes()
    assert len(campus) > CHUNK_BYTES  # so its download streams in chunks
    server, token = serve_on_s3(data, s3_location, seaweedfs)
    with server:
        maps = make_maps(server, token)
        assert maps["localization"]["generated"] and maps["navigation"]["generated"]
        files = download_all(server, maps)
        geb079 = shared_file("octomaps/geb079.bt").read_bytes()
        assert files[maps["octomap"]["links"]["bt"]] == geb079

        status, body = server.upload("/api/environments", {"uid": "campus", "label": "campus"},
                                     {"octomap": ("fr_campus.bt", campus)}, token)
        assert status == 201, body
        octomap = json.loads(server.get("/api/environments/campus"))["octomap"]
        status, headers, body = server.request("GET", f"/api/maps/{octomap['id']}.bt")
        assert status == 200 and body == campus
        status, headers, _ = server.request("GET", f"/api/maps/{octomap['id']}.bt",
                                            headers={"If-None-Match": headers["ETag"]})
        assert status == 304 and "immutable" in headers["Cache-Control"]

        # Nothing went to a folder: every file is an object under the prefix.
        stored = set(open_blob_store(Settings.load({"data": str(data), "blobs": s3_location})).digests())
        assert {hashlib.sha256(body).hexdigest() for body in files.values()} | {
            hashlib.sha256(campus).hexdigest()} <= stored
        assert not (data / "blobs").exists()

        # Damaged objects are never served: a small file fails with the error, a streamed
        # one is cut short of its Content-Length, so no client takes it for the file.
        client = seaweedfs.client()
        bucket, prefix = s3_location[len("s3://"):].split("/", 1)
        pgm = maps["localization"]["files"]["pgm"]["sha256"]
        client.put_object(Bucket=bucket, Key=f"{prefix}/{pgm[:2]}/{pgm}", Body=b"P5\n1 1\n255\n\x00")
        status, _, body = server.request("GET", maps["localization"]["links"]["pgm"])
        assert status == 500 and b"corrupt_data" in body
        digest = hashlib.sha256(campus).hexdigest()
        client.put_object(Bucket=bucket, Key=f"{prefix}/{digest[:2]}/{digest}", Body=campus[:-1] + b"\x00")
        with pytest.raises(http.client.IncompleteRead):
            with urllib.request.urlopen(f"{server.url}/api/maps/{octomap['id']}.bt", timeout=30) as response:
                response.read()


def test_a_map_still_downloads_after_a_volume_server_is_killed(tmp_path):
    require_weed()
    # A cluster of its own: with one volume server gone, replication 001 takes no writes.
    with seaweed_cluster(tmp_path / "seaweedfs") as cluster:
        cluster.create_bucket()
        data = tmp_path / "data"
        server, token = serve_on_s3(data, "s3://roboearth/maps", cluster)
        with server:
            maps = make_maps(server, token)
            # Replication 001: each volume server holds a copy of every file.
            geb079_size = shared_file("octomaps/geb079.bt").stat().st_size
            for volume in ("volume1", "volume2"):
                held = sum(path.stat().st_size for path in (tmp_path / "seaweedfs" / volume).glob("*.dat"))
                assert held > geb079_size, f"{volume} holds {held} bytes"
            cluster.kill("volume1")
            # Read for the first time after the kill (no copy in any cache of the gateway).
            files = download_all(server, maps)
            assert files[maps["octomap"]["links"]["bt"]] == shared_file("octomaps/geb079.bt").read_bytes()
            assert len(files) >= 5
