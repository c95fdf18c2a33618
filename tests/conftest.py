"""Shared fixtures: one in-memory knowledge base, the app over it, and the real data files."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from kb.knowledge import KnowledgeBase
from kb.settings import Settings
from server.app import create_app

REPOSITORY = Path(__file__).resolve().parent.parent


def shared_data_dir() -> Path:
    return Path(os.environ.get("ROBOEARTH_SHARED_DATA", REPOSITORY.parent / "shared" / "data"))


def shared_file(relative: str) -> Path:
    """A file of ``../shared/data`` (or ``$ROBOEARTH_SHARED_DATA``).

    Skips the test when the file is absent, except under ``ROBOEARTH_REQUIRE_SHARED=1``
    (CI), where a missing file fails it.
    """
    path = shared_data_dir() / relative
    if not path.exists():
        message = f"shared data file {path} is missing"
        if os.environ.get("ROBOEARTH_REQUIRE_SHARED") == "1":
            pytest.fail(message + " (ROBOEARTH_REQUIRE_SHARED=1)")
        pytest.skip(message)
    return path


@pytest.fixture
def settings(tmp_path) -> Settings:
    return Settings.load({"data": str(tmp_path / "data")}, environ={})


@pytest.fixture
def knowledge_base(settings) -> KnowledgeBase:
    base = KnowledgeBase(settings, in_memory=True)
    yield base
    base.close()


@pytest.fixture
def app(knowledge_base):
    return create_app({"KNOWLEDGE_BASE": knowledge_base, "TESTING": True})


@pytest.fixture
def client(app):
    return app.test_client()
