"""Webhook subscriptions and deliveries in the knowledge base's terms: the address guard,
signatures, retries with backoff and the give-up limit (a real receiver on loopback)."""

from __future__ import annotations

import hashlib
import hmac
import time

import pytest

from kb.errors import BadInput, NotFound
from kb.knowledge import KnowledgeBase
from kb.mapping.octomap import octomap_from_voxels, write_bt
from kb.service.demo import hospital_room_voxels
from kb.service.environments import merge_octomap_update, register_environment
from kb.service.webhooks import (check_callback_url, create_subscription, list_deliveries,
                                 send_due_deliveries, signature, subscription_record)
from tests.test_changing_world_e2e import Receiver


@pytest.mark.parametrize("url", [
    "http://127.0.0.1:8000/hook", "http://localhost/hook", "http://10.1.2.3/", "http://192.168.0.7/",
    "http://172.16.5.4/", "http://169.254.169.254/latest/meta-data", "http://[::1]/", "http://0.0.0.0/",
    "http://[fe80::1]/", "http://100.64.0.1/",
])
def test_callbacks_to_private_addresses_are_refused(knowledge_base, url):
    with pytest.raises(BadInput) as error:
        check_callback_url(knowledge_base, url)
    assert error.value.code == "private_address"


@pytest.mark.parametrize("url", ["ftp://example.org/x", "http:///nohost", "http://user:pw@8.8.8.8/",
                                 "not a url", "http://8.8.8.8:99999/", "http://" + "a" * 3000])
def test_malformed_callbacks_are_refused(knowledge_base, url):
    with pytest.raises(BadInput) as error:
        check_callback_url(knowledge_base, url)
    assert error.value.code == "bad_url"


def test_public_addresses_pass_and_a_setting_allows_private_ones(knowledge_base, settings):
    assert check_callback_url(knowledge_base, "https://8.8.8.8/hook")[2] == ["8.8.8.8"]
    allowing = KnowledgeBase(settings.replace(webhook_allow_private=True), store=knowledge_base.store)
    assert check_callback_url(allowing, "http://127.0.0.1:9/hook")[2] == ["127.0.0.1"]


def test_the_signature_is_hmac_sha256_of_the_body():
    body = b'{"id": "1"}'
    assert signature("s3cret", body) == "sha256=" + hmac.new(b"s3cret", body, hashlib.sha256).hexdigest()


def test_subscriptions_are_checked_and_their_secret_is_shown_once(knowledge_base):
    with pytest.raises(BadInput, match="events"):
        create_subscription(knowledge_base, {"url": "https://8.8.8.8/", "events": ["map.deleted"]}, "me")
    with pytest.raises(BadInput, match="unknown field"):
        create_subscription(knowledge_base, {"url": "https://8.8.8.8/", "secret": "mine"}, "me")
    with pytest.raises(NotFound):
        create_subscription(knowledge_base, {"url": "https://8.8.8.8/", "environment": "nowhere"}, "me")
    made = create_subscription(knowledge_base, {"url": "https://8.8.8.8/"}, "me")
    assert len(made["secret"]) == 64 and made["owner"] == "me"
    assert "secret" not in subscription_record(knowledge_base, made["id"])
    # Nothing public SPARQL reads holds the secret.
    dump = knowledge_base.store.query("CONSTRUCT { ?s ?p ?o } WHERE { GRAPH ?g { ?s ?p ?o } }")
    assert all(made["secret"] not in str(term) for triple in dump for term in triple)


@pytest.fixture
def room_kb(settings):
    allowing = KnowledgeBase(settings.replace(webhook_allow_private=True, webhook_retry_base=0.05,
                                              webhook_max_attempts=3), in_memory=True)
    occupied, free, corner = hospital_room_voxels()
    register_environment(allowing, "room", octomap=write_bt(octomap_from_voxels(occupied, free, 0.05, corner)))
    yield allowing
    allowing.close()


def _box():
    occupied, free, corner = hospital_room_voxels()
    box = occupied & False
    box[80:84, 60:64, 3:6] = True
    return write_bt(octomap_from_voxels(box, box & False, 0.05, corner))


def _deliver_until_settled(knowledge_base, subscription_id, timeout=20.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        send_due_deliveries(knowledge_base)
        listed = list_deliveries(knowledge_base, subscription_id)
        if listed and all(d["state"] != "pending" for d in listed):
            return listed
        time.sleep(0.02)
    raise AssertionError(f"deliveries still pending: {list_deliveries(knowledge_base, subscription_id)}")


def test_a_receiver_that_always_fails_is_given_up_after_the_limit(room_kb):
    receiver = Receiver(failures=99)
    try:
        made = create_subscription(room_kb, {"url": receiver.url, "environment": "room"}, "me")
        merge_octomap_update(room_kb, "room", _box())
        started = time.monotonic()
        listed = _deliver_until_settled(room_kb, made["id"])
        assert [(d["state"], d["attempts"]) for d in listed] == [("failed", 3)]
        assert listed[0]["outcome"].startswith("500")
        assert list(receiver.attempts.values()) == [3]
        assert time.monotonic() - started >= 0.05 + 0.1  # backoff: 0.05 s, then 0.1 s
    finally:
        receiver.close()


def test_the_address_is_checked_again_at_delivery_time(room_kb, settings):
    receiver = Receiver()
    try:
        made = create_subscription(room_kb, {"url": receiver.url}, "me")
        merge_octomap_update(room_kb, "room", _box())
        # The same store, a process that does not allow private targets (or a host that
        # now resolves elsewhere): nothing is sent.
        strict = KnowledgeBase(settings.replace(webhook_max_attempts=1), store=room_kb.store)
        send_due_deliveries(strict)
        listed = list_deliveries(strict, made["id"])
        assert listed[0]["state"] == "failed" and "private" in listed[0]["outcome"]
        assert receiver.received == [] and receiver.attempts == {}
    finally:
        receiver.close()
