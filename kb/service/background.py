"""The background work of a server process: remaking maps, sending webhooks, expiring events.

Two daemon threads per process (when ``background_workers`` > 0): one (or more) takes
remaking jobs from the store (:func:`kb.service.remaking.run_next_job`), one sends due
webhook deliveries and drops expired events. Both read their work from the store, so
any number of processes can run them; a write in this process wakes them at once, and
otherwise they look every ``event_poll_interval`` seconds.
"""

from __future__ import annotations

import logging
import threading
import time

from kb.knowledge import KnowledgeBase

log = logging.getLogger(__name__)

#: Seconds between two passes that drop expired events.
_EXPIRY_INTERVAL = 60.0


class BackgroundWork:
    """The background threads of one knowledge base (one per process: ``component``)."""

    def __init__(self, knowledge_base: KnowledgeBase) -> None:
        self.kb = knowledge_base
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._lock = threading.Lock()

    def start(self) -> None:
        """Start the threads (once); nothing when ``background_workers`` is 0."""
        with self._lock:
            if self._threads or self.kb.settings.background_workers == 0:
                return
            for number in range(self.kb.settings.background_workers):
                self._threads.append(threading.Thread(target=self._loop, args=(self._remake_once,),
                                                      name=f"roboearth-remake-{number}", daemon=True))
            self._threads.append(threading.Thread(target=self._loop, args=(self._deliver_once,),
                                                  name="roboearth-deliver", daemon=True))
            for thread in self._threads:
                thread.start()

    def wake(self) -> None:
        """New work was stored: look now rather than at the next poll."""
        self._wake.set()

    def stop(self, timeout: float = 10.0) -> None:
        """End the threads (the knowledge base's ``close`` calls this first)."""
        self._stop.set()
        self._wake.set()
        for thread in self._threads:
            thread.join(timeout)

    close = stop

    def _loop(self, once) -> None:
        while not self._stop.is_set():
            try:
                busy = once()
            except Exception:  # noqa: BLE001 - a failing pass must not end the thread
                log.exception("background work failed")
                busy = False
            if not busy:
                self._wake.wait(self.kb.settings.event_poll_interval)
                self._wake.clear()

    def _remake_once(self) -> bool:
        from kb.service.remaking import run_next_job

        return run_next_job(self.kb)

    _expired_at = 0.0

    def _deliver_once(self) -> bool:
        from kb.service.events import drop_expired_events
        from kb.service.webhooks import send_due_deliveries

        if time.monotonic() - self._expired_at > _EXPIRY_INTERVAL:
            self._expired_at = time.monotonic()
            drop_expired_events(self.kb)
        return send_due_deliveries(self.kb) > 0


def background_work(knowledge_base: KnowledgeBase) -> BackgroundWork:
    """The one :class:`BackgroundWork` of ``knowledge_base``."""
    return knowledge_base.component(BackgroundWork)
