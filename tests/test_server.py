"""The application factory, its error format and its health check."""

from __future__ import annotations

from server.app import create_app


def test_healthz(client):
    response = client.get("/healthz")
    assert response.status_code == 200
    assert response.get_json()["status"] == "ok"


def test_an_unknown_route_answers_the_json_error_format(client):
    response = client.get("/api/no-such-thing")
    assert response.status_code == 404
    error = response.get_json()["error"]
    assert error["code"] == "not_found" and error["message"]


def test_the_named_queries_are_listed(client):
    examples = client.get("/sparql/examples").get_json()
    names = {example["name"] for example in examples}
    assert {"environments", "robots"} <= names
    assert all(example["description"] and example["text"] for example in examples)


def test_the_home_page_counts_what_is_stored(client):
    response = client.get("/")
    assert response.status_code == 200
    assert b"<strong>0</strong> environments" in response.data


def test_settings_come_from_the_config_over_the_environment(tmp_path, monkeypatch):
    monkeypatch.setenv("ROBOEARTH_QUERY_ROW_LIMIT", "11")
    app = create_app({"data": str(tmp_path / "d"), "query_time_limit": 3.0})
    settings = app.extensions["roboearth"].settings
    assert settings.query_row_limit == 11
    assert settings.query_time_limit == 3.0
    assert (tmp_path / "d" / "store").is_dir()
    app.extensions["roboearth"].close()
