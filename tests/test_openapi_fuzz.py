"""schemathesis over /openapi.json: generated requests to every route never make a server error."""

from __future__ import annotations

import tempfile

import pytest
from hypothesis import HealthCheck, settings

schemathesis = pytest.importorskip("schemathesis")

from kb.service.demo import DEMO_ENVIRONMENT, DEMO_ROBOT, seed_demo  # noqa: E402
from kb.knowledge import KnowledgeBase  # noqa: E402
from kb.service.requests import MapRequest, map_service  # noqa: E402
from kb.settings import Settings  # noqa: E402
from server.app import create_app  # noqa: E402

_folder = tempfile.TemporaryDirectory()
_knowledge_base = KnowledgeBase(Settings.load({"data": _folder.name, "query_time_limit": 2.0,
                                              "sse_max_seconds": 0.2}, environ={}),
                                in_memory=True)
seed_demo(_knowledge_base)
map_service(_knowledge_base).request(MapRequest(environment=DEMO_ENVIRONMENT, robot=DEMO_ROBOT))
_TOKEN = _knowledge_base.tokens.create("fuzzer")
_app = create_app({"KNOWLEDGE_BASE": _knowledge_base, "TESTING": True})



@schemathesis.serializer("application/sparql-query")
def _sparql_query(ctx, value):
    return value.encode("utf-8", "surrogatepass") if isinstance(value, str) else str(value).encode()


schema = schemathesis.openapi.from_wsgi("/openapi.json", _app)


@schema.parametrize()
@settings(max_examples=25, deadline=None, suppress_health_check=list(HealthCheck))
def test_no_generated_request_makes_a_server_error(case):
    response = case.call(headers={"Authorization": f"Bearer {_TOKEN}"})
    assert response.status_code < 500 or response.status_code == 503, (
        f"{case.method} {case.formatted_path}: {response.status_code} {response.text[:500]}")


def teardown_module(module):
    _knowledge_base.close()
    _folder.cleanup()
