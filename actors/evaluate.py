"""`flywheel eval`: a policy on the evaluation sets, a success table like Table II, episodes stored in NES.

Each set's 10 fixed initial conditions run once (or `--repeats` times with other seeds) through the
actor process's own path, so every evaluation episode is streamed into NES with episode type
`evaluation` and its condition (normal / hard / unseen), and only counted once storage acknowledged it.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys

from actors.cage import TASKS
from actors.config import ActorConfig
from actors.main import add_plugin_arguments, check_plugins, file_policy_problem, policy_name, progress_line, task_of
from actors.policies import FILE_PREFIX
from actors.service import ActorService
from wire.cli import UserError, add_bus_arguments, add_deprecated_spelling, bus_config, positive_int, stop_event_on_signals
from wire.bus import open_session
from wire.progress import progress_bar, say
from wire.telemetry import Telemetry

log = logging.getLogger(__name__)

SETS = ("normal", "hard", "unseen")
PLUGIN_SET = "default"
"""The condition a Gymnasium env's evaluation episodes record: its own initial-state distribution."""


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("eval", help="run a policy on the normal / hard / unseen sets; print the success table")
    p.add_argument("--policy", type=policy_name, required=True,
                   help="expert | random_watcher | agent:<name> | online:<name> (its mean action) | file:<path> "
                        "(a D4PG policy file) | module:callable or an installed policy (docs/PLUGINS.md)")
    p.add_argument("--task", default=None, help=f"the cage's task ({', '.join(sorted(TASKS))}; default lift_green), "
                                                 "or with --env the name its episodes are stored under")
    add_plugin_arguments(p)
    p.add_argument("--conditions", default=",".join(SETS), metavar="LIST",
                   help=f"comma-separated evaluation sets, of {', '.join(SETS)} (default all three; the cage's)")
    add_deprecated_spelling(p, "--sets", "--conditions", dest="conditions")
    p.add_argument("--repeats", type=positive_int, default=1,
                   help="runs of each of a set's 10 conditions (default 1); with --env, runs of 10 episodes")
    p.add_argument("--actor-id", default="eval-0")
    p.add_argument("--spool-dir", default="data/spool")
    p.add_argument("--json", action="store_true")
    add_bus_arguments(p, listen_by_default=False)
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    task = task_of(args)
    sets = [s for s in args.conditions.split(",") if s]
    unknown = set(sets) - set(SETS)
    if unknown or not sets:
        raise UserError(f"--conditions {args.conditions!r}: choose a comma-separated list of {', '.join(SETS)}")
    if args.env is not None:  # another env has no evaluation sets: its own initial states, recorded as "default"
        sets = [PLUGIN_SET]
    bus = bus_config(args)

    def config_for(condition: str) -> ActorConfig:
        return ActorConfig(bus=bus, actor_id=args.actor_id, task=task, policy=args.policy,
                           episodes=10 * args.repeats, cameras=(), condition=condition,
                           episode_type="evaluation", spool_dir=args.spool_dir, env=args.env,
                           env_kwargs=args.env_kwargs, control_period_s=args.control_period_s)

    try:
        config = config_for(sets[0])  # a bad value is refused before the bus is opened
    except ValueError as e:
        raise UserError(f"bad settings: {e}") from None
    check_plugins(config)
    if config.policy.startswith(FILE_PREFIX):  # refused here, before any bus or episode, if it is not a policy for the env
        problem = file_policy_problem(config)
        if problem:
            print(f"flywheel eval: {args.policy}: {problem}", file=sys.stderr)
            return 2
    stop = stop_event_on_signals()
    rates, returns, versions, left = {}, {}, set(), 0
    telemetry = Telemetry.from_env(args.actor_id)
    bar = None  # drawn once storage has answered

    def on_episode(service: ActorService, end, label: str) -> None:
        bar.update(1)
        say(progress_line(service, end, label))

    try:
        with open_session(bus, stop=stop) as session:
            bar = progress_bar(10 * args.repeats * len(sets), "eval", "episode")
            for condition in sets:
                service = ActorService(config_for(condition), session, telemetry)
                service.on_episode = lambda service, end, label=f"eval {condition}": on_episode(service, end, label)
                bar.set_postfix_str(condition)
                try:
                    left += service.run(stop)
                    rates[condition] = sum(service.successes) / max(1, len(service.successes))
                    returns[condition] = sum(service.returns) / max(1, len(service.returns))
                    versions.add(service.policy_version)
                    telemetry.evaluation(condition, service.policy_version, rates[condition])
                finally:
                    service.close()
                if stop.is_set():
                    break
    finally:
        if bar is not None:
            bar.close()
    if args.env is None:
        print(f"{'policy':<24}" + "".join(f"{s:>10}" for s in rates))
        print(f"{args.policy:<24}" + "".join(f"{rates[s]:>10.0%}" for s in rates))
    else:  # another env: its return (it may state no success)
        print(f"{'policy':<24}{'success':>10}{'return':>12}")
        for s in rates:
            print(f"{args.policy:<24}{rates[s]:>10.0%}{returns[s]:>12.2f}")
    learned = args.policy.startswith(("agent:", "online:", FILE_PREFIX))
    print(f"task {task}; {10 * args.repeats} episodes per set, stored in NES as 'evaluation' episodes"
          + (f"; policy versions {sorted(versions)}" if learned else "")
          + (f"; {left} not yet acknowledged (kept in the spool)" if left else ""))
    if args.json:
        print(json.dumps({"policy": args.policy, "task": task, "success": rates, "mean_return": returns,
                          "versions": sorted(versions)}))
    return 0 if not left else 3
