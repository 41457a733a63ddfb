"""`flywheel actor`: one actor process streaming its episodes to storage."""

from __future__ import annotations

import argparse
import dataclasses
import logging
import re
import sys
from pathlib import Path

from actors import plugins
from actors.cage import TASKS
from actors.config import ActorConfig
from actors.episodes import CONDITIONS, add_labels_argument, add_mistakes_argument, parse_cameras
from actors.cage import CageEnv
from actors.policies import BUS_PREFIXES, FILE_PREFIX, POLICY_NAMES, make_policy
from actors.policies.intervener import InterventionRules, parse_rules
from actors.runner import control_period_of
from actors.service import ActorService
from wire.cli import UserError, add_bus_arguments, add_deprecated_spelling, bus_config, count_or_forever, stop_event_on_signals
from wire.bus import open_session
from wire.messages import IDENTIFIER_RE, EpisodeEnd, EpisodeType
from wire.policy_weights import WeightsError
from wire.progress import progress_bar, say

log = logging.getLogger(__name__)


def policy_name(text: str) -> str:
    prefix, _, name = text.partition(":")
    if text in POLICY_NAMES or (prefix + ":" in BUS_PREFIXES and IDENTIFIER_RE.match(name)):
        return text
    if prefix + ":" == FILE_PREFIX and name:
        if not Path(name).is_file():
            raise argparse.ArgumentTypeError(f"{text!r}: no such policy file")
        return text
    if plugins.is_plugin_policy(text):  # loaded (and refused in one line if it cannot be) when the env is built
        return text
    installed = ", ".join(sorted(plugins.installed_policies()))
    raise argparse.ArgumentTypeError(f"{text!r}: choose {', '.join(POLICY_NAMES)}, agent:<name>, online:<name>, "
                                     "intervene:<name>, file:<path>, module:callable"
                                     + (f" or an installed policy ({installed})" if installed else ""))


def add_plugin_arguments(p: argparse.ArgumentParser) -> None:
    """--env, --env-kwargs, --control-period-s (`flywheel actor`, `flywheel eval`; docs/PLUGINS.md)."""
    p.add_argument("--env", metavar="ID|MODULE:CALLABLE",
                   help="run any Gymnasium env instead of the cage: a registered id (e.g. InvertedPendulum-v5) or "
                        "module:callable returning an env; its episodes are recorded under --task (default: the id)")
    p.add_argument("--env-kwargs", type=env_kwargs_arg, default={}, metavar="JSON",
                   help="keyword arguments of the env's constructor, a JSON object (with --env)")
    p.add_argument("--control-period-s", type=float, default=None, metavar="S",
                   help="seconds between actions, as recorded (with --env; default: the env's dt or render_fps)")


def env_kwargs_arg(text: str) -> dict:
    try:
        return plugins.env_kwargs(text)
    except plugins.PluginError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def intervention_rules(text: str) -> InterventionRules:
    try:
        return parse_rules(text)
    except (ValueError, TypeError) as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def task_of(args: argparse.Namespace) -> str:
    """--task, checked against the cage's tasks without --env; with --env any name, by default the env's id."""
    if args.env is None:
        task = args.task or "lift_green"
        if task not in TASKS:
            raise UserError(f"--task {task!r}: the cage's tasks are {', '.join(sorted(TASKS))} (another env: --env)")
        return task
    task = args.task or re.sub(r"[^A-Za-z0-9_.-]", "_", args.env.rpartition(":")[2])[:64]
    if not IDENTIFIER_RE.match(task):
        raise UserError(f"--task {task!r}: 1-64 characters of [A-Za-z0-9_.-]")
    return task


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("actor", help="run an actor process that streams every episode to storage")
    p.add_argument("--actor-id", default="actor-0")
    p.add_argument("--task", default=None, help=f"the cage's task ({', '.join(sorted(TASKS))}; default lift_green), "
                                                 "or with --env the name its episodes are stored under")
    add_plugin_arguments(p)
    p.add_argument("--episode-type", choices=[t.value for t in EpisodeType], default=None,
                   help="record the episodes as this type (default: what the policy implies: scripted for "
                        "expert, random_watcher for random_watcher, agent otherwise)")
    p.add_argument("--policy", type=policy_name, default="random_watcher",
                   help=f"{' | '.join(POLICY_NAMES)} | agent:<name> (the learner's policy <name>) | online:<name> "
                        "(the online learner's SAC/DDPG actor <name>, exploring) | intervene:<name> (agent:<name> "
                        "drives, the task's scripted expert takes over when it stalls or loses progress, and at "
                        "random moments, then hands back: the simulated intervener)")
    p.add_argument("--exploration-noise", type=float, default=0.0, metavar="SIGMA",
                   help="agent:<name> and intervene:<name>: add N(0, SIGMA^2) to the agent's actions, clipped "
                        "(D4PG's exploration; default 0)")
    add_mistakes_argument(p)
    p.add_argument("--intervention-rules", type=intervention_rules, default=None, metavar="JSON",
                   help="intervene:<name>: when the simulated intervener takes over and for how long, a JSON object "
                        "of its rules (the rest as defaults), e.g. '{\"hold_steps\": [20, 60]}' for longer takeovers; "
                        f"rules: {', '.join(f.name for f in dataclasses.fields(InterventionRules))}")
    p.add_argument("--episodes", type=count_or_forever, default=None, metavar="N|forever",
                   help="number of episodes, or 'forever' (default)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--condition", choices=CONDITIONS, default="train",
                   help="initial conditions: the training distribution, or an evaluation set (default train)")
    add_deprecated_spelling(p, "--set", "--condition", dest="condition", choices=CONDITIONS)
    p.add_argument("--cameras", type=parse_cameras, default=parse_cameras("all"))
    add_labels_argument(p)
    p.add_argument("--spool-dir", default="data/spool", help="unacknowledged episodes are kept here")
    p.add_argument("--record", metavar="DIR", help="also keep a local MCAP copy of each episode in DIR")
    p.add_argument("--resend-after-s", type=float, default=30.0)
    p.add_argument("--drain-timeout-s", type=float, default=60.0)
    add_bus_arguments(p, listen_by_default=False)
    p.set_defaults(func=main)


def check_plugins(config: ActorConfig) -> None:
    """A Gymnasium env and a plugin policy are built once before the bus is opened, so that one that cannot
    be loaded, or does not fit, is refused in one line (PluginError) before anything is sent."""
    if config.env is None and not plugins.is_plugin_policy(config.policy):
        return
    env = plugins.make_env(config.env, config.env_kwargs) if config.env is not None else \
        CageEnv(task=config.task, cameras=())
    try:
        if config.control_period_s is None:
            try:
                control_period_of(env)
            except ValueError as e:
                raise UserError(f"env {config.env!r}: {e}") from None
        if plugins.is_plugin_policy(config.policy):
            policy = plugins.plugin_policy(config.policy, env)
            if hasattr(policy, "close"):
                policy.close()
    finally:
        env.close()


def file_policy_problem(config: ActorConfig) -> str | None:
    """Why a `file:<path>` policy cannot run in the env `config` names (the cage's task, or --env): not a
    policy file, or one whose streams, widths or actions are not the env's; None if it can. Checked before
    the bus is opened."""
    env = plugins.make_env(config.env, config.env_kwargs) if config.env is not None else \
        CageEnv(task=config.task, cameras=config.cameras)
    try:
        make_policy(config.policy, config.task, env=env)
    except (WeightsError, OSError, ValueError) as e:
        return str(e)
    finally:
        env.close()
    return None


def progress_line(service: ActorService, end: EpisodeEnd, label: str | None = None) -> str:
    """One finished episode, as `flywheel actor` and `flywheel eval` print it."""
    total = service.config.episodes
    of = f"/{total}" if total is not None else ""
    return (f"{label or 'actor ' + service.config.actor_id}: episode {service.episodes_done}{of} {end.episode_id[:8]} "
            f"steps={end.num_steps} success={int(end.env_success)} successes={sum(service.successes)}/"
            f"{len(service.successes)} acknowledged={service.acked} in_spool={len(service.spool)}")


def main(args: argparse.Namespace) -> int:
    episodes = args.episodes
    try:
        config = ActorConfig(
            bus=bus_config(args), actor_id=args.actor_id, task=task_of(args), policy=args.policy, episodes=episodes,
            exploration_noise=args.exploration_noise, mistakes=args.mistakes, intervention_rules=args.intervention_rules,
            seed=args.seed, cameras=args.cameras, labels=args.labels, condition=args.condition, spool_dir=args.spool_dir,
            record_dir=args.record, resend_after_s=args.resend_after_s, drain_timeout_s=args.drain_timeout_s,
            env=args.env, env_kwargs=args.env_kwargs, control_period_s=args.control_period_s,
            episode_type=args.episode_type,
        )
    except ValueError as e:
        print(f"flywheel actor: bad settings: {e}", file=sys.stderr)
        return 2
    check_plugins(config)
    if config.policy.startswith(FILE_PREFIX):  # refused before the bus is opened if it is not a policy for this env
        problem = file_policy_problem(config)
        if problem:
            print(f"flywheel actor: {config.policy}: {problem}", file=sys.stderr)
            return 2
    stop = stop_event_on_signals()
    with open_session(config.bus, stop=stop) as session:
        service = ActorService(config, session)
        bar = progress_bar(config.episodes, f"actor {config.actor_id}", "episode")

        def on_episode(service: ActorService, end: EpisodeEnd) -> None:
            bar.update(1)
            bar.set_postfix(successes=sum(service.successes), acknowledged=service.acked, refresh=False)
            say(progress_line(service, end))

        service.on_episode = on_episode
        try:
            left = service.run(stop)
        finally:
            bar.close()
            service.close()
    print(f"actor {config.actor_id}: {service.episodes_done} episodes produced, {service.acked} acknowledged, "
          f"{left} left in spool")
    return 0 if left == 0 or stop.is_set() else 3
