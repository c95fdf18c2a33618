"""Settings: one table, read from ROBOEARTH_* variables, each one documented."""

from __future__ import annotations

import pytest

from kb.errors import BadInput
from kb.settings import SETTINGS, Settings
from tests.conftest import REPOSITORY


def test_defaults_then_environment_then_overrides():
    settings = Settings.load({"query_row_limit": 7},
                             environ={"ROBOEARTH_QUERY_TIME_LIMIT": "2.5", "ROBOEARTH_QUERY_ROW_LIMIT": "9"})
    assert settings.query_time_limit == 2.5
    assert settings.query_row_limit == 7
    assert settings.data == "./roboearth-data"


@pytest.mark.parametrize("variable, value", [
    ("ROBOEARTH_QUERY_TIME_LIMIT", "soon"),
    ("ROBOEARTH_QUERY_TIME_LIMIT", "-1"),
    ("ROBOEARTH_OCCUPANCY_THRESHOLD", "1.5"),
    ("ROBOEARTH_BASE_IRI", "ftp://example.org/kb"),
])
def test_a_bad_value_is_a_clear_error(variable, value):
    with pytest.raises(BadInput) as caught:
        Settings.load(environ={variable: value})
    assert variable in caught.value.message and value in caught.value.message


def test_an_unknown_override_is_refused():
    with pytest.raises(BadInput):
        Settings.load({"query_limit": 3}, environ={})


@pytest.mark.parametrize("setting", SETTINGS, ids=lambda s: s.name)
def test_every_setting_is_documented_in_the_readme(setting):
    readme = (REPOSITORY / "README.md").read_text(encoding="utf-8")
    assert f"`{setting.env_var}`" in readme, f"README.md does not document {setting.env_var}"
