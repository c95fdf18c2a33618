"""The JSON API for robots: environments, robots, map requests, map downloads."""

from __future__ import annotations

from flask import Blueprint

api = Blueprint("api", __name__, url_prefix="/api")
