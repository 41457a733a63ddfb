"""More than one host (issue 15, items 4 and 6): Flywheel's processes on separate Linux network stacks.

Network namespaces made here act as hosts, each with one veth into a bridge that lives in a namespace of
its own, with addresses in 10.201.<n>.0/24 or 10.202.<n>.0/24 that exist only in those namespaces (nothing
in the machine's own namespace changes). Needs root and `ip` (CI runs as root); skips otherwise, and
always deletes the namespaces it made, which deletes the veths and the bridge with them.

- Two hosts: `flywheel storage` listening on `tls/<its address>:7447` and an actor in the other
  namespace; plaintext to the address refused; storage SIGKILLed and restarted mid-stream loses nothing.
- Three hosts (storage, learner, actors), each running `flywheel up --config cluster.toml --host NAME`
  from one file over mutual TLS + user/password + access control: the cycle turns; no certificate,
  another CA's certificate and a wrong password are refused; an actor's identity putting weights
  reaches no one; the actors' link cut for 30 s and restored loses no acknowledged episode, and newer
  weights reach the actors after the reconnect. Delay and loss (`tc netem`) are not tested here: this
  machine's kernel has no netem.
"""

from __future__ import annotations

import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

from tests.cluster import FLYWHEEL, ROOT, sqlite_rows, wait_for

pytestmark = pytest.mark.slow
NS = "t"  # the Flywheel namespace (not a network namespace)


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True, timeout=30)


class Hosts:
    """Network namespaces as hosts, each with one veth into a bridge that lives in a namespace of its own.

    Host i gets <prefix>.<subnet>.<i+1>/24 on its veth; the bridge's namespace has no address. Nothing is
    made in the machine's own namespace, so the addresses are reachable only from the namespaces made
    here. `link(host)` is the host's port on the bridge: setting it down cuts that host off.
    """

    def __init__(self, roles: tuple[str, ...] = ("storage", "actor"), prefix: str = "10.201") -> None:
        tag = f"{os.getpid() % 10000}{random.randrange(100)}"
        subnet = random.randrange(1, 250)
        self.bridge = f"fw{tag}b"
        self.names = {role: f"fw{tag}{role[0]}{i}" for i, role in enumerate(roles)}
        self.addresses = {role: f"{prefix}.{subnet}.{i + 1}" for i, role in enumerate(roles)}
        self._made: list[str] = []

    def make(self) -> None:
        for name in (self.bridge, *self.names.values()):
            _ip("netns", "add", name)
            self._made.append(name)
            _ip("-n", name, "link", "set", "lo", "up")
        _ip("-n", self.bridge, "link", "add", "br0", "type", "bridge")
        _ip("-n", self.bridge, "link", "set", "br0", "up")
        for role, name in self.names.items():
            _ip("link", "add", "eth0", "netns", name, "type", "veth", "peer", "name", self.link(role),
                "netns", self.bridge)
            _ip("-n", self.bridge, "link", "set", self.link(role), "master", "br0", "up")
            _ip("-n", name, "addr", "add", f"{self.addresses[role]}/24", "dev", "eth0")
            _ip("-n", name, "link", "set", "eth0", "up")

    def link(self, role: str) -> str:
        return f"{self.names[role]}p"

    def set_link(self, role: str, state: str) -> None:
        _ip("-n", self.bridge, "link", "set", self.link(role), state)

    def delete(self) -> None:
        """Delete every namespace made (their veths and the bridge go with them), even after a failed make."""
        for name in self._made:
            subprocess.run(["ip", "netns", "del", name], capture_output=True, timeout=30)

    def command(self, host: str, args: list[str]) -> list[str]:
        return ["ip", "netns", "exec", self.names[host], *FLYWHEEL, *args]

    def python(self, host: str, args: list[str]) -> list[str]:
        return ["ip", "netns", "exec", self.names[host], sys.executable, *args]


def _make_hosts(*args) -> Hosts:
    if os.geteuid() != 0:
        pytest.skip("network namespaces need root (CI runs as root)")
    if shutil.which("ip") is None:
        pytest.skip("no `ip` command (iproute2) to make network namespaces")
    h = Hosts(*args)
    try:
        h.make()
    except subprocess.CalledProcessError as e:
        h.delete()
        pytest.skip(f"cannot make network namespaces here: {' '.join(e.cmd)}: {e.stderr.strip()}")
    return h


@pytest.fixture
def hosts():
    h = _make_hosts()
    try:
        yield h
    finally:
        h.delete()


def test_multihost_netns_tls_storage_and_actor_survive_a_storage_sigkill(hosts, tmp_path):
    certs = tmp_path / "certs"
    made = subprocess.run([*FLYWHEEL, "certs", "--out", str(certs), "--hosts", *hosts.addresses.values()],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert made.returncode == 0, made.stderr
    storage_ip, actor_ip = hosts.addresses["storage"], hosts.addresses["actor"]

    def tls(role: str, host_ip: str) -> list[str]:
        folder = certs / host_ip
        return ["--tls-ca", str(folder / "ca.pem"), "--tls-cert", str(folder / f"{role}.pem"),
                "--tls-key", str(folder / f"{role}.key")]

    data, spool, produced = tmp_path / "nes", tmp_path / "spool", tmp_path / "produced"
    storage_args = ["--log-level", "INFO", "storage", "--data-dir", str(data), "--namespace", NS,
                    "--listen", f"tls/{storage_ip}:7447", *tls("storage", storage_ip)]
    episodes = 6
    actor_args = ["--log-level", "INFO", "actor", "--actor-id", "a0", "--episodes", str(episodes), "--task", "reach",
                  "--policy", "random_watcher", "--cameras", "none", "--namespace", NS,
                  "--connect", f"tls/{storage_ip}:7447", "--spool-dir", str(spool), "--record", str(produced),
                  "--resend-after-s", "3", "--drain-timeout-s", "120", *tls("actor", actor_ip)]
    env = {**os.environ, "MUJOCO_GL": "egl"}
    procs: list[subprocess.Popen] = []

    def spawn(host: str, args: list[str], log: str) -> subprocess.Popen:
        proc = subprocess.Popen(hosts.command(host, args), cwd=ROOT, env=env, stdout=open(tmp_path / log, "ab"),
                                stderr=subprocess.STDOUT)
        procs.append(proc)
        return proc

    def stored() -> list[tuple]:
        return sqlite_rows(data / "nes.sqlite3", "SELECT episode_id, complete, num_steps FROM episodes")

    try:
        # plaintext beyond loopback is refused, before anything listens or connects
        for host, args in (("storage", [a.replace("tls/", "tcp/") for a in storage_args[:-6]]),
                           ("actor", [a.replace("tls/", "tcp/") for a in actor_args[:-6]])):
            refused = subprocess.run(hosts.command(host, args), cwd=ROOT, env=env, capture_output=True, text=True,
                                     timeout=120)
            assert refused.returncode != 0 and "in the clear beyond loopback" in refused.stderr + refused.stdout
        storage = spawn("storage", storage_args, "storage.log")
        began = time.monotonic()
        actor = spawn("actor", actor_args, "actor.log")
        wait_for(lambda: len(stored()) >= 2, 180, "2 episodes stored across the namespaces")
        first_s = time.monotonic() - began
        storage.send_signal(signal.SIGKILL)  # mid-stream: the actor keeps producing and spooling
        storage.wait(timeout=10)
        before_kill = stored()
        assert len(before_kill) < episodes, "the actor finished before storage was killed: nothing tested"
        storage = spawn("storage", storage_args, "storage.log")
        assert actor.wait(timeout=300) == 0, (tmp_path / "actor.log").read_text()[-3000:]
        total_s = time.monotonic() - began
        rows = {r[0]: (bool(r[1]), r[2]) for r in stored()}
        produced_ids = sorted(p.stem for p in produced.glob("*.mcap"))
        assert len(produced_ids) == episodes
        lost = [eid for eid in produced_ids if eid not in rows or not rows[eid][0]]
        assert lost == [], f"{len(lost)} of {episodes} acknowledged episodes lost across the SIGKILL"
        assert all(rows[r[0]] == (bool(r[1]), r[2]) for r in before_kill)  # stored before the kill: still there, unchanged
        assert list((spool / "a0").glob("*.ep")) == []  # every episode acknowledged: the actor let go of all
        assert len(list((data / "episodes").glob("*/*.mcap"))) == episodes
        print(f"multihost netns: 2 episodes stored across namespaces {first_s:.1f} s after the actor started; "
              f"storage SIGKILLed with {len(before_kill)} of {episodes} stored; all {episodes} acknowledged "
              f"{total_s:.1f} s after the start; lost 0 of {episodes}")
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.send_signal(signal.SIGKILL)
                proc.wait(timeout=10)


# --- three hosts, one cluster TOML: the cycle over TLS + access control, refusals and a 30 s link cut ------------

PG_URL = os.environ.get("FLYWHEEL_TEST_PG_URL", "postgresql://postgres@127.0.0.1:5432/test")
PG_SOCKET_URL = "postgresql://postgres@/test?host=/var/run/postgresql"
"""How the storage namespace reaches the machine's PostgreSQL: its Unix socket (a file, so not confined
to a network namespace); 127.0.0.1 inside a namespace is that namespace's own loopback."""
CUT_S = 30.0
PUBLISH_EVERY = 5


@pytest.fixture
def three_hosts():
    h = _make_hosts(("storage", "learner", "actors"), "10.202")
    try:
        yield h
    finally:
        h.delete()


def _pg_schema(hosts: Hosts) -> tuple[str | None, str | None, str]:
    """(storage's URL, the test's URL, what was chosen and why): a fresh schema when the storage namespace
    reaches PostgreSQL, else (None, None, reason) and storage keeps SQLite."""
    probe = subprocess.run(hosts.python("storage", ["-c", f"import psycopg; psycopg.connect({PG_SOCKET_URL!r}, "
                                                          "connect_timeout=3).close()"]),
                           cwd=ROOT, capture_output=True, text=True, timeout=60)
    if probe.returncode != 0:
        return None, None, f"SQLite: PostgreSQL unreachable from the storage namespace ({probe.stderr.strip()[-200:]})"
    import psycopg

    from storage_service.metadata import with_search_path

    schema = f"nes_netns_{uuid.uuid4().hex[:12]}"
    with psycopg.connect(PG_URL, autocommit=True) as admin:
        admin.execute(f"CREATE SCHEMA {schema}")
    return with_search_path(PG_SOCKET_URL, schema), with_search_path(PG_URL, schema), f"PostgreSQL schema {schema}"


def _drop_schema(test_url: str) -> None:
    import psycopg

    schema = test_url.rsplit("search_path%3D", 1)[1]
    with psycopg.connect(PG_URL, autocommit=True) as admin:
        admin.execute(f"DROP SCHEMA IF EXISTS {schema} CASCADE")


def _cluster_toml(hosts: Hosts, certs: Path, users: Path, passwords: Path, record: Path, db: str | None) -> str:
    a = hosts.addresses
    return f"""
task = "reach"
cameras = "none"
namespace = "{NS}"
port = 7447
status_every_s = 1.0
rerun = false
{f'db = "{db}"' if db else ''}

[reward]
enabled = false
[sketcher]
enabled = false
[learner]
steps = "forever"
publish_every = {PUBLISH_EVERY}
batch_size = 8
sequence_length = 10

[security]
certs = "{certs}"
users_file = "{users}"
password_dir = "{passwords}"

[[hosts]]
name = "storage"
address = "{a['storage']}"
services = ["storage"]
[[hosts]]
name = "learner"
address = "{a['learner']}"
services = ["learner"]
[[hosts]]
name = "actors"
address = "{a['actors']}"

[[actors]]
policy = "random_watcher"
episodes = "forever"
host = "actors"
args = ["--record", "{record}", "--resend-after-s", "3"]
[[actors]]
policy = "agent"
episodes = "forever"
host = "actors"
args = ["--record", "{record}", "--resend-after-s", "3"]
"""


def _up_status(data_dir: Path, name: str) -> dict:
    """The last status `up` on a host has read for one of its processes ({} before the first)."""
    try:
        body = json.loads((data_dir / "up-status.json").read_text())
    except (OSError, ValueError):  # not written yet (it is replaced atomically)
        return {}
    return (body["processes"].get(name) or {}).get("status") or {}


def test_multihost_netns_cluster_toml_over_tls_acl_refusals_and_a_30s_link_cut(three_hosts, tmp_path):
    """Storage, the learner and two actors on three namespaces, each started as `flywheel up --config
    cluster.toml --host NAME`, over mutual TLS + user/password with the hub's access control."""
    hosts, a = three_hosts, three_hosts.addresses
    certs, other = tmp_path / "certs", tmp_path / "other-ca"
    for out, extra in ((certs, ["--hosts", *a.values()]), (other, ["--roles", "actor", "--hosts", a["actors"]])):
        made = subprocess.run([*FLYWHEEL, "certs", "--out", str(out), *extra], cwd=ROOT, capture_output=True,
                              text=True, timeout=60)
        assert made.returncode == 0, made.stderr
    passwords = tmp_path / "passwords"
    passwords.mkdir()
    users = tmp_path / "users"
    users.write_text("".join(f"{role}:pw-{role}-{uuid.uuid4().hex[:8]}\n" for role in ("storage", "learner", "actor", "reader")))
    for line in users.read_text().splitlines():
        role, password = line.split(":", 1)
        (passwords / f"{role}.password").write_text(password + "\n")
    storage_db, test_db, metadata = _pg_schema(hosts)
    record = tmp_path / "produced"
    config = tmp_path / "cluster.toml"
    config.write_text(_cluster_toml(hosts, certs, users, passwords, record, storage_db))
    data = {h: tmp_path / h for h in ("storage", "learner", "actors")}
    endpoint = f"tls/{a['storage']}:7447"
    env = {**os.environ, "MUJOCO_GL": "egl"}
    ups: dict[str, subprocess.Popen] = {}

    def up(host: str) -> subprocess.Popen:
        ups[host] = subprocess.Popen(hosts.command(host, ["up", "--config", str(config), "--host", host,
                                                          "--data-dir", str(data[host])]),
                                     cwd=ROOT, env=env, stdout=open(tmp_path / f"up-{host}.log", "ab"),
                                     stderr=subprocess.STDOUT)
        return ups[host]

    def rows() -> dict[str, tuple]:
        sql = "SELECT episode_id, complete, num_steps, policy_version FROM episodes"
        if test_db:
            import psycopg

            with psycopg.connect(test_db) as conn:
                try:
                    return {r[0]: r[1:] for r in conn.execute(sql).fetchall()}
                except psycopg.errors.UndefinedTable:  # storage has not made its schema yet
                    return {}
        return {r[0]: r[1:] for r in sqlite_rows(data["storage"] / "nes.sqlite3", sql)}

    def produced() -> set[str]:
        return {p.stem for p in record.glob("*.mcap")}

    def agent_version() -> int:
        return int(_up_status(data["actors"], "actor-1").get("policy_version", 0))

    def logs() -> str:
        return "\n".join(f"--- {p.name}\n{p.read_text(errors='replace')[-2500:]}" for p in sorted(tmp_path.glob("*/logs/*.log")))

    def probe(*args: str) -> dict:
        done = subprocess.run(hosts.python("actors", ["-m", "tests.netns_probe", *args]), cwd=ROOT, env=env,
                              capture_output=True, text=True, timeout=120)
        assert done.returncode == 0, done.stderr[-3000:]
        return json.loads(done.stdout.strip().splitlines()[-1])

    try:
        up("storage")
        began = time.monotonic()
        up("learner"), up("actors")
        wait_for(lambda: any(r[0] for r in rows().values()), 180, "an episode stored across the namespaces")
        first_stored_s = time.monotonic() - began
        wait_for(lambda: agent_version() > 0, 240, "the learner's weights at the agent actor")
        first_weights_s, first_version = time.monotonic() - began, agent_version()

        # refused at the hub: no certificate, another CA's, a wrong password (ours, the control, gets in)
        refusals = probe("credentials", "--endpoint", endpoint, "--certs", str(certs / a["actors"]),
                         "--other-certs", str(other / a["actors"]), "--password-dir", str(passwords))
        assert refusals["control"] == {"refused": False}, refusals
        for case in ("no_certificate", "other_ca", "wrong_password"):
            assert refusals[case]["refused"], f"{case} got in: {refusals}"

        # an actor's identity putting weights: the hub drops them; a reader on the actors' host hears only the learner
        forged = probe("forge", "--endpoint", endpoint, "--certs", str(certs / a["actors"]), "--password-dir",
                       str(passwords), "--namespace", NS, "--policy", "reach")
        assert forged["forged_seen"] == 0 and forged["undecodable_seen"] == 0, forged
        assert forged["learner_versions"], f"the control: the reader heard no learner weights either: {forged}"

        # cut the actors' host off for 30 s; the actors keep producing into their spools
        hosts.set_link("actors", "down")
        cut_at = time.monotonic()
        try:
            # a version the learner reached well into the cut can have reached the actors only after it
            time.sleep(CUT_S / 2)  # the cut's length is what is tested, not a wait on an event
            learner_mid_cut = int(_up_status(data["learner"], "learner").get("steps", 0))
            time.sleep(max(0.0, CUT_S - (time.monotonic() - cut_at)))
            held_back = produced() - set(rows())  # produced, not stored: in the spools
        finally:
            hosts.set_link("actors", "up")
        restored_at = time.monotonic()
        assert len(held_back) >= 2, f"the cut held back {len(held_back)} episodes: nothing was tested"
        wait_for(lambda: held_back <= {e for e, r in rows().items() if r[0]}, 120,
                 f"the {len(held_back)} episodes spooled during the cut stored after the reconnect")
        stored_after_s = time.monotonic() - restored_at
        wait_for(lambda: agent_version() > learner_mid_cut, 120,
                 f"weights newer than v{learner_mid_cut} (the learner mid-cut) at the agent actor")
        weights_after_s, version_after = time.monotonic() - restored_at, agent_version()
        assert version_after < 10**15

        # stop: the actors' host first (the actors seal and drain), then the learner, storage last
        for host in ("actors", "learner", "storage"):
            ups[host].send_signal(signal.SIGINT)
            assert ups[host].wait(timeout=60) == 130, logs()
        stored = rows()
        unacknowledged = {p.stem for p in (data["actors"] / "spool").glob("*/*.ep")}
        acknowledged = produced() - unacknowledged
        lost = sorted(e for e in acknowledged if not stored.get(e, (False,))[0])
        assert lost == [], f"{len(lost)} of {len(acknowledged)} acknowledged episodes lost: {lost[:5]}"
        assert all(0 <= r[2] < 10**15 for r in stored.values())  # no forged version ever ran
        print(f"multihost netns ({metadata}): first episode stored {first_stored_s:.1f} s after the hosts' up started, "
              f"first weights v{first_version} at the agent actor after {first_weights_s:.1f} s; refused: "
              f"{', '.join(k for k in refusals if k != 'control')}; forged weights seen 0 of {forged['forged_puts']} "
              f"(learner versions heard meanwhile {forged['learner_versions']}); a {CUT_S:.0f} s cut held back "
              f"{len(held_back)} episodes, all stored {stored_after_s:.1f} s after the reconnect; "
              f"v{version_after} (> v{learner_mid_cut}, the learner mid-cut) at the agent actor {weights_after_s:.1f} s "
              f"after it; lost 0 of {len(acknowledged)} acknowledged ({len(unacknowledged)} left unacknowledged in the "
              f"spool at the stop); {time.monotonic() - began:.0f} s in all")
    finally:
        for proc in ups.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in ups.values():
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=10)
        if test_db:
            _drop_schema(test_db)


def test_multihost_netns_delay_and_loss_with_netem(hosts, tmp_path):
    """With `tc netem` on the actor's link (50 +- 10 ms delay, 2 % loss), every episode is still stored
    and acknowledged over TLS. Skips where the kernel has no netem (this machine's has none)."""
    netem = subprocess.run(["ip", "netns", "exec", hosts.names["actor"], "tc", "qdisc", "add", "dev", "eth0", "root",
                            "netem", "delay", "50ms", "10ms", "loss", "2%"], capture_output=True, text=True, timeout=30)
    if netem.returncode != 0:
        pytest.skip(f"no delay or loss without netem: `tc qdisc add ... netem` failed: {netem.stderr.strip()}")
    certs = tmp_path / "certs"
    made = subprocess.run([*FLYWHEEL, "certs", "--out", str(certs), "--hosts", *hosts.addresses.values()],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert made.returncode == 0, made.stderr
    storage_ip, actor_ip = hosts.addresses["storage"], hosts.addresses["actor"]

    def tls(role: str, host_ip: str) -> list[str]:
        folder = certs / host_ip
        return ["--tls-ca", str(folder / "ca.pem"), "--tls-cert", str(folder / f"{role}.pem"),
                "--tls-key", str(folder / f"{role}.key")]

    data, spool, produced = tmp_path / "nes", tmp_path / "spool", tmp_path / "produced"
    episodes = 4
    env = {**os.environ, "MUJOCO_GL": "egl"}
    storage = subprocess.Popen(hosts.command("storage", [
        "--log-level", "INFO", "storage", "--data-dir", str(data), "--namespace", NS,
        "--listen", f"tls/{storage_ip}:7447", *tls("storage", storage_ip)]),
        cwd=ROOT, env=env, stdout=open(tmp_path / "storage.log", "ab"), stderr=subprocess.STDOUT)
    try:
        actor = subprocess.run(hosts.command("actor", [
            "--log-level", "INFO", "actor", "--actor-id", "a0", "--episodes", str(episodes), "--task", "reach",
            "--policy", "random_watcher", "--cameras", "none", "--namespace", NS, "--connect", f"tls/{storage_ip}:7447",
            "--spool-dir", str(spool), "--record", str(produced), "--resend-after-s", "3", "--drain-timeout-s", "120",
            *tls("actor", actor_ip)]), cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
        assert actor.returncode == 0, actor.stdout[-3000:] + actor.stderr[-3000:]
        rows = {r[0]: bool(r[1]) for r in sqlite_rows(data / "nes.sqlite3", "SELECT episode_id, complete FROM episodes")}
        produced_ids = [p.stem for p in produced.glob("*.mcap")]
        assert len(produced_ids) == episodes and all(rows.get(e) for e in produced_ids)
        assert list((spool / "a0").glob("*.ep")) == []
    finally:
        storage.send_signal(signal.SIGKILL)
        storage.wait(timeout=10)
