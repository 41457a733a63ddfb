"""More than one host (issue 15, item 4): storage and an actor on separate Linux network stacks.

Two network namespaces made here act as two hosts, joined by one veth pair with addresses in
10.201.<n>.0/24 (nothing else is routed to them, so the traffic stays between the namespaces this test
made). Storage listens on `tls/<its address>:7447` with certificates from `flywheel certs --hosts
<addresses>`; an actor in the other namespace connects to it. Episodes are stored and acknowledged
across the namespaces; storage is SIGKILLed and restarted mid-stream and nothing acknowledged is lost;
plaintext to the non-loopback address is refused. Needs root and `ip` (CI runs as root); skips
otherwise, and always deletes the namespaces (which deletes the veth pair with them).
"""

from __future__ import annotations

import os
import random
import shutil
import signal
import subprocess
import time

import pytest

from tests.cluster import FLYWHEEL, ROOT, sqlite_rows, wait_for

pytestmark = pytest.mark.slow
NS = "t"  # the Flywheel namespace (not a network namespace)


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True, timeout=30)


class Hosts:
    """Two network namespaces, `storage` and `actor`, on one veth pair: 10.201.<n>.1 and 10.201.<n>.2."""

    def __init__(self) -> None:
        tag = f"{os.getpid() % 10000}{random.randrange(100)}"
        subnet = random.randrange(1, 250)
        self.names = {"storage": f"fw{tag}s", "actor": f"fw{tag}a"}
        self.addresses = {"storage": f"10.201.{subnet}.1", "actor": f"10.201.{subnet}.2"}
        self._made: list[str] = []

    def make(self) -> None:
        for role, name in self.names.items():
            _ip("netns", "add", name)
            self._made.append(name)
            _ip("-n", name, "link", "set", "lo", "up")
        veth_s, veth_a = f"{self.names['storage']}v", f"{self.names['actor']}v"
        _ip("link", "add", veth_s, "netns", self.names["storage"], "type", "veth", "peer", "name", veth_a,
            "netns", self.names["actor"])
        for role, dev in (("storage", veth_s), ("actor", veth_a)):
            _ip("-n", self.names[role], "addr", "add", f"{self.addresses[role]}/24", "dev", dev)
            _ip("-n", self.names[role], "link", "set", dev, "up")

    def delete(self) -> None:
        for name in self._made:
            subprocess.run(["ip", "netns", "del", name], capture_output=True, timeout=30)

    def command(self, host: str, args: list[str]) -> list[str]:
        return ["ip", "netns", "exec", self.names[host], *FLYWHEEL, *args]


@pytest.fixture
def hosts():
    if os.geteuid() != 0:
        pytest.skip("network namespaces need root (CI runs as root)")
    if shutil.which("ip") is None:
        pytest.skip("no `ip` command (iproute2) to make network namespaces")
    h = Hosts()
    try:
        h.make()
    except subprocess.CalledProcessError as e:
        h.delete()
        pytest.skip(f"cannot make network namespaces here: {' '.join(e.cmd)}: {e.stderr.strip()}")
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
