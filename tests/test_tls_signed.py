"""Acks and weights bound to their sender (issue 15, item 2): wire.signing, signed by wire.bus, checked by actors.

Access control is off on the hub here on purpose: the forger has reached the bus (or the hub lets it
through), and the receiver alone must refuse what storage or the learner did not sign.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from actors.cage import CageEnv
from actors.policies.agent import AgentPolicy, EnvSpec
from deploy.certs import write_certs
from learner.d4pg.config import AgentConfig
from learner.d4pg.learning import D4PGLearner
from learner.d4pg.weights import policy_to_safetensors
from tests import samples
from tests.cluster import wait_for
from tests.test_tls import KEYS, NS, Inbox, TlsCluster, tls_bus, until_seen
from wire import codec
from wire.access import ROLES
from wire.bus import (BusConfig, declare_data_publisher, open_session, put_data, reply_latest, sender_problem,
                      wait_until_matched)
from wire.messages import PolicyWeights
from wire.signing import SenderCheck, Signer, signed_bytes


@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("certs")
    write_certs(out, ROLES, ("localhost",))
    return out / "localhost"


@pytest.fixture(scope="module")
def other_certs(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("other")
    write_certs(out, ("storage",), ("localhost",))
    return out / "localhost"


def signer(folder: Path, role: str) -> Signer:
    return Signer(str(folder / f"{role}.pem"), str(folder / f"{role}.key"))


def test_tls_signature_binds_role_key_and_payload(certs, other_certs):
    check = SenderCheck(str(certs / "ca.pem"))
    key, payload = KEYS.ack("a0", "3" * 32), codec.encode(samples.ack("3" * 32))
    good = signer(certs, "storage").attachment(key, payload)
    assert check.problem(key, payload, good, "storage") is None
    assert "does not match" in check.problem(key, payload + b"x", good, "storage")  # another payload
    assert "does not match" in check.problem(KEYS.ack("a1", "3" * 32), payload, good, "storage")  # another actor's ack
    assert check.problem(key, payload, good, "learner") == "signed by storage, not learner"
    forged = signer(certs, "actor").attachment(key, payload)  # our CA, the wrong role
    assert check.problem(key, payload, forged, "storage") == "signed by actor, not storage"
    alien = signer(other_certs, "storage").attachment(key, payload)  # the right role from another CA
    assert "not issued by this cluster's CA" in check.problem(key, payload, alien, "storage")
    assert check.problem(key, payload, None, "storage") == "not signed"
    for junk in (b"FWS1", b"garbage" * 10, good[:40], good[:4] + b"\xff\xff" + good[6:]):
        assert check.problem(key, payload, junk, "storage"), junk  # refused, never raised
    # a certificate spliced onto another's signature does not pass either
    cert_len = int.from_bytes(forged[4:6], "big")
    spliced = good[:6 + int.from_bytes(good[4:6], "big")] + forged[6 + cert_len:]
    assert "does not match" in check.problem(key, payload, spliced, "storage")
    assert signed_bytes(key, payload).startswith(b"flywheel-sender/1\x00" + key.encode())


TINY = AgentConfig(recurrent=False, torso_dim=16, core_dim=16, embed_dim=8)


def test_tls_forged_weights_never_reach_an_agent_actor(certs, port):
    """Valid weights at version 10^15 from an actor's identity (signed by it, and unsigned) are refused by the
    agent policy, broadcast and late-joiner reply alike; the learner's v5 is taken. Without the check the
    forged version would shadow every real one."""
    data = policy_to_safetensors(D4PGLearner(TINY, seed=0))
    real = codec.encode(PolicyWeights.from_bytes("p", 5, 5, data))
    forged = codec.encode(PolicyWeights.from_bytes("p", 10**15, 10**15, data))
    key = KEYS.policy("p")
    spec = EnvSpec.of(CageEnv("lift_green", cameras=()))
    with open_session(tls_bus(certs, "storage", port, listen=True)), \
            open_session(tls_bus(certs, "learner", port, listen=False)) as learner, \
            open_session(tls_bus(certs, "actor", port, listen=False)) as forger, \
            open_session(tls_bus(certs, "actor", port, listen=False)) as actor:
        agent = AgentPolicy("p", actor, KEYS, fetch_timeout_s=0.5, env_spec=spec)
        forged_pub, real_pub = declare_data_publisher(forger, key), declare_data_publisher(learner, key)
        assert wait_until_matched(forged_pub, 10) and wait_until_matched(real_pub, 10)
        forged_pub.put(forged)  # signed, but with an actor's certificate
        forger.put(key, forged)  # not signed at all
        real_pub.put(real)  # signed by the learner (declare_data_publisher does it)
        wait_for(lambda: agent.rejected >= 2 and agent._pending is not None, 10, "two refusals and the real weights")
        agent.reset(0)
        assert agent.version == 5 and agent.rejected == 2

        # a late joiner asks for the latest: the forger's reply is refused, the learner's signed one taken
        forged_answer = forger.declare_queryable(key, lambda q: q.reply(q.key_expr, forged))
        assert wait_until_matched(actor.declare_querier(key), 10)
        late = AgentPolicy("p", actor, KEYS, fetch_timeout_s=2.0, env_spec=spec)
        assert (late.version, late.rejected) == (0, 1)
        forged_answer.undeclare()
        learner.declare_queryable(key, lambda q: reply_latest(q, real))  # the broadcast's signature, kept by wire.bus
        wait_for(lambda: [r for r in actor.get(key, timeout=1.0) if r.ok is not None
                          and sender_problem(actor, r.ok, "learner") is None], 10, "the learner's signed reply")
        late = AgentPolicy("p", actor, KEYS, fetch_timeout_s=2.0, env_spec=spec)
        assert (late.version, late.rejected) == (5, 0)


def test_tls_plain_sessions_sign_and_check_nothing(port):
    """Loopback development without certificates: no attachment is added, and every sample is accepted."""
    samples_seen = []
    inbox = Inbox()
    with open_session(BusConfig.loopback(port, namespace=NS)) as hub, \
            open_session(BusConfig.loopback(port, listen=False, namespace=NS)) as client:
        hub.declare_subscriber(KEYS.acks_for("a0"), lambda s: (samples_seen.append(s), inbox(s)))
        assert type(declare_data_publisher(client, KEYS.policy("p"))).__name__ == "Publisher"  # not wrapped
        until_seen(inbox, client, KEYS.ack("a0", "4" * 32), b"ack")
        assert samples_seen[0].attachment is None and sender_problem(hub, samples_seen[0], "storage") is None


@pytest.mark.slow
def test_tls_forged_ack_never_empties_an_actors_spool(certs, tmp_path):
    """`flywheel actor` over TLS: a `stored` Ack from an actor's identity (signed by it, then unsigned) leaves
    the episode in its spool, counted in `forged_acks`; storage's signed Ack then empties it. Without the
    check the first forged ack deletes the episode that no storage ever wrote."""
    c = TlsCluster(tmp_path)
    c.certs = certs
    ends = []
    with open_session(tls_bus(certs, "storage", c.port, listen=True, namespace="t")) as hub, \
            open_session(tls_bus(certs, "actor", c.port, listen=False, namespace="t")) as forger:
        hub.declare_subscriber("flywheel/t/episodes/a0/*/end", lambda s: ends.append(str(s.key_expr).split("/")[-2]))
        try:
            actor = c.actor("a0", 1, *c.flags("actor"), "--drain-timeout-s", "60", "--resend-after-s", "60")
            episode_id = wait_for(lambda: ends and ends[0], 120, "the actor's episode end")
            assert len(c.spool_files("a0")) == 1
            ack_key = f"flywheel/t/acks/a0/{episode_id}"
            ack = codec.encode(samples.ack(episode_id))
            put_data(forger, ack_key, ack)  # signed with the actor's own certificate
            forger.put(ack_key, ack)  # unsigned

            def status() -> dict | None:
                for reply in hub.get("flywheel/t/status/actor/a0", timeout=2.0):
                    if reply.ok is not None:
                        return json.loads(reply.ok.payload.to_bytes())
                return None  # the actor has exited: it took an ack and drained its spool

            # an event either way: both forged acks refused, or the episode let go of (and the actor gone)
            wait_for(lambda: (s := status()) is None or s["in_spool"] == 0 or s.get("forged_acks", 0) >= 2, 30,
                     "the actor to act on the forged acks")
            assert len(c.spool_files("a0")) == 1, "a forged ack deleted the spooled episode"
            put_data(hub, ack_key, ack)  # storage's own, signed
            assert actor.wait(timeout=60) == 0, c.log("a0")[-3000:]
            assert c.spool_files("a0") == []
            assert "ignored an ack" in c.log("a0")
        finally:
            c.stop_all()

