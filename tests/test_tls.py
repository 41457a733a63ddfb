"""Transport security (issue 15, item 1): `flywheel certs`, mutual TLS, user/password and access control.

Real Zenoh sessions over `tls/127.0.0.1:<free port>` in-process, and real `flywheel` processes for the
storage service over TLS. Only loopback addresses. `pytest -k 'tls or access_control'` selects these.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import threading
from pathlib import Path

import pytest
import zenoh
from cryptography import x509
from cryptography.x509.oid import NameOID

from deploy import cli, up
from deploy.certs import write_certs
from tests.cluster import FLYWHEEL, ROOT, Cluster, sqlite_rows, wait_for
from wire.access import ROLES
from wire.bus import BusConfig, BusSecurityError, free_port, open_session, put_data
from wire.cli import add_bus_arguments, bus_config
from wire.errors import WireError
from wire.keys import Keys

NS = "sec"
KEYS = Keys(NS)


@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> Path:
    """One CA with every role's certificate for localhost (127.0.0.1 and ::1)."""
    out = tmp_path_factory.mktemp("certs")
    write_certs(out, ROLES, ("localhost",))
    return out / "localhost"


@pytest.fixture(scope="module")
def other_certs(tmp_path_factory) -> Path:
    """A second, unrelated CA: its certificates must not get in."""
    out = tmp_path_factory.mktemp("other")
    write_certs(out, ("actor", "storage"), ("localhost",))
    return out / "localhost"


def tls_bus(certs: Path, role: str, port: int, *, listen: bool, **values) -> BusConfig:
    endpoint = (f"tls/127.0.0.1:{port}",)
    mode = values.pop("mode", "router" if listen else "client")
    values.setdefault("namespace", NS)
    return BusConfig(mode=mode, listen=endpoint if listen else (), connect=() if listen else endpoint,
                     tls_ca=str(certs / "ca.pem"), tls_cert=str(certs / f"{role}.pem"), tls_key=str(certs / f"{role}.key"),
                     **values)


class Inbox:
    """Samples of one subscriber, with a wait on a predicate (no sleeps)."""

    def __init__(self) -> None:
        self.samples: list[tuple[str, bytes]] = []
        self._changed = threading.Condition()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self._changed:
            self.samples.append((str(sample.key_expr), sample.payload.to_bytes()))
            self._changed.notify_all()

    def wait(self, predicate, timeout_s: float = 10.0) -> bool:
        with self._changed:
            return self._changed.wait_for(lambda: predicate(self.samples), timeout_s)


def has(key: str, payload: bytes):
    return lambda samples: (key, payload) in samples


def until_seen(inbox: Inbox, session: zenoh.Session, key: str, payload: bytes, timeout_s: float = 15.0) -> None:
    """Put `payload` until `inbox` has it: a subscription reaches a new client a moment after it opens."""
    deadline = threading.Event()
    timer = threading.Timer(timeout_s, deadline.set)
    timer.start()
    try:
        while not inbox.wait(has(key, payload), 0.2):
            assert not deadline.is_set(), f"{payload!r} on {key} never arrived"
            put_data(session, key, payload)
    finally:
        timer.cancel()


# --- flywheel certs ---------------------------------------------------------------------------------


def test_tls_certs_name_their_role_and_hosts_and_reuse_the_ca(tmp_path, capsys):
    assert cli.main(["certs", "--out", str(tmp_path), "--hosts", "localhost", "10.9.8.7", "node1.lab"]) == 0
    ca = x509.load_pem_x509_certificate((tmp_path / "ca.pem").read_bytes())
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    expected_sans = {"localhost": {"localhost", "127.0.0.1", "::1"}, "10.9.8.7": {"10.9.8.7"}, "node1.lab": {"node1.lab"}}
    for host, sans in expected_sans.items():
        assert (tmp_path / host / "ca.pem").read_bytes() == (tmp_path / "ca.pem").read_bytes()
        for role in ROLES:
            cert = x509.load_pem_x509_certificate((tmp_path / host / f"{role}.pem").read_bytes())
            cert.verify_directly_issued_by(ca)
            assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == role
            san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
            assert {str(v) for v in san.get_values_for_type(x509.DNSName)} | {
                str(v) for v in san.get_values_for_type(x509.IPAddress)} == sans
            assert (tmp_path / host / f"{role}.key").stat().st_mode & 0o077 == 0  # private keys: owner only
    assert (tmp_path / "ca.key").stat().st_mode & 0o077 == 0
    before = (tmp_path / "ca.pem").read_bytes()
    assert cli.main(["certs", "--out", str(tmp_path), "--roles", "actor", "--hosts", "node2.lab"]) == 0
    assert (tmp_path / "ca.pem").read_bytes() == before, "a second run must sign with the same CA"
    new = x509.load_pem_x509_certificate((tmp_path / "node2.lab" / "actor.pem").read_bytes())
    new.verify_directly_issued_by(ca)
    assert not (tmp_path / "node2.lab" / "storage.pem").exists()
    assert cli.main(["certs", "--out", str(tmp_path), "--roles", "admin"]) == 2
    assert "unknown role 'admin'" in capsys.readouterr().err


# --- the config ----------------------------------------------------------------------------------------


def test_tls_bus_config_writes_zenoh_tls_usrpwd_and_access_control(certs):
    cfg = tls_bus(certs, "storage", 7447, listen=True, users_file="/etc/users", access_control=True)
    z = cfg.to_zenoh()
    tls = json.loads(z.get_json("transport/link/tls"))
    assert tls["root_ca_certificate"] == str(certs / "ca.pem")
    assert tls["listen_certificate"] == tls["connect_certificate"] == str(certs / "storage.pem")
    assert tls["listen_private_key"] == tls["connect_private_key"] == str(certs / "storage.key")
    assert tls["enable_mtls"] is True and tls["verify_name_on_connect"] is True
    assert json.loads(z.get_json("transport/auth/usrpwd/dictionary_file")) == "/etc/users"
    acl = json.loads(z.get_json("access_control"))
    assert acl["enabled"] and acl["default_permission"] == "deny"
    subjects = {s["id"]: s for s in acl["subjects"]}
    assert (subjects["actor"]["cert_common_names"], subjects["actor"]["usernames"]) == (["actor"], ["actor"])
    denied = {p["id"]: set(p["subjects"]) for p in acl["policies"]}
    assert denied["policy"] == set(ROLES) - {"learner"}
    assert denied["episodes"] == set(ROLES) - {"actor", "teleop"}
    assert denied["acks"] == denied["nes-answers"] == set(ROLES) - {"storage"}
    assert denied["readers-put-nothing"] == {"reader"} and denied["nes-record"] == {"actor", "teleop"}
    rules = {r["id"]: r for r in acl["rules"]}
    assert rules["policy"]["key_exprs"] == [f"flywheel/{NS}/policy/*"] and rules["policy"]["permission"] == "deny"
    assert rules["namespace"]["key_exprs"] == [f"flywheel/{NS}/**"] and rules["namespace"]["permission"] == "allow"
    client = BusConfig(mode="client", connect=("tcp/127.0.0.1:1",), user="actor", password="pw").to_zenoh()
    assert json.loads(client.get_json("transport/auth/usrpwd/user")) == "actor"
    assert json.loads(client.get_json("transport/auth/usrpwd/password")) == "pw"
    assert "pw" not in repr(BusConfig(mode="client", connect=("tcp/127.0.0.1:1",), user="actor", password="pw"))


@pytest.mark.parametrize("values,field", [
    ({"listen": ["tls/127.0.0.1:7447"]}, "bus.tls_cert"),  # was: storage failing with "Missing TLS private key"
    ({"listen": ["tls/127.0.0.1:7447"], "tls_ca": "ca.pem", "tls_cert": "a.pem"}, "bus.tls_key"),
    ({"listen": ["tcp/127.0.0.1:7447"], "tls_cert": "a.pem", "tls_key": "a.key"}, "bus.tls_ca"),
    ({"listen": ["tcp/127.0.0.1:7447"], "user": "actor"}, "bus.password"),
    ({"listen": ["tcp/127.0.0.1:7447"], "password": "x"}, "bus.user"),
    ({"listen": ["tcp/127.0.0.1:7447"], "access_control": True}, "bus.access_control"),
    ({"listen": ["tcp/127.0.0.1:7447"], "insecure_plaintext": "yes"}, "bus.insecure_plaintext"),
])
def test_tls_settings_that_do_not_fit_are_refused(values, field):
    with pytest.raises(WireError) as info:
        BusConfig.from_dict(values)
    assert info.value.field == field


def test_tls_plaintext_beyond_loopback_is_refused_in_one_line(tmp_path, capsys):
    for cfg in (BusConfig(listen=("tcp/0.0.0.0:7447",)), BusConfig(mode="client", connect=("tcp/10.0.0.2:7447",)),
                BusConfig(mode="client", connect=("tcp/storage1.lab:7447",)), BusConfig(listen=("udp/[::]:7447",)),
                BusConfig(multicast_scouting=True), BusConfig(listen=("ws/192.168.1.5:80",))):
        with pytest.raises(BusSecurityError, match="clear beyond loopback|multicast scouting") as info:
            open_session(cfg, wait_s=0)
        assert "\n" not in str(info.value) and "docs/SECURITY.md" in str(info.value)
    for fine in (BusConfig.loopback(7447), BusConfig(listen=("tcp/0.0.0.0:7447",), insecure_plaintext=True),
                 BusConfig(listen=("tcp/[::1]:7447", "tcp/127.0.0.2:7447", "unixsock-stream//tmp/z.sock")),
                 BusConfig(listen=("tls/0.0.0.0:7447",), tls_ca="c", tls_cert="c", tls_key="k")):
        assert fine.transport_problem() is None, fine
    # every service's command line: exit 2, one line on stderr, before anything is opened
    assert cli.main(["storage", "--data-dir", str(tmp_path / "nes"), "--listen", "tcp/0.0.0.0:7447"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("flywheel storage: bus: tcp/0.0.0.0:7447 would carry the bus in the clear") and "\n" not in err
    assert not (tmp_path / "nes").exists()
    (tmp_path / "junk.pem").write_text("not a certificate")
    junk = BusConfig.loopback(7447, tls_ca=str(tmp_path / "junk.pem"), tls_cert=str(tmp_path / "junk.pem"),
                              tls_key=str(tmp_path / "junk.pem"))
    with pytest.raises(BusSecurityError, match="cannot use") as info:
        open_session(junk, wait_s=0)
    assert "\n" not in str(info.value)


def test_tls_cli_flags_become_the_bus_config(tmp_path, certs):
    (tmp_path / "pw").write_text("s3cret\n")
    p = argparse.ArgumentParser()
    add_bus_arguments(p, listen_by_default=False)
    args = p.parse_args(["--connect", "tls/127.0.0.1:7447", "--tls-ca", str(certs / "ca.pem"), "--tls-cert",
                         str(certs / "actor.pem"), "--tls-key", str(certs / "actor.key"), "--no-tls-verify-name",
                         "--user", "actor", "--password-file", str(tmp_path / "pw")])
    cfg = bus_config(args)
    assert (cfg.tls_ca, cfg.tls_cert, cfg.tls_key) == (str(certs / "ca.pem"), str(certs / "actor.pem"), str(certs / "actor.key"))
    assert not cfg.tls_verify_name and (cfg.user, cfg.password) == ("actor", "s3cret") and not cfg.access_control
    hub = bus_config(p.parse_args(["--listen", "tcp/0.0.0.0:7447", "--insecure-plaintext", "--mode", "router",
                                   "--users-file", str(tmp_path / "users"), "--access-control"]))
    assert hub.insecure_plaintext and hub.access_control and hub.users_file == str(tmp_path / "users")
    with pytest.raises(BusSecurityError, match="clear beyond loopback"):
        bus_config(p.parse_args(["--connect", "tcp/10.1.1.1:7447"]))
    assert bus_config(p.parse_args([])).transport_problem() is None  # loopback development: nothing to give


def test_tls_up_plan_gives_each_process_its_role_certificate(tmp_path):
    (tmp_path / "cluster.toml").write_text('[security]\ncerts = "certs/localhost"\n')
    args = cli.build_parser().parse_args(["up", "--config", str(tmp_path / "cluster.toml")])
    config = up.config_from_args(args)
    assert config.endpoint == "tls/127.0.0.1:7447"
    specs = up.plan(config, tmp_path)
    for spec in specs:
        role = up.PROCESS_ROLES[spec.role]
        argv = spec.argv
        assert argv[argv.index("--tls-cert") + 1] == f"certs/localhost/{role}.pem", spec.name
        assert argv[argv.index("--tls-key") + 1] == f"certs/localhost/{role}.key"
        assert argv[argv.index("--tls-ca") + 1] == "certs/localhost/ca.pem"
        assert ("--access-control" in argv) == (spec.role == "storage")
        assert "tls/127.0.0.1:7447" in argv and not any(a.startswith("tcp/") for a in argv)
    assert {up.PROCESS_ROLES[s.role] for s in specs} >= {"storage", "reader", "reward", "learner", "actor"}
    plain = up.plan(up.config_from_args(cli.build_parser().parse_args(["up"])), tmp_path)
    assert not any("--tls-cert" in s.argv for s in plain) and "tcp/127.0.0.1:7447" in plain[0].argv
    flagged = up.config_from_args(cli.build_parser().parse_args(["up", "--certs", "c/h"]))
    assert flagged.security.certs == "c/h" and flagged.security.access_control
    with pytest.raises(ValueError, match="unknown setting"):
        up.config_from_toml('[security]\ncert = "x"\n')


def test_tls_up_with_identities_gives_each_actor_its_own_certificate(tmp_path, capsys):
    folder = tmp_path / "certs"
    assert cli.main(["certs", "--out", str(folder), "--ids", "actor:actor-0", "actor:actor-1"]) == 0
    assert "actor@actor-0.pem/.key, actor@actor-1.pem/.key" in capsys.readouterr().out
    assert (folder / "localhost" / "actor@actor-1.key").stat().st_mode & 0o077 == 0
    assert cli.main(["certs", "--out", str(folder), "--ids", "reader:r1"]) == 2
    assert "ROLE one of actor, teleop" in capsys.readouterr().err
    (tmp_path / "cluster.toml").write_text(f'[security]\ncerts = "{folder / "localhost"}"\nidentities = true\n')
    config = up.config_from_args(cli.build_parser().parse_args(
        ["up", "--config", str(tmp_path / "cluster.toml"), "--actors", "expert,random_watcher"]))
    specs = up.plan(config, tmp_path)
    actors = {s.argv[s.argv.index("--actor-id") + 1]: s.argv for s in specs if s.role == "actor"}
    assert set(actors) == {"actor-0", "actor-1"}
    for actor_id, argv in actors.items():
        assert argv[argv.index("--tls-cert") + 1] == str(folder / "localhost" / f"actor@{actor_id}.pem")
        assert argv[argv.index("--tls-key") + 1] == str(folder / "localhost" / f"actor@{actor_id}.key")
    storage = next(s for s in specs if s.role == "storage")
    assert "--require-identity" in storage.argv and "--access-control" in storage.argv
    assert all("--require-identity" not in s.argv for s in specs if s.role != "storage")
    # a third actor without its certificate: refused at plan time, naming the file and the command
    config3 = up.config_from_args(cli.build_parser().parse_args(
        ["up", "--config", str(tmp_path / "cluster.toml"), "--actors", "expert*3"]))
    with pytest.raises(ValueError, match=r"actor@actor-2.pem is missing.*--ids actor:actor-2"):
        up.plan(config3, tmp_path)
    with pytest.raises(ValueError, match="give certs too"):
        up.config_from_toml("[security]\nidentities = true\n")


# --- real sessions over mutual TLS -----------------------------------------------------------------------


def test_tls_two_sessions_exchange_a_message(certs, port):
    inbox = Inbox()
    with open_session(tls_bus(certs, "storage", port, listen=True)) as hub, \
            open_session(tls_bus(certs, "actor", port, listen=False)) as actor:
        hub.declare_subscriber(KEYS.all_episodes(), inbox)
        until_seen(inbox, actor, KEYS.episode_start("a0", "0" * 32), b"hello over mutual TLS")


def _refused(config: zenoh.Config) -> bool:
    try:
        zenoh.open(config).close()
    except zenoh.ZError:
        return True
    return False


def test_tls_peers_without_the_cluster_ca_cannot_connect(certs, other_certs, port):
    with open_session(tls_bus(certs, "storage", port, listen=True)):
        assert not _refused(tls_bus(certs, "actor", port, listen=False).to_zenoh())  # the control: ours get in
        assert _refused(tls_bus(other_certs, "actor", port, listen=False).to_zenoh()), "another CA's certificate got in"
        # trusting our CA but showing no certificate of its own: mutual TLS refuses it
        no_cert = zenoh.Config()
        no_cert.insert_json5("mode", '"client"')
        no_cert.insert_json5("connect/endpoints", json.dumps([f"tls/127.0.0.1:{port}"]))
        no_cert.insert_json5("scouting/multicast/enabled", "false")
        no_cert.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(certs / "ca.pem")))
        assert _refused(no_cert), "a client without a certificate got in"
        plain = BusConfig(mode="client", connect=(f"tcp/127.0.0.1:{port}",))
        assert _refused(plain.to_zenoh()), "plain TCP reached a TLS listener"
    # the other way round: our client does not trust a listener from another CA
    with open_session(tls_bus(other_certs, "storage", port, listen=True)):
        assert _refused(tls_bus(certs, "actor", port, listen=False).to_zenoh()), "trusted another CA's listener"


def test_tls_user_password_refuses_a_wrong_password(certs, tmp_path, port):
    users = tmp_path / "users"
    users.write_text("actor:right-one\nlearner:other\n")
    hub = tls_bus(certs, "storage", port, listen=True, users_file=str(users))
    with open_session(hub):
        assert not _refused(tls_bus(certs, "actor", port, listen=False, user="actor", password="right-one").to_zenoh())
        assert _refused(tls_bus(certs, "actor", port, listen=False, user="actor", password="wrong").to_zenoh())
        assert _refused(tls_bus(certs, "actor", port, listen=False).to_zenoh()), "no user at all got in"


# --- access control --------------------------------------------------------------------------------------


def test_access_control_denies_an_actor_on_policy_and_ack_keys(certs, port):
    """The hub enforces the roles: an actor's policy and ack puts never arrive; the learner's and storage's do.

    Order proves absence without a timeout: the actor's forged puts go first on its one link to the hub,
    then a legitimate episode put; once that arrives, anything earlier on the link would have too.
    """
    plain_port = free_port()
    hub_config = tls_bus(certs, "storage", port, listen=True, access_control=True).with_(
        listen=(f"tls/127.0.0.1:{port}", f"tcp/127.0.0.1:{plain_port}"))
    inbox = Inbox()
    policy, ack, episode = KEYS.policy("reach"), KEYS.ack("a0", "1" * 32), KEYS.episode_start("a0", "1" * 32)
    with open_session(hub_config) as hub, \
            open_session(tls_bus(certs, "reader", port, listen=False)) as reader, \
            open_session(tls_bus(certs, "actor", port, listen=False)) as actor, \
            open_session(tls_bus(certs, "learner", port, listen=False)) as learner, \
            open_session(BusConfig.loopback(plain_port, listen=False, namespace=NS)) as anonymous:
        reader.declare_subscriber(f"{KEYS.prefix}/**", inbox)

        until_seen(inbox, learner, policy, b"learner's weights")  # the subscription is in place, the learner allowed
        put_data(actor, policy, b"forged weights")
        put_data(actor, ack, b"forged ack")
        until_seen(inbox, actor, episode, b"actor's episode")
        put_data(hub, ack, b"storage's ack")  # storage is the hub itself
        assert inbox.wait(has(ack, b"storage's ack"))
        got = {payload for _, payload in inbox.samples}
        assert b"forged weights" not in got and b"forged ack" not in got, inbox.samples
        # no certificate (the hub's plain loopback endpoint): no role, so nothing is allowed at all
        put_data(anonymous, episode, b"anonymous episode")
        assert not inbox.wait(has(episode, b"anonymous episode"), 1.0)  # bounded: absence has no event to wait on

        # answering: the actor's latest-policy queryable and NES queryable are never asked or heard
        hub.declare_queryable(KEYS.nes_query(), lambda q: q.reply(q.key_expr, b"storage's answer"))
        actor_nes = actor.declare_queryable(KEYS.nes_query(), lambda q: q.reply(q.key_expr, b"forged answer"))
        actor_policy = actor.declare_queryable(policy, lambda q: q.reply(q.key_expr, b"forged latest"))
        learner_policy = learner.declare_queryable(policy, lambda q: q.reply(q.key_expr, b"learner's latest"))

        def answers(key):
            return sorted(r.ok.payload.to_bytes() for r in reader.get(key, timeout=2.0) if r.ok is not None)

        wait_for(lambda: answers(policy) == [b"learner's latest"], 10, "the learner's latest-policy reply")
        assert answers(KEYS.nes_query()) == [b"storage's answer"]
        for q in (actor_nes, actor_policy, learner_policy):
            q.undeclare()


def test_access_control_readers_put_nothing_and_only_producers_record_episodes(certs, port):
    inbox = Inbox()
    episode = KEYS.episode_start("a0", "2" * 32)
    with open_session(tls_bus(certs, "storage", port, listen=True, access_control=True)) as hub, \
            open_session(tls_bus(certs, "reader", port, listen=False)) as reader, \
            open_session(tls_bus(certs, "learner", port, listen=False)) as learner, \
            open_session(tls_bus(certs, "teleop", port, listen=False)) as teleop:
        hub.declare_subscriber(f"{KEYS.prefix}/**", inbox)
        asked = []
        hub.declare_queryable(KEYS.nes_query(), lambda q: (asked.append(1), q.reply(q.key_expr, b"rows")))
        wait_for(lambda: [r for r in reader.get(KEYS.nes_query(), timeout=1.0) if r.ok], 10, "the reader's first query")
        put_data(reader, KEYS.policy("reach"), b"reader's weights")
        put_data(reader, episode, b"reader's episode")
        put_data(reader, KEYS.errors("reader", "r0"), b"reader's error report")
        # a reader may query; its query follows its puts on the one link, so they were judged before it
        assert [r.ok.payload.to_bytes() for r in reader.get(KEYS.nes_query(), timeout=5.0) if r.ok] == [b"rows"]
        put_data(learner, episode, b"learner's episode")
        until_seen(inbox, learner, KEYS.errors("learner", "l0"), b"learner's error report")
        until_seen(inbox, teleop, episode, b"teleop's episode")
        got = {payload for _, payload in inbox.samples}
        assert not got & {b"reader's weights", b"reader's episode", b"reader's error report", b"learner's episode"}, \
            inbox.samples


# --- the storage service as a process, over TLS with access control ---------------------------------------


class TlsCluster(Cluster):
    """tests.cluster's processes with every bus over mutual TLS, each holding its role's certificate."""

    certs: Path = Path()

    @property
    def endpoint(self) -> str:
        return f"tls/127.0.0.1:{self.port}"

    def flags(self, role: str) -> tuple[str, ...]:
        return ("--tls-ca", str(self.certs / "ca.pem"), "--tls-cert", str(self.certs / f"{role}.pem"),
                "--tls-key", str(self.certs / f"{role}.key"))


@pytest.mark.slow
def test_tls_storage_ingests_an_episode_from_an_actor_over_tls(certs, tmp_path):
    """`flywheel storage` and `flywheel actor` over mutual TLS with access control: the episode is stored and
    acknowledged; the same program holding a reader's certificate gets nothing stored and keeps its spool."""
    c = TlsCluster(tmp_path)
    c.certs = certs
    try:
        storage = c.storage(*c.flags("storage"), "--access-control")
        actor = c.actor("a0", 1, *c.flags("actor"))
        # the same actor program holding a reader's certificate: the hub drops its episode data
        impostor = c.actor("a1", 1, *c.flags("reader"), "--drain-timeout-s", "5", seed=1)
        assert actor.wait(timeout=120) == 0, c.log("a0")[-3000:]
        rows = wait_for(lambda: [r for r in c.rows() if r[1]], 30, "the episode stored complete")
        produced = c.produced("a0")
        assert [r[0] for r in rows] == [p.stem for p in produced] and rows[0][2] > 0
        assert c.spool_files("a0") == [], "the actor never heard storage's ack over TLS"
        impostor.wait(timeout=120)
        assert c.produced("a1") and c.spool_files("a1"), "the impostor's episode should stay unacknowledged"
        assert not {p.stem for p in c.produced("a1")} & {r[0] for r in c.rows()}, "a reader's episode was stored"
        assert storage.poll() is None, c.log("storage")[-3000:]
        assert "tls/127.0.0.1" in c.log("storage")
    finally:
        c.stop_all()


@pytest.mark.slow
def test_tls_up_runs_the_cycle_over_mutual_tls_with_access_control(certs, tmp_path, port):
    """`flywheel up --certs`: storage, the learner and actors, each with its role's certificate, through a hub
    that enforces the rules: episodes stored and acknowledged, the learner's versions reach the agent actor
    and are recorded in NES (the learner's nes/record query is allowed), nothing refused on the way."""
    data = tmp_path / "data"
    out = subprocess.run([*FLYWHEEL, "up", "--data-dir", str(data), "--certs", str(certs), "--actors", "expert,agent",
                          "--episodes", "2", "--learner-updates", "50", "--no-reward", "--no-rerun", "--cameras", "none",
                          "--task", "reach", "--listen", f"tls/127.0.0.1:{port}"],
                         capture_output=True, text=True, timeout=240, cwd=ROOT, env={**os.environ, "MUJOCO_GL": "egl"})
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    assert f"tls/127.0.0.1:{port}" in (data / "logs" / "storage.log").read_text()
    assert "could not record" not in (data / "logs" / "learner.log").read_text()
    rows = sqlite_rows(data / "nes.sqlite3", "SELECT count(*), max(version) FROM policies")
    assert rows[0][0] >= 1 and rows[0][1] >= 50, rows
    assert sqlite_rows(data / "nes.sqlite3", "SELECT count(*) FROM episodes WHERE policy_name = 'expert' AND complete")[0][0] == 2
    assert not any((data / "spool").rglob("*.ep")), "an episode left unacknowledged"
    for log in (data / "logs").glob("actor-*.log"):  # storage's acks and the learner's weights came signed
        assert "ignored an ack" not in log.read_text() and "rejected weights" not in log.read_text(), log.name
