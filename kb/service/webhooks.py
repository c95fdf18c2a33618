"""Webhooks: subscriptions to events, and their signed, retried deliveries.

A subscription (``<{base}subscriptions/{id}>``) names a callback URL, the event types it
wants and optionally one environment. Its secret is never stored: it is
HMAC-SHA256(the service's webhook key, the subscription id), the key a file beside the
store (like the write tokens), so nothing public SPARQL can read reveals it. It is shown
once, when the subscription is made.

Each event makes one delivery graph per matching subscription in the event's own
transaction (:func:`delivery_graphs`), holding the exact body to send. The background
worker sends due deliveries (:func:`send_due_deliveries`), never a web request's thread:
a POST of the body with ``X-RoboEarth-Signature: sha256=HEX`` (HMAC-SHA256 of the body
with the secret), retried after ``webhook_retry_base * 2**(attempt - 1)`` seconds when
the answer is not 2xx, and marked failed after ``webhook_max_attempts`` attempts.

Callback URLs that reach loopback, link-local, private or otherwise non-global
addresses are refused unless ``webhook_allow_private`` is set: the host is resolved and
every address checked when the subscription is made, and again at each delivery, where
the connection goes to the very address just checked (no second lookup to rebind).
"""

from __future__ import annotations

import hashlib
import hmac
import http.client
import ipaddress
import os
import secrets
import socket
import ssl
import time
from pathlib import Path
from urllib.parse import urlsplit

from rdflib import Literal, URIRef
from rdflib.namespace import PROV, RDF, RDFS

from kb.errors import BadInput, NotFound
from kb.knowledge import KnowledgeBase
from kb.literals import double, integer, now_literal
from kb.store import Triple
from kb.vocab import RE

#: Longest callback URL accepted.
MAX_URL_LENGTH = 2000
#: Seconds a delivery's connection and answer may take.
DELIVERY_TIMEOUT = 5.0
#: Bytes of a receiver's answer kept as the outcome.
OUTCOME_CHARS = 200


def _webhook_key(knowledge_base: KnowledgeBase) -> bytes:
    path = Path(knowledge_base.settings.data) / "webhook-key"
    try:
        return path.read_bytes()
    except FileNotFoundError:
        path.parent.mkdir(parents=True, exist_ok=True)
        try:
            descriptor = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        except FileExistsError:  # another thread or process made it first
            return path.read_bytes()
        with os.fdopen(descriptor, "wb") as out:
            out.write(secrets.token_bytes(32))
        return path.read_bytes()


def subscription_secret(knowledge_base: KnowledgeBase, subscription_id: str) -> str:
    """The secret deliveries of ``subscription_id`` are signed with."""
    return hmac.new(_webhook_key(knowledge_base), subscription_id.encode(), hashlib.sha256).hexdigest()


def signature(secret: str, body: bytes) -> str:
    """The ``X-RoboEarth-Signature`` header value of ``body``: ``sha256=`` and the hex HMAC."""
    return "sha256=" + hmac.new(secret.encode(), body, hashlib.sha256).hexdigest()


# -- the address guard ----------------------------------------------------------------

def check_callback_url(knowledge_base: KnowledgeBase, url: object) -> tuple[str, int, list[str]]:
    """The host, port and vetted addresses of a callback URL.

    Raises
    ------
    BadInput
        Not an absolute http(s) URL with a host, credentials in it, a host that does not
        resolve, or one that resolves to an address that is not public
        (``webhook_allow_private`` lifts the last rule).
    """
    if not isinstance(url, str) or not url or len(url) > MAX_URL_LENGTH:
        raise BadInput(f"url must be an http(s) URL of at most {MAX_URL_LENGTH} characters",
                       code="bad_url")
    parts = urlsplit(url)
    if parts.scheme not in ("http", "https") or not parts.hostname:
        raise BadInput(f"url must be an absolute http or https URL, got {url[:80]!r}", code="bad_url")
    if parts.username or parts.password:
        raise BadInput("url must not hold credentials", code="bad_url")
    try:
        port = parts.port or (443 if parts.scheme == "https" else 80)
    except ValueError:
        raise BadInput(f"url has a bad port: {url[:80]!r}", code="bad_url") from None
    try:
        found = socket.getaddrinfo(parts.hostname, port, type=socket.SOCK_STREAM)
    except (socket.gaierror, UnicodeError):
        raise BadInput(f"the url's host {parts.hostname[:80]!r} does not resolve", code="bad_url") from None
    addresses = sorted({info[4][0] for info in found})
    if not knowledge_base.settings.webhook_allow_private:
        for address in addresses:
            ip = ipaddress.ip_address(address.split("%", 1)[0])
            if not ip.is_global or ip.is_multicast:
                raise BadInput(f"the url's host {parts.hostname[:80]!r} resolves to {address}, a "
                               "loopback, link-local, private or reserved address; callbacks must "
                               "reach public addresses (setting ROBOEARTH_WEBHOOK_ALLOW_PRIVATE)",
                               code="private_address")
    return parts.hostname, port, addresses


# -- subscriptions ----------------------------------------------------------------------

def create_subscription(knowledge_base: KnowledgeBase, body: object, owner: str) -> dict:
    """Store a subscription from ``{"url", "events" (optional: all), "environment"
    (optional: all)}`` made by token ``owner``; the answer holds the secret, once.

    Raises
    ------
    BadInput
        A bad field (named), a refused URL.
    NotFound
        The environment does not exist.
    """
    from kb.service.environments import environment_facts
    from kb.service.events import EVENT_TYPES

    if not isinstance(body, dict):
        raise BadInput("the subscription must be a JSON object", code="bad_request_body")
    unknown = sorted(set(body) - {"url", "events", "environment"})
    if unknown:
        raise BadInput(f"unknown field(s): {', '.join(unknown)}; expected url, events, environment",
                       code="unknown_field")
    url = body.get("url")
    check_callback_url(knowledge_base, url)
    events = body.get("events", list(EVENT_TYPES))
    if (not isinstance(events, list) or not events
            or any(not isinstance(e, str) or e not in EVENT_TYPES for e in events)):
        raise BadInput(f"events must be a non-empty list of: {', '.join(EVENT_TYPES)}", code="bad_events")
    environment = None
    if body.get("environment") is not None:
        if not isinstance(body["environment"], str):
            raise BadInput("environment must be a uid", code="bad_field")
        environment = environment_facts(knowledge_base, body["environment"])["iri"]
    subscription_id = secrets.token_hex(16)
    iri = URIRef(knowledge_base.iri("subscriptions", subscription_id))
    agent = URIRef(f"{iri}#owner")
    triples: list[Triple] = [
        (iri, RDF.type, RE.Subscription),
        (iri, RE.uid, Literal(subscription_id)),
        (iri, RE.callbackUrl, Literal(url)),
        (iri, RE.eventTypes, Literal(" ".join(sorted(set(events))))),
        (iri, PROV.generatedAtTime, now_literal()),
        (iri, PROV.wasAttributedTo, agent),
        (agent, RDF.type, PROV.Agent),
        (agent, RDFS.label, Literal(owner)),
    ]
    if environment is not None:
        triples.append((iri, RE.aboutEnvironment, URIRef(environment)))
    knowledge_base.store.replace_graph(str(iri), triples)
    return subscription_record(knowledge_base, subscription_id) | {
        "secret": subscription_secret(knowledge_base, subscription_id)}


def _subscription_json(knowledge_base: KnowledgeBase, row: dict) -> dict:
    environment = row.get("environment")
    return {"id": knowledge_base.uid_of(str(row["subscription"]), "subscriptions"),
            "url": str(row["url"]), "events": str(row["events"]).split(),
            "environment": knowledge_base.uid_of(str(environment), "environments") if environment else None,
            "owner": str(row["owner"]) if "owner" in row else None, "created": str(row["created"])}


def subscription_record(knowledge_base: KnowledgeBase, subscription_id: str) -> dict:
    """A subscription as the API shows it (never its secret).

    Raises
    ------
    NotFound
        No subscription has that id.
    """
    iri = knowledge_base.iri("subscriptions", subscription_id)
    for row in knowledge_base.run("subscriptions", subscription=URIRef(iri)):
        return _subscription_json(knowledge_base, row)
    raise NotFound(f"no subscription {subscription_id!r}")


def list_subscriptions(knowledge_base: KnowledgeBase) -> list[dict]:
    return [_subscription_json(knowledge_base, row) for row in knowledge_base.run("subscriptions")]


def delete_subscription(knowledge_base: KnowledgeBase, subscription_id: str) -> None:
    """Remove a subscription; its pending deliveries are dropped when next due."""
    subscription_record(knowledge_base, subscription_id)
    knowledge_base.store.drop_graph(knowledge_base.iri("subscriptions", subscription_id))


# -- deliveries ---------------------------------------------------------------------------

def delivery_graphs(knowledge_base: KnowledgeBase, event_id: str, event_type: str,
                    environment: str, body: str) -> dict[str, list[Triple]]:
    """One pending delivery graph per subscription that wants this event."""
    graphs = {}
    for row in knowledge_base.run("subscriptions"):
        if event_type not in str(row["events"]).split():
            continue
        if "environment" in row and str(row["environment"]) != environment:
            continue
        subscription = str(row["subscription"])
        delivery_id = hashlib.sha256(f"{subscription} {event_id}".encode()).hexdigest()[:32]
        iri = URIRef(knowledge_base.iri("deliveries", delivery_id))
        graphs[str(iri)] = [
            (iri, RDF.type, RE.Delivery),
            (iri, RE.uid, Literal(delivery_id)),
            (iri, RE.forSubscription, URIRef(subscription)),
            (iri, RE.eventId, Literal(event_id)),
            (iri, RE.eventType, Literal(event_type)),
            (iri, RE.payload, Literal(body)),
            (iri, RE.deliveryState, Literal("pending")),
            (iri, RE.attempts, integer(0)),
            (iri, RE.notBefore, double(0.0)),
        ]
    return graphs


def list_deliveries(knowledge_base: KnowledgeBase, subscription_id: str) -> list[dict]:
    """Every delivery of a subscription, oldest event first.

    Raises
    ------
    NotFound
        No subscription has that id.
    """
    subscription_record(knowledge_base, subscription_id)
    iri = URIRef(knowledge_base.iri("subscriptions", subscription_id))
    return [{"id": knowledge_base.uid_of(str(row["delivery"]), "deliveries"),
             "event": str(row["eventId"]), "state": str(row["state"]),
             "attempts": int(row["attempts"].toPython()),
             "next_attempt": float(row["notBefore"].toPython()) if str(row["state"]) == "pending" else None,
             "outcome": str(row["outcome"]) if "outcome" in row else None}
            for row in knowledge_base.run("deliveries", subscription=iri)]


def send_due_deliveries(knowledge_base: KnowledgeBase, limit: int = 50) -> int:
    """Send the pending deliveries that are due (at most ``limit``); return how many were
    attempted. Each outcome is written back at once."""
    now = time.time()
    due = [row for row in knowledge_base.run("deliveries", state=Literal("pending"))
           if float(row["notBefore"].toPython()) <= now][:limit]
    for row in due:
        _attempt(knowledge_base, row)
    return len(due)


def _attempt(knowledge_base: KnowledgeBase, row: dict) -> None:
    iri = str(row["delivery"])
    with knowledge_base.writing:  # claim: still pending and due, then push its time on
        triples = list(knowledge_base.run("graph", graph=URIRef(iri)))
        facts = {p: o for _, p, o in triples}
        if str(facts.get(RE.deliveryState)) != "pending" or float(facts[RE.notBefore].toPython()) > time.time():
            return
        attempts = int(facts[RE.attempts].toPython()) + 1
        # Another worker seeing this delivery now finds it not yet due.
        _write_delivery(knowledge_base, iri, triples, "pending", attempts - 1,
                        time.time() + DELIVERY_TIMEOUT * 2, facts.get(RE.outcome))
    subscription = str(facts[RE.forSubscription])
    subscription_id = knowledge_base.uid_of(subscription, "subscriptions")
    rows = knowledge_base.run("subscriptions", subscription=URIRef(subscription))
    if not len(rows):
        _write_delivery(knowledge_base, iri, triples, "failed", attempts - 1, 0.0,
                        "the subscription was deleted")
        return
    body = str(facts[RE.payload]).encode("utf-8")
    headers = {"Content-Type": "application/json", "User-Agent": "roboearth-webhooks",
               "X-RoboEarth-Event": str(facts[RE.eventType]),
               "X-RoboEarth-Delivery": knowledge_base.uid_of(iri, "deliveries"),
               "X-RoboEarth-Signature": signature(subscription_secret(knowledge_base, subscription_id), body)}
    try:
        status, outcome = post(knowledge_base, str(rows.rows[0]["url"]), body, headers)
        delivered = 200 <= status < 300
    except (OSError, http.client.HTTPException, BadInput) as error:
        delivered, outcome = False, f"{type(error).__name__}: {error}"[:OUTCOME_CHARS]
    settings = knowledge_base.settings
    if delivered:
        state, not_before = "delivered", 0.0
    elif attempts >= settings.webhook_max_attempts:
        state, not_before = "failed", 0.0
    else:
        state, not_before = "pending", time.time() + settings.webhook_retry_base * 2 ** (attempts - 1)
    _write_delivery(knowledge_base, iri, triples, state, attempts, not_before, outcome)


def _write_delivery(knowledge_base: KnowledgeBase, iri: str, triples: list[Triple], state: str,
                    attempts: int, not_before: float, outcome) -> None:
    node = URIRef(iri)
    changing = {RE.deliveryState, RE.attempts, RE.notBefore, RE.outcome}
    kept = [t for t in triples if t[1] not in changing]
    kept += [(node, RE.deliveryState, Literal(state)), (node, RE.attempts, integer(attempts)),
             (node, RE.notBefore, double(not_before))]
    if outcome is not None:
        kept.append((node, RE.outcome, Literal(str(outcome))))
    knowledge_base.store.replace_graph(iri, kept)


def post(knowledge_base: KnowledgeBase, url: str, body: bytes, headers: dict) -> tuple[int, str]:
    """POST ``body`` to ``url`` after checking its host again, connecting to the address
    just checked; return the status and the start of the answer.

    Raises
    ------
    BadInput
        The URL is refused now (see :func:`check_callback_url`).
    OSError, http.client.HTTPException
        The connection or the exchange failed.
    """
    host, port, addresses = check_callback_url(knowledge_base, url)
    parts = urlsplit(url)
    path = (parts.path or "/") + (f"?{parts.query}" if parts.query else "")
    connection = _PinnedConnection(host, port, addresses[0], https=parts.scheme == "https")
    try:
        connection.request("POST", path, body=body, headers=headers)
        answer = connection.getresponse()
        text = answer.read(OUTCOME_CHARS).decode("utf-8", "replace")
        return answer.status, f"{answer.status} {text}".strip()[:OUTCOME_CHARS]
    finally:
        connection.close()


class _PinnedConnection(http.client.HTTPConnection):
    """An HTTP(S) connection to one given address, with the URL's host in ``Host`` and,
    for https, in the certificate check."""

    def __init__(self, host: str, port: int, address: str, *, https: bool) -> None:
        super().__init__(host, port, timeout=DELIVERY_TIMEOUT)
        self._address = address
        self._https = https

    def connect(self) -> None:
        self.sock = socket.create_connection((self._address, self.port), self.timeout)
        if self._https:
            self.sock = ssl.create_default_context().wrap_socket(self.sock, server_hostname=self.host)
