"""The web service and command line: thin adapters of :class:`kb.knowledge.KnowledgeBase`."""

__all__ = ["create_app"]


def __getattr__(name: str):
    # Lazy, so that command-line tools that never serve (``roboearth extract``) do not
    # pay for importing Flask and the store.
    if name == "create_app":
        from server.app import create_app

        return create_app
    raise AttributeError(f"module 'server' has no attribute {name!r}")
