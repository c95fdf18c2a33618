"""A plain (not editable) install finds its ontologies and queries, from any directory."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
import urllib.request
import zipfile

import pytest
from click.testing import CliRunner

from server.cli import main
from tests.conftest import REPOSITORY


def test_help_lists_the_commands():
    result = CliRunner().invoke(main, ["--help"])
    assert result.exit_code == 0
    assert "serve" in result.output


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """The project built as a wheel and installed into a folder of its own."""
    root = tmp_path_factory.mktemp("install")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
                    "-q", "-w", str(root / "wheel"), str(REPOSITORY)], check=True)
    (wheel,) = (root / "wheel").glob("roboearth-*.whl")
    subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target",
                    str(root / "site"), str(wheel)], check=True)
    return root, wheel


def test_the_wheel_carries_the_ontologies_and_queries(installed):
    _, wheel = installed
    names = zipfile.ZipFile(wheel).namelist()
    assert "ontologies/roboearth-service.ttl" in names
    assert "queries/environments.rq" in names
    assert "server/templates/home.html" in names
    assert "server/static/vendor/codemirror/codemirror.js" in names
    assert "roboearth/client.py" in names and "queries/robot-notes.rq" in names  # the robot's side (issue 14)


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def test_the_installed_service_serves_from_another_directory(installed, tmp_path):
    root, _ = installed
    environment = {**os.environ, "PYTHONPATH": str(root / "site"), "ROBOEARTH_DATA": str(tmp_path / "data")}
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    launcher = "import sys; from server.cli import main; sys.exit(main())"
    help_text = subprocess.run([sys.executable, "-c", launcher, "--help"], cwd=elsewhere,
                               env=environment, capture_output=True, text=True, check=True).stdout
    assert "serve" in help_text

    port = _free_port()
    log = (tmp_path / "serve.log").open("wb")
    server = subprocess.Popen([sys.executable, "-c", launcher, "serve", "--port", str(port)],
                              cwd=elsewhere, env=environment, stdout=log, stderr=subprocess.STDOUT)
    try:
        examples = _get_when_up(f"http://127.0.0.1:{port}/sparql/examples")
        assert b"environments" in examples
        assert b"<strong>0</strong> environments" in _get_when_up(f"http://127.0.0.1:{port}/")
        # The SPARQL endpoint's query workers run the installed code too.
        assert b'"boolean":true' in _get_when_up(f"http://127.0.0.1:{port}/sparql?query=ASK%7B%7D")
    finally:
        server.terminate()
        server.wait(timeout=10)
        log.close()
    assert (tmp_path / "data" / "store").is_dir()


def _get_when_up(url: str, timeout: float = 20.0) -> bytes:
    deadline = time.monotonic() + timeout
    while True:
        try:
            with urllib.request.urlopen(url, timeout=5) as response:
                return response.read()
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)
