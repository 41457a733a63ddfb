"""NES records carry who wrote them (issue 15, item 2): the signer's role, checked by storage above Zenoh.

A real storage service on a thread over `tls/127.0.0.1` and client sessions holding each role's
certificate (no access control at the hub, so what is tested is storage's own check). Every episode
message and `nes/record` request is signed by its session (wire.bus); storage records the signer's
role with what it stores, refuses a signer whose role may not write it, and binds an episode to the
certificate that sent its first message. `pytest -k tls` selects these.
"""

from __future__ import annotations

import argparse
import io
import threading
from contextlib import contextmanager
from pathlib import Path

import pytest
import zenoh

from deploy.certs import write_certs
from storage_service.config import StorageConfig
from storage_service.query_cli import query_main
from storage_service.service import StorageService, open_store
from tests import samples
from tests.cluster import wait_for
from tests.test_episode_conflicts import content_sha256, real_episode
from tests.test_tls import tls_bus
from wire import codec
from wire.access import ROLES
from wire.bus import BusConfig, open_session, put_data
from wire.keys import Keys
from wire.messages import AckStatus, EpisodeStart, StepBatch
from wire.nes import NesClient, NesError

NS = "writers"
KEYS = Keys(NS)
ACTOR = "actor-0"


@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> Path:
    """One CA; every role's certificate for localhost, and a second actor certificate (another host's)."""
    out = tmp_path_factory.mktemp("certs")
    write_certs(out, ROLES, ("localhost",), identities=("actor:actor-0", "actor:actor-9"))
    write_certs(out, ("actor",), ("127.0.0.1",))
    return out


def episode_key(msg) -> str:
    if isinstance(msg, EpisodeStart):
        return KEYS.episode_start(ACTOR, msg.episode_id)
    if isinstance(msg, StepBatch):
        return KEYS.episode_steps(ACTOR, msg.episode_id, msg.batch_index)
    return KEYS.episode_end(ACTOR, msg.episode_id)


@contextmanager
def tls_storage(certs: Path, port: int, data_dir: Path, **values):
    bus = tls_bus(certs / "localhost", "storage", port, listen=True, namespace=NS,
                  access_control=values.pop("access_control", False))
    config = StorageConfig(bus=bus, data_dir=data_dir, **values)
    stop = threading.Event()
    with open_session(config.bus) as session:
        metadata = open_store(config)
        service = StorageService(config, session, metadata)
        thread = threading.Thread(target=service.run, args=(stop,))
        thread.start()
        try:
            yield service
        finally:
            stop.set()
            thread.join(timeout=30)
            service.close()
            metadata.close()


def client(certs: Path, role: str, port: int, host: str = "localhost"):
    return open_session(tls_bus(certs / host, role, port, listen=False, namespace=NS))


def wait_visible(session: zenoh.Session) -> None:
    wait_for(lambda: any(r.ok is not None for r in session.liveliness().get(f"{KEYS.prefix}/alive/storage/*", timeout=1.0)),
             20, "storage to be visible")


def acks(session: zenoh.Session) -> zenoh.Subscriber:
    return session.declare_subscriber(KEYS.acks_for(ACTOR), zenoh.handlers.FifoChannel(64))


def next_ack(sub, timeout_s: float = 15.0):
    sample = wait_for(sub.try_recv, timeout_s, "an ack", interval_s=0.01)
    return codec.decode(sample.payload.to_bytes())


def rows(service: StorageService, sql: str) -> list[tuple]:
    return service.metadata.query(sql).rows


def test_tls_the_signers_role_is_recorded_and_flywheel_query_selects_by_it(certs, port, tmp_path):
    eid = samples.episode_id(600)
    with tls_storage(certs, port, tmp_path / "nes") as service, client(certs, "actor", port) as actor, \
            client(certs, "reward", port) as reward, client(certs, "reader", port) as reader:
        for session in (actor, reward, reader):
            wait_visible(session)
        sub = acks(actor)
        for msg in real_episode(eid):
            put_data(actor, episode_key(msg), codec.encode(msg))  # signed with the actor's certificate
        assert next_ack(sub).status == AckStatus.STORED
        assert NesClient(reward, KEYS).record(samples.reward_model(version=2)) == "stored"
        assert NesClient(reward, KEYS).record(samples.annotation(episode_id=eid, version=2)) == "stored"
        assert NesClient(reader, KEYS).record(samples.sketch(episode_id=eid)) == "stored"  # the sketch UI's role
        with pytest.raises(NesError, match="not actor"):  # an actor's identity recording a reward model v999
            NesClient(actor, KEYS).record(samples.reward_model(version=999))
        assert rows(service, "SELECT writer_role FROM episodes") == [("actor",)]
        assert rows(service, "SELECT version, writer_role FROM reward_models") == [(2, "reward")]
        assert rows(service, "SELECT writer_role FROM reward_annotations") == [("reward",)]
        assert rows(service, "SELECT annotator, writer_role FROM reward_sketches") == [("ann-1", "reader")]
        out = io.StringIO()
        args = argparse.Namespace(sql="SELECT episode_id, writer_role FROM episodes WHERE writer_role = 'actor'",
                                  data_dir=str(tmp_path / "nes"), db=None, format="csv", max_rows=10, max_bytes=1 << 20)
        assert query_main(args, out) == 0
        assert out.getvalue().splitlines() == ["episode_id,writer_role", f"{eid},actor"]


def test_tls_another_certificate_cannot_finish_an_actors_episode(certs, port, tmp_path):
    """The real actor's start and batch 0, then a peer with another actor certificate (and then unsigned)
    sends a short last batch and an end: both refused as `sender`; the real episode is stored whole."""
    eid = samples.episode_id(601)
    real = real_episode(eid)
    forged = [samples.batch(eid=eid, first_step=4, n=2, last=True, seed=99),
              samples.end(eid=eid, num_steps=6, num_batches=2, total_reward=100.0)]
    with tls_storage(certs, port, tmp_path / "nes") as service, client(certs, "actor", port) as actor, \
            client(certs, "actor", port, host="127.0.0.1") as forger:
        for session in (actor, forger):
            wait_visible(session)
        sub = acks(actor)
        for msg in real[:2]:
            put_data(actor, episode_key(msg), codec.encode(msg))
        wait_for(lambda: service.status()["partial_episodes"] == 1, 10, "the real start and batch 0 held")
        for msg in forged:
            put_data(forger, episode_key(msg), codec.encode(msg))  # signed, but by another certificate
            forger.put(episode_key(msg), codec.encode(msg))  # not signed at all
        wait_for(lambda: service.status()["rejected_by_reason"].get("sender", 0) == 4, 10, "4 forged messages refused")
        for msg in real[2:]:
            put_data(actor, episode_key(msg), codec.encode(msg))
        ack = next_ack(sub)
        assert ack.status == AckStatus.STORED
        assert rows(service, "SELECT num_steps, content_sha256, writer_role FROM episodes") == [
            (12, content_sha256(real), "actor")]


# --- process certificates: one actor cannot put episodes under another's id --------------------------------


def test_tls_a_process_certificate_names_its_actor_and_the_sender_carries_it(certs):
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    from wire.signing import SenderCheck, Signer

    pem = (certs / "localhost" / "actor@actor-9.pem").read_bytes()
    subject = x509.load_pem_x509_certificate(pem).subject
    assert [a.value for a in subject.get_attributes_for_oid(NameOID.COMMON_NAME)] == ["actor"]  # the ACL's subject
    assert [a.value for a in subject.get_attributes_for_oid(NameOID.USER_ID)] == ["actor-9"]
    key, payload = KEYS.episode_start("actor-9", "4" * 32), b"payload"
    folder = certs / "localhost"
    check = SenderCheck(str(folder / "ca.pem"))
    mine = Signer(str(folder / "actor@actor-9.pem"), str(folder / "actor@actor-9.key")).attachment(key, payload)
    role_wide = Signer(str(folder / "actor.pem"), str(folder / "actor.key")).attachment(key, payload)
    assert (check.sender(key, payload, mine).role, check.sender(key, payload, mine).identity) == ("actor", "actor-9")
    assert check.sender(key, payload, role_wide).identity == ""
    assert check.problem(key, payload, mine, "actor") is None


@pytest.mark.parametrize("text", ["actor", "storage:s1", "learner:x", "actor:", "actor:a/b", "actor:" + "x" * 65])
def test_tls_process_certificate_ids_that_do_not_fit_are_refused(tmp_path, text):
    with pytest.raises(ValueError, match="ROLE:ID|the id must match"):
        write_certs(tmp_path / "c", ("actor",), ("localhost",), identities=(text,))
    assert not (tmp_path / "c").exists() or not any((tmp_path / "c").rglob("*@*"))


def test_tls_a_process_certificate_puts_only_under_its_own_actor_id(certs, port, tmp_path):
    """Through the hub's access control (CN=actor passes the role rules): actor-9's own certificate puts a
    whole real episode under actor-0's id: every message refused as `sender`, no ack, nothing stored. The
    same episode from actor-0's own certificate is stored, and the role-wide certificate still puts under
    any id on a storage that does not require identities."""
    eid, other = samples.episode_id(602), samples.episode_id(603)
    with tls_storage(certs, port, tmp_path / "nes", access_control=True) as service, \
            client(certs, "actor@actor-9", port) as impostor, client(certs, "actor@actor-0", port) as actor, \
            client(certs, "actor", port) as role_wide:
        for session in (impostor, actor, role_wide):
            wait_visible(session)
        sub = acks(actor)
        episode = real_episode(eid)
        for msg in episode:
            put_data(impostor, episode_key(msg), codec.encode(msg))  # signed by actor-9, under actor-0's keys
        wait_for(lambda: service.status()["rejected_by_reason"].get("sender", 0) == len(episode), 10,
                 "every message of actor-9's episode under actor-0 refused")
        assert service.status()["partial_episodes"] == 0 and rows(service, "SELECT count(*) FROM episodes") == [(0,)]
        for msg in episode:
            put_data(actor, episode_key(msg), codec.encode(msg))
        assert next_ack(sub).status == AckStatus.STORED
        for msg in real_episode(other):
            put_data(role_wide, episode_key(msg), codec.encode(msg))
        assert next_ack(sub).status == AckStatus.STORED
        assert sorted(rows(service, "SELECT episode_id, actor_id FROM episodes")) == sorted(
            [(eid, ACTOR), (other, ACTOR)])


def test_tls_require_identity_refuses_role_wide_certificates(certs, port, tmp_path):
    eid = samples.episode_id(604)
    with tls_storage(certs, port, tmp_path / "nes", require_identity=True) as service, \
            client(certs, "actor", port) as role_wide, client(certs, "actor@actor-0", port) as actor:
        for session in (role_wide, actor):
            wait_visible(session)
        sub = acks(actor)
        episode = real_episode(eid)
        put_data(role_wide, episode_key(episode[0]), codec.encode(episode[0]))
        wait_for(lambda: service.status()["rejected_by_reason"].get("sender", 0) == 1, 10, "the role-wide start refused")
        for msg in episode:
            put_data(actor, episode_key(msg), codec.encode(msg))
        assert next_ack(sub).status == AckStatus.STORED
        assert rows(service, "SELECT num_steps, writer_role FROM episodes") == [(12, "actor")]
    with pytest.raises(ValueError, match="needs certificates"):
        StorageConfig(bus=BusConfig(listen=(f"tcp/127.0.0.1:{port}",)), require_identity=True)
