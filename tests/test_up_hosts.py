"""`flywheel up --config cluster.toml --host NAME`: one TOML for several hosts, each host's share of the plan."""

from __future__ import annotations

import pytest

from deploy.cli import build_parser
from deploy.up import config_from_args, config_from_toml, plan

CLUSTER = """
task = "reach"
namespace = "lab"
port = 7500
db = "postgresql://nes@10.0.0.1/nes"
[reward]
enabled = false
[sketcher]
enabled = false
[learner]
steps = "forever"
[security]
certs = "/etc/fw/certs"
users_file = "/etc/fw/users"
password_dir = "/etc/fw/pw"
[[hosts]]
name = "nes1"
address = "10.0.0.1"
services = ["storage"]
[[hosts]]
name = "gpu1"
address = "10.0.0.2"
services = ["learner"]
[[hosts]]
name = "robot1"
address = "10.0.0.3"
[[hosts]]
name = "robot2"
address = "10.0.0.4"
certs = "/opt/robot2-certs"
[[actors]]
policy = "random_watcher"
host = "robot1"
[[actors]]
policy = "agent"
count = 2
episodes = "forever"
host = "robot2"
"""


def share(tmp_path, host: str, text: str = CLUSTER, *flags: str) -> dict:
    path = tmp_path / "cluster.toml"
    path.write_text(text)
    args = build_parser().parse_args(["up", "--config", str(path), "--host", host, *flags])
    return {s.name: s.argv for s in plan(config_from_args(args), tmp_path / "data")}


def value(argv: tuple[str, ...], flag: str) -> str:
    return argv[argv.index(flag) + 1]


def test_multihost_each_host_runs_only_its_share_over_tls_to_the_storage_host(tmp_path):
    shares = {h: share(tmp_path, h) for h in ("nes1", "gpu1", "robot1", "robot2")}
    assert {h: list(s) for h, s in shares.items()} == {
        "nes1": ["storage"], "gpu1": ["learner"], "robot1": ["actor-0"], "robot2": ["actor-1", "actor-2"]}
    storage = shares["nes1"]["storage"]
    assert value(storage, "--listen") == "tls/10.0.0.1:7500"  # the hub, on its own address
    assert value(storage, "--db") == "postgresql://nes@10.0.0.1/nes"
    assert value(storage, "--users-file") == "/etc/fw/users" and "--access-control" in storage
    assert value(storage, "--tls-cert") == "/etc/fw/certs/10.0.0.1/storage.pem"
    learner = shares["gpu1"]["learner"]
    assert value(learner, "--connect") == "tls/10.0.0.1:7500" and "--listen" not in learner
    assert value(learner, "--tls-key") == "/etc/fw/certs/10.0.0.2/learner.key"
    assert value(learner, "--user") == "learner" and value(learner, "--password-file") == "/etc/fw/pw/learner.password"
    assert value(learner, "--reward-source") == "env"
    # actor ids and seeds are numbered over the whole cluster, so they never collide across hosts
    actors = {**shares["robot1"], **shares["robot2"]}
    assert [value(a, "--actor-id") for a in actors.values()] == ["actor-0", "actor-1", "actor-2"]
    assert [value(a, "--seed") for a in actors.values()] == ["0", "1000", "2000"]
    assert value(actors["actor-1"], "--policy") == "agent:reach"
    assert value(actors["actor-2"], "--tls-cert") == "/opt/robot2-certs/actor.pem"  # the host's own folder
    for argv in actors.values():
        assert value(argv, "--connect") == "tls/10.0.0.1:7500" and "--access-control" not in argv


def test_multihost_single_host_configs_and_flags_are_unchanged(tmp_path):
    path = tmp_path / "one.toml"
    path.write_text("task = 'reach'\n[[actors]]\npolicy = 'expert'\n")
    specs = plan(config_from_args(build_parser().parse_args(["up", "--config", str(path), "--db", "postgresql:///x"])),
                 tmp_path)
    assert [s.name for s in specs] == ["storage", "sketcher", "reward", "learner", "actor-0"]
    assert value(specs[0].argv, "--listen") == "tcp/127.0.0.1:7447" and value(specs[0].argv, "--db") == "postgresql:///x"


@pytest.mark.parametrize("change, match", [
    (("services = [\"learner\"]", "services = []"), "learner is on no host"),
    (("services = [\"learner\"]", "services = [\"storage\"]"), "storage is placed on nes1 and gpu1"),
    (("services = [\"learner\"]", "services = [\"lerner\"]"), "unknown service 'lerner'"),
    (("host = \"robot1\"", "host = \"robot9\""), "host 'robot9' is not one of"),
    (("host = \"robot1\"", ""), "every actor group names its host"),
    (("name = \"gpu1\"", "name = \"nes1\""), "host names must be distinct"),
    (("address = \"10.0.0.2\"", "address = \"10.0.0.2\"\nport = 1"), "unknown setting 'port'"),
    (("password_dir = \"/etc/fw/pw\"", ""), "users_file .* and password_dir .* go together"),
])
def test_multihost_bad_placements_are_refused_naming_the_problem(tmp_path, change, match):
    with pytest.raises(ValueError, match=match):
        config_from_toml(CLUSTER.replace(*change, 1))


def test_multihost_host_flag_is_required_and_must_be_known(tmp_path):
    path = tmp_path / "cluster.toml"
    path.write_text(CLUSTER)
    with pytest.raises(ValueError, match="--host NAME"):
        config_from_args(build_parser().parse_args(["up", "--config", str(path)]))
    with pytest.raises(ValueError, match="'gpu9' is not one of"):
        share(tmp_path, "gpu9")
    one = tmp_path / "one.toml"
    one.write_text("task = 'reach'\n")
    with pytest.raises(ValueError, match="has none"):
        config_from_args(build_parser().parse_args(["up", "--config", str(one), "--host", "nes1"]))
    with pytest.raises(ValueError, match="runs nothing"):
        share(tmp_path, "spare", CLUSTER + "[[hosts]]\nname = 'spare'\naddress = '10.0.0.9'\n")
