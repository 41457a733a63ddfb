"""`flywheel up`: the whole cycle as separate OS processes on one machine, supervised.

Processes (each also runnable alone, with the same flags, on another machine):
  storage      the NES hub: Zenoh router on loopback, SQLite + MCAP files under <data-dir>
  sketcher     `flywheel oracle-sketch --follow`: stands in for people at `flywheel sketch`
  reward       trains the task's reward model from the sketches, annotates every stored episode
  learner      fixed-ratio batches from NES with the learned rewards, D4PG updates, weights broadcast;
               or, with `[learner] kind = "online"`, `flywheel online serve` (SAC/DDPG + R2/STIR2 on the
               env's sparse reward, demonstrations = the scripted actors' episodes; deploy/online.toml)
  actor-<i>    one per actor: scripted experts, random_watcher, agent:<task> (the learner's policy),
               online:<task> (the online learner's exploring policy)

The embedded defaults are a short run that ends by itself: it ends when every process with a finite
amount of work (actors with an episode count, a learner with a step count) has exited 0, after the
reward service has annotated what was stored (at most `settle_s`). Processes without an end (storage,
reward, sketcher, `forever` actors) are then stopped. A process that dies is restarted with
exponential backoff (0.5 s doubling to 10 s, reset after 30 s of running), and the event is printed.
Ctrl-C or SIGTERM stops everything in order: producers first (actors seal and drain their spools),
storage last; nothing acknowledged is lost. Children run in their own process group (a terminal's
Ctrl-C reaches only `up`, which orders the shutdown) and get SIGTERM if `up` itself dies.

Everything the run writes goes under --data-dir: the store, spools, logs/, learner/, reward_models/,
up-status.json (what the status line shows, machine-readable) and run.rrd (the Rerun recording).
A TOML file (--config) can set everything; flags override it. See docs/CLUSTER.md. A file that lists
[[hosts]] describes a cluster on several machines (deploy.hosts): `--host NAME` runs that host's share,
with storage the hub at its address and every process holding that host's certificates.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import re
import signal
import sys
import time
import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

from actors.policies.mistakes import parse_mistakes
from deploy.hosts import Host, check_placement, host_from_table, host_named, host_of
from deploy.supervisor import ProcessSpec, StopStage, Supervisor
from wire.bus import BusConfig, open_session
from wire.cli import add_deprecated_spelling
from wire.keys import ACTOR_PATTERN_RE, Keys

log = logging.getLogger(__name__)

FLYWHEEL = (sys.executable, "-m", "deploy.cli")
ROLES = ("storage", "sketcher", "reward", "learner", "actor")
PRODUCER_GRACE_S = 8.0  # actors: finish the step, seal the episode, drain 3 s
STORAGE_GRACE_S = 6.0
COMMAND = (*FLYWHEEL, "--log-level", "INFO")
STOP_STAGES = (StopStage(None, PRODUCER_GRACE_S), StopStage(frozenset({"storage"}), STORAGE_GRACE_S))
"""Producers first (actors seal and drain their spools), storage last: nothing acknowledged is lost."""


# ---------------------------------------------------------------------------------------------------
# configuration


SCRIPTED = ("expert", "random_watcher")
DEFAULT_MISTAKES = "counterfactual"
"""How the cluster's scripted actors err by default (actors.policies.mistakes): with the gripper's mistakes
and tilted rotations, data that can teach a critic which actions matter; "paper" is the experts of old."""


@dataclass(frozen=True)
class ActorGroup:
    policy: str
    episodes: int | None = 2  # None: forever (stopped when the finite work is done)
    count: int = 1
    task: str | None = None  # None: the cluster's task
    mistakes: str | None = None  # scripted policies: `flywheel actor --mistakes` (None: DEFAULT_MISTAKES)
    host: str | None = None  # with [[hosts]]: the host these actors run on (deploy.hosts)
    args: tuple[str, ...] = ()  # more flags for each actor's command line, verbatim (e.g. --record DIR)

    def __post_init__(self) -> None:
        object.__setattr__(self, "args", tuple(str(a) for a in self.args))
        if self.mistakes is not None:
            if self.policy not in SCRIPTED and self.policy.partition(":")[0] != "intervene":
                raise ValueError(f"actors: mistakes are for {', '.join(SCRIPTED)} and intervene, not {self.policy!r}")
            parse_mistakes(self.mistakes)  # a bad profile or field is an error now, not in a child's log

    @property
    def mistakes_arg(self) -> tuple[str, ...]:
        """Scripted actors err as DEFAULT_MISTAKES unless told; an intervener's expert as the paper's unless told."""
        if self.policy in SCRIPTED:
            return ("--mistakes", self.mistakes or DEFAULT_MISTAKES)
        return ("--mistakes", self.mistakes) if self.mistakes else ()


@dataclass(frozen=True)
class RewardSettings:
    enabled: bool = True
    variant: str = "state"
    min_sketches: int = 6
    retrain_every: int = 20
    train_steps: int = 300


@dataclass(frozen=True)
class SketcherSettings:
    enabled: bool = True
    annotators: int = 1


LEARNER_KINDS = ("d4pg", "online")
LEARNED_POLICIES = ("agent", "online", "intervene")
"""Actor policies that follow a learner's weights: `agent[:<name>]` (batch RL), `online[:<name>]`, and
`intervene[:<name>]` (the batch-RL agent with the simulated intervener taking over when it goes wrong)."""


def learned(policy: str) -> bool:
    """Whether an actor policy (`agent`, `online:reach`, ...) runs a learner's weights."""
    return policy.partition(":")[0] in LEARNED_POLICIES
ONLINE_TASKS = ("reach", "push_button", "slide")  # learner.online.main.SERVE_TASKS (importing it here would import torch)


@dataclass(frozen=True)
class LearnerSettings:
    enabled: bool = True
    kind: str = "d4pg"  # "d4pg": batch RL from the store (`flywheel learner`); "online": `flywheel online serve`
    method: str = "sac-stir2"  # online only: learner.online.config.METHODS
    args: tuple[str, ...] = ()  # more flags for the learner's command line, verbatim (e.g. --hidden 64,64)
    steps: int | None = 200  # None: forever
    publish_every: int = 50
    batch_size: int = 16
    sequence_length: int = 10
    reward_source: str | None = None  # None: the reward model's annotations when a reward service runs, else env

    def __post_init__(self) -> None:
        object.__setattr__(self, "args", tuple(str(a) for a in self.args))
        if self.kind not in LEARNER_KINDS:
            raise ValueError(f"[learner]: kind must be one of {', '.join(LEARNER_KINDS)}, got {self.kind!r}")


@dataclass(frozen=True)
class SecuritySettings:
    """Mutual TLS on the cluster's bus (docs/SECURITY.md); off by default, as `up` runs on loopback."""

    certs: str | None = None
    """A folder made by `flywheel certs` for this host (`certs/<host>/`): ca.pem and <role>.pem/.key."""
    """With [[hosts]], the `flywheel certs --out` folder: each host uses <certs>/<its address>/ (or its own)."""
    access_control: bool = True
    """With certs: storage, the hub, enforces the role rules of wire.access on what it routes."""
    users_file: str | None = None
    """Zenoh user/password on top of TLS: storage's `--users-file` (`<role>:<password>` lines)."""
    password_dir: str | None = None
    """With users_file: a folder of `<role>.password` files; each process logs in as its role with its file."""
    identities: bool = False
    """With certs: each actor holds its own process certificate, `<certs>/actor@<actor id>.pem/.key` (`flywheel
    certs --ids actor:actor-0 actor:actor-1 ...`), and storage takes episode data only signed by one, under
    that actor's id (`--require-identity`); so no actor can put episodes under another's name."""

    def __post_init__(self) -> None:
        if self.certs is not None and (not isinstance(self.certs, str) or not self.certs):
            raise ValueError("[security]: certs must be a folder made by `flywheel certs`")
        if not isinstance(self.access_control, bool):
            raise ValueError("[security]: access_control must be true or false")
        for name in ("users_file", "password_dir"):
            value = getattr(self, name)
            if value is not None and (not isinstance(value, str) or not value):
                raise ValueError(f"[security]: {name} must be a path")
        if (self.users_file is None) != (self.password_dir is None):
            raise ValueError("[security]: users_file (storage's) and password_dir (everyone's) go together")
        if self.users_file is not None and self.certs is None:
            raise ValueError("[security]: user/password rides on TLS: give certs too")
        if not isinstance(self.identities, bool):
            raise ValueError("[security]: identities must be true or false")
        if self.identities and self.certs is None:
            raise ValueError("[security]: identities are process certificates: give certs too")

    @property
    def enabled(self) -> bool:
        return self.certs is not None

    def bus_args(self, role: str, identity: str = "") -> tuple[str, ...]:
        """The bus security flags of a process with `role` (none without certs); with `identities`, an actor
        named `identity` holds its own certificate (ValueError if it was not made)."""
        if self.certs is None:
            return ()
        folder = Path(self.certs)
        stem = role
        if self.identities and identity:
            from deploy.certs import identity_file

            stem = identity_file(role, identity)
            missing = [p for p in (folder / f"{stem}.pem", folder / f"{stem}.key") if not p.is_file()]
            if missing:
                raise ValueError(f"[security] identities: {missing[0]} is missing: make it with `flywheel certs --out "
                                 f"<the certs folder> --ids {role}:{identity} ...` (the CA there is reused)")
        args = ("--tls-ca", str(folder / "ca.pem"), "--tls-cert", str(folder / f"{stem}.pem"),
                "--tls-key", str(folder / f"{stem}.key"))
        if self.password_dir is not None:
            args += ("--user", role, "--password-file", str(Path(self.password_dir) / f"{role}.password"))
        if role == "storage" and self.users_file is not None:
            args += ("--users-file", self.users_file)
        if role == "storage" and self.identities:
            args += ("--require-identity",)
        return args + (("--access-control",) if role == "storage" and self.access_control else ())

    def bus_config(self, role: str, **values) -> BusConfig:
        """A BusConfig with `role`'s certificate (for `up`'s own status board)."""
        if self.certs is None:
            return BusConfig(**values)
        folder = Path(self.certs)
        if self.password_dir is not None:
            from wire.cli import read_password

            values.update(user=role, password=read_password(str(Path(self.password_dir) / f"{role}.password")))
        return BusConfig(tls_ca=str(folder / "ca.pem"), tls_cert=str(folder / f"{role}.pem"),
                         tls_key=str(folder / f"{role}.key"), **values)


PROCESS_ROLES = {"storage": "storage", "sketcher": "reader", "reward": "reward", "learner": "learner", "actor": "actor"}
"""The certificate each process of the plan holds: the oracle sketcher records sketches as the sketch UI does."""


DEFAULT_ACTORS = (ActorGroup("expert", 3), ActorGroup("random_watcher", 2), ActorGroup("agent", None))


@dataclass(frozen=True)
class ClusterConfig:
    task: str = "lift_green"
    cameras: str = "all"
    namespace: str = "local"
    port: int = 7447
    settle_s: float = 30.0
    status_every_s: float = 3.0
    rerun: bool = True  # every process logs into one Rerun recording, saved to <data-dir>/run.rrd
    actors: tuple[ActorGroup, ...] = DEFAULT_ACTORS
    reward: RewardSettings = field(default_factory=RewardSettings)
    sketcher: SketcherSettings = field(default_factory=SketcherSettings)
    learner: LearnerSettings = field(default_factory=LearnerSettings)
    security: SecuritySettings = field(default_factory=SecuritySettings)
    db: str | None = None  # storage's metadata URL (`flywheel storage --db`; None: SQLite in the data dir)
    storage_actors: tuple[str, ...] = ()  # storage's share (`flywheel storage --actors`); (): every actor
    hosts: tuple[Host, ...] = ()  # several hosts (deploy.hosts); () runs everything on this machine, on loopback
    host: str | None = None  # with hosts: the one this `up` runs (`--host`); None plans them all
    env: str | None = None  # any Gymnasium env for every actor (`flywheel actor --env`, docs/PLUGINS.md); None: the cage

    @property
    def endpoint(self) -> str:
        """Storage's endpoint, which every other process connects to: tls/ when the cluster has certificates;
        on loopback, or with [[hosts]] at the storage host's address."""
        storage = host_of(self.hosts, "storage")
        address = "127.0.0.1" if storage is None else storage.url_address
        return f"{'tls' if self.security.enabled else 'tcp'}/{address}:{self.port}"

    def placed_here(self, service: str) -> bool:
        """Whether this `up` runs `service` (always on one machine)."""
        return self.host is None or getattr(host_of(self.hosts, service), "name", None) == self.host

    def __post_init__(self) -> None:
        object.__setattr__(self, "hosts", tuple(self.hosts))
        if isinstance(self.storage_actors, str) or any(
                not isinstance(p, str) or not ACTOR_PATTERN_RE.match(p) for p in self.storage_actors):
            raise ValueError("storage_actors: a list of actor ids or patterns with $* (e.g. ['actor-0', 'robot1-$*']), "
                             f"got {self.storage_actors!r}")
        object.__setattr__(self, "storage_actors", tuple(self.storage_actors))
        if not self.actors:
            raise ValueError("a cluster needs at least one actor")
        if self.hosts:
            check_placement(self.hosts, {"storage": True, "sketcher": self.sketcher.enabled,
                                         "reward": self.reward.enabled, "learner": self.learner.enabled},
                            [g.host for g in self.actors])
            if self.host is not None:
                host_named(self.hosts, self.host)
        elif self.host is not None:
            raise ValueError("--host names one of the config's [[hosts]], and this config has none")
        elif any(g.host is not None for g in self.actors):
            raise ValueError("[[actors]]: host names one of the [[hosts]], and this config has none")
        for group in self.actors:
            if group.count < 1:
                raise ValueError(f"actors: count must be at least 1, got {group.count}")
            if group.episodes is not None and group.episodes < 1:
                raise ValueError(f"actors: episodes must be at least 1 or 'forever', got {group.episodes}")
        online = self.learner.enabled and self.learner.kind == "online"
        if self.env is not None:
            self._check_plugin_env()
        elif online and self.task not in ONLINE_TASKS:
            raise ValueError(f"the online learner runs {', '.join(ONLINE_TASKS)}, not {self.task!r}")
        if online and any(g.policy in ("agent", "intervene") for g in self.actors):
            raise ValueError("with [learner] kind = 'online' the learned actors are 'online', not 'agent' or 'intervene'")
        if not online and any(g.policy == "online" for g in self.actors):
            raise ValueError("'online' actors need [learner] kind = 'online'")

    def _check_plugin_env(self) -> None:
        """Another env has no progress measure to sketch from and no scripted experts; its rewards come from
        people's sketches (`flywheel sketch`), the reward service and D4PG reading its recorded streams."""
        if self.sketcher.enabled:
            raise ValueError("with env, turn off [sketcher] (enabled = false): the oracle sketcher draws from the "
                             "cage's progress measure; people sketch the env's episodes at `flywheel sketch`")
        for group in self.actors:
            if group.policy in SCRIPTED or group.policy.partition(":")[0] == "intervene":
                raise ValueError(f"with env, actors run 'online', 'agent' or your own policy, not {group.policy!r}")

    def policy_of(self, group: ActorGroup) -> str:
        """`agent` / `online` alone mean the (online) learner's policy for the cluster's task."""
        return f"{group.policy}:{self.task}" if group.policy in LEARNED_POLICIES else group.policy

    @property
    def reward_source(self) -> str:
        if self.learner.reward_source is not None:
            return self.learner.reward_source
        return f"annotation:{self.task}:latest" if self.reward.enabled else "env"


def _episodes(value) -> int | None:
    if value in (None, "forever"):
        return None
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"episodes/steps must be an integer or 'forever', got {value!r}")
    return value


def _section(cls, table: dict, name: str):
    known = {f.name for f in fields(cls)}
    unknown = set(table) - known
    if unknown:
        raise ValueError(f"[{name}]: unknown setting {sorted(unknown)[0]!r} (known: {', '.join(sorted(known))})")
    if "steps" in table:
        table = {**table, "steps": _episodes(table["steps"])}
    return cls(**table)


def config_from_toml(text: str) -> ClusterConfig:
    """A ClusterConfig from TOML text; unknown keys are errors, so a typo never goes unnoticed."""
    data = tomllib.loads(text)
    sections = {"reward": RewardSettings, "sketcher": SketcherSettings, "learner": LearnerSettings,
                "security": SecuritySettings}
    kwargs = {}
    for key, value in data.items():
        if key in sections:
            kwargs[key] = _section(sections[key], value, key)
        elif key == "actors":
            kwargs["actors"] = tuple(_actor_group(a) for a in value)
        elif key == "hosts":
            kwargs["hosts"] = tuple(host_from_table(h) for h in value)
        elif key in {f.name for f in fields(ClusterConfig)}:
            kwargs[key] = value
        else:
            raise ValueError(f"unknown setting {key!r}")
    if kwargs.get("host") is not None:
        raise ValueError("host is chosen with `flywheel up --host NAME`, not in the file")
    if kwargs.get("env") is not None and "task" not in kwargs:  # another env's episodes go under its id
        kwargs["task"] = re.sub(r"[^A-Za-z0-9_.-]", "_", str(kwargs["env"]).rpartition(":")[2])[:64]
    return ClusterConfig(**kwargs)


def for_host(config: ClusterConfig, name: str) -> ClusterConfig:
    """One host's share of a config with [[hosts]]: `plan` then keeps only its processes, and every
    process holds this host's certificates (<certs>/<address>/ unless the host names its own folder)."""
    if not config.hosts:
        raise ValueError("--host names one of the config's [[hosts]], and this config has none")
    host = host_named(config.hosts, name)
    security = config.security
    if security.enabled:
        folder = host.certs or str(Path(security.certs) / host.address)
        security = replace(security, certs=folder)
    return replace(config, host=name, security=security)


def _actor_group(table: dict) -> ActorGroup:
    unknown = set(table) - {f.name for f in fields(ActorGroup)}
    if unknown:
        raise ValueError(f"[[actors]]: unknown setting {sorted(unknown)[0]!r}")
    return ActorGroup(**{**table, "episodes": _episodes(table.get("episodes", 2))})


def parse_actor_list(text: str, episodes: int | None) -> tuple[ActorGroup, ...]:
    """`expert,random_watcher,agent*2` -> actor groups with `episodes` each (agent / online ones run until the end)."""
    groups = []
    for item in (x.strip() for x in text.split(",")):
        if not item:
            continue
        policy, _, count = item.partition("*")
        groups.append(ActorGroup(policy, None if learned(policy) else episodes, int(count or 1)))
    return tuple(groups)


def sketches_planned(config: ClusterConfig) -> int | None:
    """Sketches the oracle sketcher can make of the cluster's task from the planned actors' episodes (one per
    episode and annotator, every host's actors counted); None without an end (an actor of the task runs
    until the finite work is done)."""
    groups = [g for g in config.actors if (g.task or config.task) == config.task]
    if any(g.episodes is None for g in groups):
        return None
    return config.sketcher.annotators * sum(g.episodes * g.count for g in groups)


def unfinishable(config: ClusterConfig) -> tuple[str | None, str | None]:
    """(why the plan can never finish, or None; a warning about a plan that finishes short of its purpose,
    or None). The reward service trains the task's first model at `min_sketches` sketches and annotates
    nothing before; a D4PG learner on `annotation:` rewards samples nothing until then, so its finite
    updates never end if the actors cannot give the sketcher that many episodes."""
    if not (config.reward.enabled and config.sketcher.enabled):
        return None, None
    planned, needed = sketches_planned(config), config.reward.min_sketches
    if planned is None or planned >= needed:
        return None, None
    episodes = planned // config.sketcher.annotators
    short = (f"the reward service trains its first model at {needed} sketches (min_sketches), and the actors' "
             f"{episodes} episodes of {config.task} sketched by {config.sketcher.annotators} annotator(s) make "
             f"{planned}")
    fixes = ("give more --episodes, an actor that runs until the end (agent), a smaller [reward] min_sketches "
             "in --config, or --no-reward")
    learner = config.learner
    if (learner.enabled and learner.kind == "d4pg" and learner.steps is not None
            and config.reward_source.startswith("annotation:")):
        return (f"this plan cannot finish: {short}; the learner's {learner.steps} updates on {config.reward_source} "
                f"rewards would wait for that model forever; {fixes}"), None
    return None, f"warning: {short}, so no reward model will be trained; {fixes}"


# ---------------------------------------------------------------------------------------------------
# the processes


def plan(config: ClusterConfig, data_dir: Path) -> list[ProcessSpec]:
    """The processes of the cluster, in start order."""
    endpoint = config.endpoint
    client = ("--connect", endpoint, "--namespace", config.namespace)
    db = ("--db", config.db) if config.db else ()
    share = ("--actors", ",".join(config.storage_actors)) if config.storage_actors else ()
    specs = [ProcessSpec("storage", "storage", ("storage", "--data-dir", str(data_dir), "--listen", endpoint,
                                                "--namespace", config.namespace, *db, *share), False)]
    if config.sketcher.enabled:
        specs.append(ProcessSpec("sketcher", "sketcher", (
            "oracle-sketch", "--follow", "--task", config.task, "--annotators", str(config.sketcher.annotators),
            *client), False))
    if config.reward.enabled:
        r = config.reward
        specs.append(ProcessSpec("reward", "reward", (
            "reward", "--tasks", config.task, "--model-dir", str(data_dir / "reward_models"), "--variant", r.variant,
            "--min-sketches", str(r.min_sketches), "--retrain-every", str(r.retrain_every),
            "--train-steps", str(r.train_steps), *client), False))
    if config.learner.enabled and config.learner.kind == "online":
        lc = config.learner
        specs.append(ProcessSpec("learner", "learner", (
            "online", "serve", "--policy-name", config.task, "--task", config.task, "--method", lc.method,
            "--checkpoint-dir", str(data_dir / "online_learner"), "--publish-every", str(lc.publish_every), "--updates", "forever" if lc.steps is None else str(lc.steps),
            *lc.args, *client), lc.steps is not None))
    elif config.learner.enabled:
        lc = config.learner
        specs.append(ProcessSpec("learner", "learner", (
            "learner", "--policy-name", config.task, "--task", config.task, "--reward-source", config.reward_source,
            "--checkpoint-dir", str(data_dir / "learner"), "--publish-every", str(lc.publish_every),
            "--updates", "forever" if lc.steps is None else str(lc.steps), "--batch-size", str(lc.batch_size),
            "--sequence-length", str(lc.sequence_length), *lc.args, *client), lc.steps is not None))
    i = 0  # actor ids and seeds numbered over every host: each host's share plans the same ones
    for group in config.actors:
        for _ in range(group.count):
            policy = config.policy_of(group)
            if config.host is not None and group.host != config.host:
                i += 1
                continue
            env = ("--env", config.env) if config.env is not None else ()
            specs.append(ProcessSpec(f"actor-{i}", "actor", (
                "actor", "--actor-id", f"actor-{i}", *env, "--policy", policy, "--task", group.task or config.task,
                "--episodes", "forever" if group.episodes is None else str(group.episodes), "--seed", str(1000 * i),
                "--cameras", config.cameras, "--spool-dir", str(data_dir / "spool"), *group.mistakes_arg, *group.args, *client),
                group.episodes is not None))
            i += 1
    if config.host is not None:  # one host's share: its services (actors were chosen above)
        specs = [s for s in specs if s.role == "actor" or config.placed_here(s.name)]
        if not specs:
            raise ValueError(f"host {config.host!r} runs nothing: no service and no actor group is placed on it")
    if config.security.enabled:  # each process holds its role's certificate
        specs = [replace(s, argv=(*s.argv, *config.security.bus_args(PROCESS_ROLES[s.role], _actor_id(s))))
                 for s in specs]
    return specs


def _actor_id(spec: ProcessSpec) -> str:
    """The `--actor-id` an actor process is started with ("" for the other processes)."""
    argv = spec.argv
    return argv[argv.index("--actor-id") + 1] if spec.role == "actor" and "--actor-id" in argv else ""


# ---------------------------------------------------------------------------------------------------
# status


class StatusBoard:
    """Every process's status queryable (flywheel/<ns>/status/<role>/<id>), read over one client session."""

    def __init__(self, endpoint: str, namespace: str, security: SecuritySettings | None = None, *,
                 wait_s: float = 60.0) -> None:
        from wire.nes import NesClient

        self.keys = Keys(namespace)
        bus = (security or SecuritySettings()).bus_config("reader", namespace=namespace, mode="client", connect=(endpoint,))
        self.session = open_session(bus, wait_s=wait_s)
        self.nes = NesClient(self.session, self.keys, timeout_s=5.0)

    def read(self, timeout_s: float = 1.0) -> dict[str, dict]:
        """{process name: its status}; storage is `storage`, the reward service `reward`, actors by id."""
        out = {}
        for reply in self.session.get(self.keys.all_status(), timeout=timeout_s):
            if reply.ok is None:
                continue
            role, process_id = str(reply.ok.key_expr).split("/")[-2:]
            try:
                body = json.loads(reply.ok.payload.to_bytes())
            except ValueError:
                continue
            names = {"storage": "storage", "reward": "reward", "learner": "learner", "online_learner": "learner"}
            out[names.get(role, process_id)] = body
        return out

    def close(self) -> None:
        self.session.close()


def status_line(elapsed_s: float, supervisor: Supervisor, statuses: dict[str, dict]) -> str:
    parts = [f"{elapsed_s:6.0f}s"]
    for name, m in supervisor.processes.items():
        s = statuses.get(name) or {}
        state = "done" if m.done else ("up" if m.alive else "DOWN")
        restarts = f" r{m.restarts}" if m.restarts else ""
        if m.spec.role == "storage" and s:
            detail = f"{s.get('stored', 0)} stored, {s.get('steps_stored', 0)} steps"
        elif m.spec.role == "reward" and s:
            detail = f"{s.get('models_trained', 0)} models, {s.get('annotations_stored', 0)} annotated"
        elif m.spec.role == "learner" and s and "updates" in s:  # the online learner
            detail = (f"update {s['updates']}{_of(m.spec, '--updates')} v{s.get('version', 0)}, "
                      f"success {s.get('success_rate', 0):.2f}, {s.get('demo_transitions', 0)} demo steps")
        elif m.spec.role == "learner" and s:
            loss = f" critic {s['critic_loss']:.3f}" if "critic_loss" in s else ""
            detail = f"step {int(s.get('steps', 0))}{_of(m.spec, '--updates')}{loss}" + (" (waiting for data)" if s.get("waiting_for") else "")
        elif m.spec.role == "actor" and s:
            version = f" v{s['policy_version']}" if learned(s.get("policy", "")) else ""
            detail = f"{s.get('episodes', 0)}{_of(m.spec, '--episodes')} ep {s.get('steps_per_s', 0):.0f} st/s{version}"
        else:
            detail = ""
        parts.append(f"{name} {state}{restarts}" + (f": {detail}" if detail else ""))
    return " | ".join(parts)


def _of(spec: ProcessSpec, flag: str) -> str:
    """'/N' for a process with N units of work (its progress), '' for one that runs until stopped."""
    value = spec.argv[spec.argv.index(flag) + 1] if flag in spec.argv else "forever"
    return "" if value == "forever" else f"/{value}"


ANNOTATION_BACKLOG_SQL = (
    "SELECT count(*) FROM episodes e WHERE e.complete AND e.file_path <> '' AND NOT EXISTS ("
    "SELECT 1 FROM reward_annotations a WHERE a.episode_id = e.episode_id AND a.task = ? AND a.version = "
    "(SELECT max(version) FROM reward_models WHERE task = ?))"
)


def annotation_backlog(board: StatusBoard, task: str) -> int | None:
    """Complete stored episodes without an annotation by the task's newest reward model; None if unknown."""
    try:
        if not board.nes.query("SELECT 1 FROM reward_models WHERE task = ?", [task]).rows:
            return None
        return int(board.nes.query(ANNOTATION_BACKLOG_SQL, [task, task]).rows[0][0])
    except Exception as e:  # storage busy or away: unknown this round
        log.info("up: annotation backlog unknown: %s", e)
        return None


def _write_json(path: Path, body: dict) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(body, indent=1, default=str))
    os.replace(tmp, path)


# ---------------------------------------------------------------------------------------------------
# the command


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("up", help="run the whole cluster on this machine (storage, sketcher, reward, learner, "
                                         "actors), supervised; a short run on the embedded defaults")
    p.add_argument("--data-dir", default="data", help="everything the run writes goes here (default ./data)")
    p.add_argument("--config", metavar="TOML", help="cluster config file (docs/CLUSTER.md); flags override it")
    p.add_argument("--task", help="target task (default lift_green)")
    p.add_argument("--actors", metavar="LIST",
                   help="actor policies, e.g. expert,random_watcher,agent*2 (agent = the learner's policy, runs until "
                        "the end); default expert,random_watcher,agent")
    p.add_argument("--episodes", type=_count_arg, help="episodes per scripted actor (default 2-3), or forever")
    p.add_argument("--learner-updates", type=_count_arg, metavar="N|forever",
                   help="learner updates (default 200), or forever")
    add_deprecated_spelling(p, "--learner-steps", "--learner-updates", dest="learner_updates", type=_count_arg)
    p.add_argument("--cameras", help="all | none | comma-separated cameras (default all)")
    p.add_argument("--no-reward", action="store_true", help="no reward service or sketcher (the learner uses env rewards)")
    p.add_argument("--no-learner", action="store_true", help="no learner (actors and storage only)")
    p.add_argument("--listen", metavar="ENDPOINT", help="storage's endpoint, which every process connects to: "
                   "tcp/127.0.0.1:PORT (tls/ with --certs, the storage host's address with [[hosts]]); only "
                   "its port can be chosen (default 7447)")
    add_deprecated_spelling(p, "--port", "--listen tcp/127.0.0.1:PORT", dest="port", type=int)
    p.add_argument("--namespace")
    p.add_argument("--status-every-s", type=float, help="seconds between status lines (default 3)")
    p.add_argument("--viewer", action="store_true", help="open Rerun's native viewer on the run (needs a display)")
    p.add_argument("--web", action="store_true", help="serve Rerun's web viewer on loopback and print its address")
    p.add_argument("--no-rerun", action="store_true", help="no Rerun recording (no run.rrd)")
    p.add_argument("--certs", metavar="DIR", help="run the bus over mutual TLS with access control, each process "
                                                  "holding its role's certificate from DIR (`flywheel certs --out certs`: "
                                                  "certs/localhost); docs/SECURITY.md")
    p.add_argument("--host", metavar="NAME", help="with a config that lists [[hosts]]: run only the processes placed "
                                                  "on this host (docs/CLUSTER.md, 'Several hosts')")
    p.add_argument("--db", metavar="URL", help="storage's metadata database, e.g. postgresql://nes@db1/nes "
                                               "(default SQLite in the data dir)")
    p.set_defaults(func=main)


def _count_arg(text: str) -> int | str:
    """An integer >= 1, or the string 'forever' (kept apart from an absent flag, which is None)."""
    if text == "forever":
        return text
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: an integer or 'forever'") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: at least 1")
    return value


def config_from_args(args: argparse.Namespace) -> ClusterConfig:
    config = config_from_toml(Path(args.config).read_text()) if args.config else ClusterConfig()
    changes = {k: getattr(args, k) for k in ("task", "cameras", "port", "namespace", "status_every_s", "db")
               if getattr(args, k, None) is not None}
    config = replace(config, **changes)
    if args.actors is not None or args.episodes is not None:
        episodes = {None: 2, "forever": None}.get(args.episodes, args.episodes)
        if args.actors is None:  # only the count changes
            config = replace(config, actors=tuple(g if g.episodes is None else replace(g, episodes=episodes)
                                                  for g in config.actors))
        else:
            config = replace(config, actors=parse_actor_list(args.actors, episodes))
    if args.no_rerun:
        config = replace(config, rerun=False)
    if args.certs is not None:
        config = replace(config, security=replace(config.security, certs=args.certs))
    if args.no_reward:
        config = replace(config, reward=replace(config.reward, enabled=False),
                         sketcher=replace(config.sketcher, enabled=False))
    if args.no_learner:
        config = replace(config, learner=replace(config.learner, enabled=False),
                         actors=tuple(g for g in config.actors if not learned(g.policy)) or config.actors)
    if getattr(args, "learner_updates", None) is not None:
        steps = None if args.learner_updates == "forever" else args.learner_updates
        config = replace(config, learner=replace(config.learner, steps=steps))
    if getattr(args, "listen", None) is not None:
        config = with_listen(config, args.listen)
    if getattr(args, "host", None) is not None:
        config = for_host(config, args.host)
    elif config.hosts:
        raise ValueError(f"the config places processes on hosts ({', '.join(h.name for h in config.hosts)}): "
                         "say which one this is with --host NAME")
    return config


def with_listen(config: ClusterConfig, endpoint: str) -> ClusterConfig:
    """The config with storage's port taken from `--listen ENDPOINT`, which must otherwise be the endpoint
    the plan gives storage (its protocol and address follow from --certs and [[hosts]])."""
    protocol_address, _, port = endpoint.rpartition(":")
    if not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"--listen {endpoint!r}: give an endpoint like tcp/127.0.0.1:7447")
    config = replace(config, port=int(port))
    if config.endpoint != endpoint:
        raise ValueError(f"--listen {endpoint!r}: this plan's storage listens at {config.endpoint} (tls/ with "
                         "certificates, the storage host's address with [[hosts]]); only the port can be chosen")
    return config


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def main(args: argparse.Namespace) -> int:
    from actors.episodes import parse_cameras

    try:
        config = config_from_args(args)
        parse_cameras(config.cameras)
    except (ValueError, OSError, tomllib.TOMLDecodeError, argparse.ArgumentTypeError) as e:
        print(f"flywheel up: bad config: {e}", file=sys.stderr)
        return 2
    if not config.learner.enabled and any(learned(g.policy) for g in config.actors):
        print("flywheel up: agent actors need the learner", file=sys.stderr)
        return 2
    never, short = unfinishable(config)
    if never:
        print(f"flywheel up: {never}", file=sys.stderr)
        return 2
    if short:
        print(f"flywheel up: {short}", file=sys.stderr, flush=True)
    data_dir = Path(args.data_dir)
    logs = data_dir / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    endpoint = config.endpoint
    try:
        specs = plan(config, data_dir)
    except ValueError as e:
        print(f"flywheel up: bad config: {e}", file=sys.stderr)
        return 2
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    hub = None
    if config.rerun:
        hub = _start_rerun(config, specs, data_dir, viewer=args.viewer, web=args.web)
        if hub is not None:
            env.update(hub.env)
    supervisor = Supervisor(specs, logs, env, logs / "events.log", command=COMMAND, stop_stages=STOP_STAGES)
    print(f"flywheel up: {', '.join(s.name + ('' if s.role != 'actor' else ' ' + s.argv[4]) for s in specs)}; "
          f"task {config.task}; data in {data_dir}; logs in {logs}"
          + (f"; host {config.host}, storage at {endpoint}" if config.host else ""), flush=True)
    local_storage = any(s.name == "storage" for s in specs)
    # with several hosts, a host's share may start before the storage host's: wait longer for it
    storage_wait_s = 60.0 if local_storage else 600.0
    waits_for_annotations = config.reward.enabled and config.placed_here("reward")
    # SIGTERM stops the cluster like Ctrl-C; SIGINT explicitly too (a background job inherits it ignored)
    previous = {s: signal.signal(s, _interrupt) for s in (signal.SIGINT, signal.SIGTERM)}
    board: StatusBoard | None = None
    began = time.monotonic()
    interrupted = False
    statuses: dict[str, dict] = {}
    policies: dict = {}
    try:
        if local_storage:
            supervisor.start(["storage"])
        board = StatusBoard(endpoint, config.namespace, config.security, wait_s=storage_wait_s)
        deadline = time.monotonic() + storage_wait_s
        while "storage" not in (statuses := board.read(0.5)):
            supervisor.poll()
            if time.monotonic() > deadline:
                where = f"see {logs / 'storage.log'}" if local_storage else f"nothing answered at {endpoint}"
                print(f"flywheel up: storage did not start; {where}", file=sys.stderr)
                return 1
        supervisor.start([s.name for s in specs if s.name != "storage"])
        next_status = time.monotonic()
        settle_deadline = None
        next_backlog_check = 0.0
        while True:
            supervisor.poll()
            now = time.monotonic()
            if now >= next_status:
                statuses.update(board.read(1.0))  # a process that has exited keeps its last status
                print(status_line(now - began, supervisor, statuses), flush=True)
                _write_json(data_dir / "up-status.json", {"elapsed_s": now - began,
                                                          "processes": supervisor.snapshot(statuses),
                                                          "events": supervisor.events[-50:]})
                next_status = time.monotonic() + config.status_every_s
            if supervisor.finite_work_done() and now >= next_backlog_check:
                if settle_deadline is None:
                    settle_deadline = now + (config.settle_s if waits_for_annotations else 0.0)
                backlog = annotation_backlog(board, config.task) if waits_for_annotations else 0
                next_backlog_check = now + 1.0  # two SQL queries over the bus: once a second is plenty
                if backlog == 0 or now >= settle_deadline:
                    if backlog:
                        print(f"flywheel up: {backlog} episodes still unannotated after {config.settle_s:.0f} s",
                              flush=True)
                    break
            time.sleep(0.2)
    except KeyboardInterrupt:
        interrupted = True
        print("flywheel up: stopping (interrupted)", flush=True)
    finally:
        for signum in previous:  # a second signal must not cut the orderly stop short
            signal.signal(signum, signal.SIG_IGN)
        try:
            if board is not None:
                try:
                    statuses.update(board.read(1.0))
                    rows = board.nes.query("SELECT count(*), max(version) FROM policies WHERE name = ?",
                                             [config.task]).rows
                    policies = {"versions": rows[0][0], "newest": rows[0][1]}
                except Exception:  # the final figures are a nicety; stopping matters more
                    pass
            supervisor.stop()
        finally:
            if board is not None:
                board.close()
            if hub is not None:  # after every logging process has gone: the file is then complete
                print(f"flywheel up: Rerun recording saved to {hub.stop(keep_viewer=args.viewer)}", flush=True)
            for signum, handler in previous.items():
                signal.signal(signum, handler)
    _write_json(data_dir / "up-status.json", {"elapsed_s": time.monotonic() - began,
                                              "processes": supervisor.snapshot(statuses),
                                              "events": supervisor.events[-50:], "finished": not interrupted})
    summary = _summary(data_dir, statuses, policies)
    print(f"flywheel up: {'stopped' if interrupted else 'done'} after {time.monotonic() - began:.1f} s; {summary}",
          flush=True)
    print(f"try: flywheel query --data-dir {data_dir} "
          "\"SELECT policy_name, episode_type, count(*), avg(env_success), max(policy_version) FROM episodes GROUP BY 1, 2\"")
    return 130 if interrupted else 0


def _start_rerun(config: ClusterConfig, specs: list[ProcessSpec], data_dir: Path, *, viewer: bool, web: bool):
    """The Rerun hub (docs/RERUN.md), or None if it cannot start (the run goes on without the live view)."""
    from actors.episodes import parse_cameras
    from deploy.rerun_hub import start_hub

    try:
        hub = start_hub(data_dir, viewer=viewer, web=web, actor_ids=[s.name for s in specs if s.role == "actor"],
                        cameras=tuple(parse_cameras(config.cameras)), tasks=(config.task,))
    except Exception as e:  # a missing display or binary must not stop the cluster
        print(f"flywheel up: no Rerun recording: {e}", file=sys.stderr, flush=True)
        return None
    print(f"flywheel up: Rerun recording -> {hub.rrd_path}; live: rerun --connect {hub.url}"
          + (f"; web viewer: {hub.web_url}" if hub.web_url else ""), flush=True)
    return hub


def _summary(data_dir: Path, statuses: dict[str, dict], policies: dict) -> str:
    s = statuses.get("storage") or {}
    text = (f"storage made {s.get('stored', 0)} episodes durable ({s.get('steps_stored', 0)} steps, "
            f"{s.get('bytes_stored', 0) / 1e6:.1f} MB)")
    if policies.get("versions"):  # from NES's policies table: the learner's status may be gone by now
        text += f"; {policies['versions']} policy versions recorded, the newest v{policies['newest']}"
    reward = statuses.get("reward")
    if reward:
        text += f"; reward: {reward.get('models_trained', 0)} models, {reward.get('annotations_stored', 0)} annotations"
    return text + f"; in {data_dir}"
