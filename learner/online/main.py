"""`flywheel online`: `serve` runs the distributed online learner (`learner.online.service`) on the bus;
`run` and `report` are the in-process experiment (`learner.experiments.online`), imported only when
one of them runs, so neither importing the online learner nor building the `flywheel` command line
imports it.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from learner.online.config import METHODS, PIXEL_REPLAY_CAPACITY, TASKS, config_override, method_config
from wire.cli import UserError, add_bus_arguments, bus_config, count_or_forever, positive_int, stop_event_on_signals

SERVE_TASKS = ("reach", "push_button", "slide")
"""Tasks of the distributed learner: their stored env rewards are already sparse (lift_green's are dense)."""


def _camera_list(text: str) -> tuple[str, ...]:
    return tuple(c.strip() for c in text.split(",") if c.strip())


def method_config_from_args(args: argparse.Namespace, **extra):
    """The `OnlineConfig` of `--method`, with `--seed`, `--hidden`, `--pretrain-updates`, `--encoder`,
    `--encoder-cameras`, `--pixels`, `--pixel-cameras` and `--set` applied. `--pixels` makes the replay
    `PIXEL_REPLAY_CAPACITY` transitions unless `--set replay_capacity=N` says otherwise."""
    overrides = {"seed": args.seed, **extra}
    if getattr(args, "encoder", None) is not None:
        overrides["encoder"] = str(args.encoder)
    if getattr(args, "encoder_cameras", None):
        overrides["encoder_cameras"] = _camera_list(args.encoder_cameras)
    if getattr(args, "pixels", False):
        overrides.update(pixels=True, replay_capacity=PIXEL_REPLAY_CAPACITY)
    if getattr(args, "pixel_cameras", None):
        overrides["pixel_cameras"] = _camera_list(args.pixel_cameras)
    overrides.update(dict(args.set or ()))
    if args.hidden:
        overrides["hidden_dims"] = tuple(int(h) for h in args.hidden.split(","))
    if args.pretrain_updates is not None:
        overrides["pretrain_updates"] = args.pretrain_updates
    return method_config(args.method, **overrides)


def _add_serve_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--policy-name", default="reach", help="actors run it as --policy online:<name>")
    p.add_argument("--task", default="reach",
                   help=f"{' | '.join(SERVE_TASKS)} (the cage's state features), or the task of any other env's "
                        "episodes in NES (`flywheel actor --env`): the inputs are then every value of its 1-D "
                        "streams, the actions its recorded bounds, read from its first stored episode")
    p.add_argument("--method", choices=METHODS, default="sac-stir2")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--hidden", default="", help="hidden widths, e.g. 128,128 (default: the config's)")
    p.add_argument("--demos", type=int, default=None,
                   help="demonstrations before training (default: the config's 200 for the cage's tasks, 0 for others)")
    p.add_argument("--random-steps", type=int, default=None,
                   help="agent steps of version 0 (random actions) before training (default: the config's 1000)")
    p.add_argument("--pretrain-updates", type=int, default=None)
    p.add_argument("--replay-ratio", type=float, default=None, help="sampled per ingested agent transition (default 32)")
    p.add_argument("--demo-buffer", choices=("shared", "separate"), default=None,
                   help="separate: a fixed demo share of every batch (default: the method's)")
    p.add_argument("--set", type=config_override, action="append", metavar="FIELD=VALUE",
                   help="override an OnlineConfig field, e.g. --set bc_q_filter=false (repeatable)")
    p.add_argument("--publish-every", type=int, default=100, help="updates between broadcasts")
    p.add_argument("--updates", type=count_or_forever, default=None, metavar="N|forever",
                   help="total updates, or 'forever' (default)")
    p.add_argument("--log-every", type=positive_int, default=100, metavar="N",
                   help="print the losses and success rate every N updates (default 100)")
    p.add_argument("--learner-id", default="online-0")
    p.add_argument("--checkpoint-dir", type=Path, default=None,
                   help="save a checkpoint before every broadcast and resume from the newest at start "
                        "(default: none, a restart trains from scratch)")
    _add_encoder_arguments(p)
    add_bus_arguments(p, listen_by_default=False)


def serve_main(args: argparse.Namespace) -> int:
    """`flywheel online serve`: the service on the cage's state features, or with `--encoder` on a frozen
    encoder's features of the cameras and the robot's proprio (`learner.online.cage`)."""
    from actors.cage import TASKS as CAGE_TASKS
    from learner.online.cage import cage_encoder, task_state_features
    from learner.online.vision import EncoderRefused
    from learner.online.checkpoint import CheckpointMismatch
    from learner.online.service import OnlineLearnerService, OnlineServiceConfig
    from wire.bus import open_session

    cage = args.task in SERVE_TASKS
    if not cage and args.task in CAGE_TASKS:
        raise UserError(f"--task {args.task}: the distributed online learner runs the cage's {', '.join(SERVE_TASKS)} "
                        "(their stored rewards are sparse), or any other env's task")
    demos = args.demos if args.demos is not None or cage else 0  # another env's store has no scripted experts
    extra = {k: v for k, v in (("num_initial_demos", demos), ("random_interactions", args.random_steps),
                                ("replay_ratio", args.replay_ratio), ("demo_buffer", args.demo_buffer)) if v is not None}

    def config_for(features, action_dim: int) -> OnlineServiceConfig:
        try:
            return OnlineServiceConfig(
                bus=bus_config(args), online=method_config_from_args(args, **extra), features=features,
                policy_name=args.policy_name, task=args.task, action_dim=action_dim, publish_every=args.publish_every,
                max_updates=args.updates, learner_id=args.learner_id, checkpoint_dir=args.checkpoint_dir)
        except (ValueError, TypeError) as e:
            raise UserError(f"bad settings: {e}") from None

    if dict(args.set or ()).get("pixels"):
        raise UserError("pixels: the end-to-end pixel agent runs in one process only (`flywheel online run --pixels`); "
                        "the distributed learner reads state or a frozen --encoder")
    config = config_for(task_state_features(args.task), 7)  # every setting refused here, before the bus is opened
    if config.online.encoder is not None:
        if not cage:
            raise UserError(f"--encoder: the distributed learner reads an encoder's features on the cage's "
                            f"{', '.join(SERVE_TASKS)}, not on task {args.task}")
        try:
            config = config_for(cage_encoder(config.online), 7)
        except EncoderRefused as e:
            raise UserError(str(e)) from None
    stop = stop_event_on_signals()
    with open_session(config.bus, stop=stop) as session:
        if not cage:
            config = _config_from_nes(session, config, stop, config_for)
            if config is None:
                return 0
        try:
            service = OnlineLearnerService(config, session)
        except CheckpointMismatch as e:
            print(f"online learner: {e}", file=sys.stderr, flush=True)
            return 2
        resumed = f", resumed at update {service.resumed_from.updates}" if service.resumed_from is not None else ""
        pixels = config.features.spec if config.online.encoder is not None else None
        reads = "" if pixels is None else (f", reading encoder {config.online.encoder} (sha256 {pixels.encoder_sha256[:12]}) "
                                           f"on {', '.join(pixels.cameras)} + proprio[{pixels.proprio.dim}]")
        print(f"online learner: {args.method} for {args.task}, policy {args.policy_name} from v{service.base_version}"
              f"{resumed}{reads}", flush=True)
        try:
            run_with_progress(service, stop, args.log_every)
        finally:
            service.close()
    print(f"online learner: stopped at {service.trainer.summary.updates} updates, {service.published} versions "
          f"published, the newest v{service.version}", flush=True)
    return 0


def _config_from_nes(session, config, stop, config_for):
    """The service config of another env's task, its inputs from the specs NES holds: every value of the 1-D
    streams and the action width of the task's first stored episode (learner.online.service.task_spec).
    None if stopped before one was stored."""
    from learner.online.networks import features_of_streams
    from learner.online.service import task_spec
    from wire.keys import Keys
    from wire.nes import NesClient

    print(f"online learner: waiting for the first stored episode of {config.task} (its recorded streams and "
          "actions set the networks' inputs)", flush=True)
    start = task_spec(NesClient(session, Keys(config.bus.namespace), timeout_s=5.0), config.task, stop)
    if start is None:
        return None
    try:
        features = features_of_streams(start.streams)
    except ValueError as e:
        raise UserError(f"task {config.task}: {e}") from None
    if start.action_dim > 64:
        raise UserError(f"task {config.task}: {start.action_dim} action dimensions; the online actor has at most 64")
    print(f"online learner: {config.task} from episode {start.episode_id}: inputs "
          f"{', '.join(f'{name}[{len(i)}]' for name, i in features.parts)}, {start.action_dim} actions in "
          f"[{', '.join(f'{v:g}' for v in start.action_bounds()[0])}] .. "
          f"[{', '.join(f'{v:g}' for v in start.action_bounds()[1])}], every {start.control_period_s:g} s", flush=True)
    return config_for(features, start.action_dim)


def update_line(status: dict, last_losses: tuple[float, float] | None) -> str:
    """The online learner's periodic progress line: its updates, last losses and success rate."""
    losses = "" if last_losses is None else f" critic_loss={float(last_losses[0]):.4g} actor_loss={float(last_losses[1]):.4g}"
    return (f"online learner: update {status['updates']}{losses} success_rate={status['success_rate']:.2f} "
            f"agent_steps={status['agent_steps']} v{status['version']}")


def run_with_progress(service, stop, log_every: int) -> None:
    """`service.run`'s loop with a progress bar and a line every `log_every` updates, then its last publish."""
    from wire.progress import progress_bar, say

    summary = service.trainer.summary
    bar = progress_bar(service.config.max_updates, "online learner", "update", initial=summary.updates)
    logged = summary.updates // log_every
    try:
        while not stop.is_set() and not service.done():
            if not service.step():
                stop.wait(min(0.2, service.config.poll_interval_s))
                continue
            bar.update(summary.updates - bar.n)
            if summary.updates // log_every > logged:
                logged = summary.updates // log_every
                say(update_line(service.status(), service.trainer.last_losses))
    finally:
        bar.close()
    service.run(stop)  # nothing left to train: the last publish


def _add_encoder_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--encoder", default=None, metavar="DIR_OR_FILE",
                   help="SAC-PVE: a pre-trained vision encoder (`flywheel encoder train`'s v<n>/ or its "
                        "encoder.safetensors); the agent reads its frozen features of the cameras and the robot's "
                        "proprio instead of privileged state")
    p.add_argument("--encoder-cameras", default="", metavar="CAMS",
                   help="with --encoder: which of its cameras the agent reads, e.g. front_left,wrist (default: all of the "
                        "encoder's)")


def add_run_parsers(sub) -> None:
    """`run` and `report`, under `flywheel online` and the experiment's own command line. The experiment
    (`learner.experiments.online`: the cage, plots) is imported only when one of them runs."""
    run = sub.add_parser("run", help="one online run in one process")
    run.add_argument("--task", choices=TASKS, default="reach")
    run.add_argument("--method", choices=METHODS, default="sac-stir2")
    run.add_argument("--seed", type=int, default=0)
    run.add_argument("--updates", type=int, default=20_000, help="total updates, pre-training included")
    run.add_argument("--hidden", default="", help="hidden widths, e.g. 256,256 (default: the config's)")
    run.add_argument("--pretrain-updates", type=int, default=None)
    run.add_argument("--no-demos", action="store_true", help="no demonstrations (R2 relabels successes only)")
    _add_encoder_arguments(run)
    run.add_argument("--pixels", action="store_true",
                     help="the end-to-end pixel baseline (Table 6.1's SAC-Demo end to end): the agent trains its own "
                          "conv encoder of the cameras from the critic's loss, the replay holding their uint8 frames "
                          f"(replay_capacity {PIXEL_REPLAY_CAPACITY} unless --set); SAC without SAIL")
    run.add_argument("--pixel-cameras", default="", metavar="CAMS",
                     help="with --pixels: the cameras it sees, e.g. wrist (default: front_left,wrist, the vision "
                          "encoder's)")
    run.add_argument("--log-every", type=positive_int, default=20, help="print a line every N episodes (default 20)")
    run.add_argument("--set", type=config_override, action="append", metavar="FIELD=VALUE",
                     help="override an OnlineConfig field, e.g. --set bc_weight=10 (repeatable)")
    run.add_argument("--out", default="runs/online")
    run.add_argument("--audit-episodes", type=int, default=0, metavar="N",
                     help="after training, roll the policy out N times with the time limit raised and compare the "
                          "critic's Q with the returns (learner.online.audit; default 0: none)")
    run.add_argument("--audit-horizon", type=positive_int, default=1000, help="the audit's time limit (default 1000)")
    run.set_defaults(func=run_main)
    rep = sub.add_parser("report", help="table, results.json and learning curves from the runs in --out")
    rep.add_argument("--out", default="runs/online")
    rep.add_argument("--min-episodes", type=int, default=100, help="episodes before 90%% may count (default 100)")
    rep.add_argument("--include", action="append", metavar="RESULTS_JSON",
                     help="also take the seeds of an earlier report's results.json (repeatable; a task, method "
                          "and seed run in --out wins; seeds without a stored curve are left out of the PNGs)")
    rep.add_argument("--from", dest="runs_from", action="append", metavar="DIR",
                     help="also read the runs in DIR (repeatable; results.json and the PNGs still go to --out)")
    rep.add_argument("--records", metavar="JSON",
                     help="also write every run as one record {task, method, seed, updates, env_steps, final, best, "
                          "updates_to_90, ...} to this file (docs/results/table_5_1.json), which `table` reads")
    rep.set_defaults(func=report_main)
    tab = sub.add_parser("table", help="Table 5.1's layout and the per-run table from a records file "
                                       "(`report --records`), as docs/ONLINE.md embeds them")
    tab.add_argument("records", help="the records, e.g. docs/results/table_5_1.json")
    tab.set_defaults(func=table_main)


RUN_FILES = "*__*__s*.json"
"""The per-run result files `online run` writes into --out (task__method__s<seed>.json), which `report` reads."""


def _check_method_args(args: argparse.Namespace) -> None:
    """`--hidden`, `--set` and the rest of the method's overrides, refused in one line before anything runs."""
    try:
        method_config_from_args(args)
    except (ValueError, TypeError) as e:  # TypeError: a --set value of the wrong kind
        raise UserError(f"bad settings: {e}") from None


def run_main(args: argparse.Namespace) -> int:
    _check_method_args(args)
    from learner.online.vision import EncoderRefused

    try:
        return _experiment().run_one(args) and 0
    except EncoderRefused as e:  # raised while loading, before anything runs
        raise UserError(str(e)) from None


def report_main(args: argparse.Namespace) -> int:
    out = Path(args.out)
    for earlier in args.include or ():
        if not Path(earlier).is_file():
            raise UserError(f"--include {earlier}: no such results.json")
    if not out.is_dir():
        raise UserError(f"--out {out}: no such directory (`flywheel online run --out {out}` writes runs there)")
    for extra in args.runs_from or ():
        if not Path(extra).is_dir():
            raise UserError(f"--from {extra}: no such directory")
    if not any(any(d.glob(RUN_FILES)) for d in (out, *map(Path, args.runs_from or ()))) and not args.include:
        raise UserError(f"--out {out}: no online runs in it (`flywheel online run --out {out}` writes them)")
    return _experiment().report(args) and 0


def table_main(args: argparse.Namespace) -> int:
    path = Path(args.records)
    try:
        records = json.loads(path.read_text())
    except OSError as e:
        raise UserError(f"{path}: cannot read it ({e.strerror})") from None
    except ValueError as e:
        raise UserError(f"{path}: not JSON ({e})") from None
    if not isinstance(records, list) or not all(isinstance(r, dict) and {"task", "method", "seed"} <= set(r) for r in records):
        raise UserError(f"{path}: expected a list of run records with task, method and seed (`online report --records`)")
    return _experiment().table(args)


def _experiment():
    from learner.experiments import online

    return online


def add_parser(subparsers) -> None:
    """`flywheel online run|serve|report`."""
    p = subparsers.add_parser("online", help="online SAC/DDPG from demonstrations (R2, STIR2): in one process "
                                             "(run, report) or as the cluster's learner (serve)")
    sub = p.add_subparsers(dest="online_command", required=True)
    add_run_parsers(sub)
    serve = sub.add_parser("serve", help="the distributed online learner: episodes from NES, weights to "
                                          "`flywheel actor --policy online:<name>` actors")
    _add_serve_arguments(serve)
    serve.set_defaults(func=serve_main)
