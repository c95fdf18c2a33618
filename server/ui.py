"""The web pages for people."""

from __future__ import annotations

from flask import Blueprint, render_template

from server.app import current_kb

ui = Blueprint("ui", __name__)


@ui.get("/")
def home():
    knowledge_base = current_kb()
    counts = {
        "environments": len(knowledge_base.run("environments")),
        "robots": len(knowledge_base.run("robots")),
    }
    return render_template("home.html", counts=counts)
