"""The web service and command line: thin adapters of :class:`kb.knowledge.KnowledgeBase`."""

from server.app import create_app

__all__ = ["create_app"]
