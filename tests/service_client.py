"""A running ``roboearth serve`` driven like a robot would: uploads, JSON, the CLI beside it."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

from tests.conftest import REPOSITORY
from tests.live_server import LAUNCHER, free_port


def cli(*args: str, env: dict | None = None) -> str:
    """Run ``roboearth ARGS`` as a process and return what it printed."""
    done = subprocess.run([sys.executable, "-c", LAUNCHER, *args], cwd=REPOSITORY, capture_output=True,
                          text=True, env={**os.environ, **(env or {})}, timeout=120)
    if done.returncode != 0:
        raise AssertionError(f"roboearth {' '.join(args)} failed: {done.stderr}")
    return done.stdout


class ServiceServer:
    """``roboearth serve --data DATA`` on a free port; a context manager."""

    def __init__(self, data: Path, *extra: str, env: dict | None = None) -> None:
        self.data = data
        self.extra = extra
        self.env = {**os.environ, **(env or {})}
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.process: subprocess.Popen | None = None

    def start(self) -> ServiceServer:
        self.log = (self.data.parent / f"serve-{self.port}.log").open("ab")
        self.process = subprocess.Popen(
            [sys.executable, "-c", LAUNCHER, "serve", "--data", str(self.data), "--port", str(self.port),
             *self.extra], cwd=REPOSITORY, env=self.env, stdout=self.log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 60
        while True:
            try:
                self.get("/healthz")
                return self
            except OSError:
                if self.process.poll() is not None or time.monotonic() > deadline:
                    raise AssertionError("the server did not start: "
                                         + (self.data.parent / f"serve-{self.port}.log").read_text())
                time.sleep(0.1)

    def stop(self, sig: int = signal.SIGTERM) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.send_signal(sig)
            self.process.wait(timeout=20)
        self.log.close()

    def __enter__(self) -> ServiceServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def request(self, method: str, path: str, body: bytes | None = None,
                headers: dict | None = None) -> tuple[int, dict, bytes]:
        request = urllib.request.Request(self.url + path, data=body, method=method, headers=headers or {})
        try:
            with urllib.request.urlopen(request, timeout=60) as response:
                return response.status, dict(response.headers), response.read()
        except urllib.error.HTTPError as error:
            return error.code, dict(error.headers), error.read()

    def get(self, path: str, headers: dict | None = None) -> bytes:
        status, _, body = self.request("GET", path, headers=headers)
        if status != 200:
            raise AssertionError(f"GET {path}: {status} {body[:300]!r}")
        return body

    def json(self, method: str, path: str, payload: object, headers: dict | None = None) -> tuple[int, dict]:
        status, _, body = self.request(method, path, json.dumps(payload).encode(),
                                       {"Content-Type": "application/json", **(headers or {})})
        return status, json.loads(body)

    def upload(self, path: str, fields: dict, files: dict, token: str) -> tuple[int, dict]:
        body, content_type = multipart(fields, files)
        status, _, answer = self.request("POST", path, body,
                                         {"Content-Type": content_type, "Authorization": f"Bearer {token}"})
        return status, json.loads(answer)


def multipart(fields: dict, files: dict) -> tuple[bytes, str]:
    """A multipart/form-data body: ``files`` maps field -> (file name, bytes), or is a
    list of (field, (file name, bytes)) pairs for a field sent several times."""
    boundary = "roboearth-test-boundary-7f3a"
    parts = []
    for name, value in fields.items():
        parts.append(f'--{boundary}\r\nContent-Disposition: form-data; name="{name}"\r\n\r\n{value}\r\n'.encode())
    for name, (file_name, data) in (files.items() if isinstance(files, dict) else files):
        parts.append(f'--{boundary}\r\nContent-Disposition: form-data; name="{name}"; filename="{file_name}"\r\n'
                     f"Content-Type: application/octet-stream\r\n\r\n".encode() + data + b"\r\n")
    parts.append(f"--{boundary}--\r\n".encode())
    return b"".join(parts), f"multipart/form-data; boundary={boundary}"
