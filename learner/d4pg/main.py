"""`flywheel learner`: train from NES and broadcast the policy to actors."""

from __future__ import annotations

import argparse
import sys

from wire.cli import (UserError, add_bus_arguments, add_deprecated_spelling, bus_config, count_or_forever, positive_int,
                      stop_event_on_signals)
from wire.bus import open_session
from wire.progress import progress_bar, say


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("learner", help="run the learner: fixed-ratio batches from NES, D4PG updates, "
                                              "weights broadcast to actors")
    p.add_argument("--policy-name", default="lift_green", help="actors run it as --policy agent:<name>")
    p.add_argument("--task", default="lift_green",
                   help="target task (its share of every batch): the cage's, or the task of any other env's episodes "
                        "in NES (`flywheel actor --env`): the inputs are then every value of its 1-D streams, the "
                        "actions its recorded width and bounds, read from its first stored episode")
    p.add_argument("--reward-source", default="env", help="env | sketch:<annotator|any> | annotation:<task>:<version|latest>")
    p.add_argument("--task-share", type=float, default=0.25)
    p.add_argument("--safety-terminal", action="store_true",
                   help="treat an episode the env's safety check cut as a failure (no value bootstrapped past it); "
                        "default: as recorded, a truncation like a time limit")
    p.add_argument("--checkpoint-dir", default="data/learner")
    p.add_argument("--publish-every", type=int, default=50, help="updates between checkpoint + broadcast")
    p.add_argument("--updates", type=count_or_forever, default=None, metavar="N|forever",
                   help="total learner updates, or 'forever' (default)")
    add_deprecated_spelling(p, "--steps", "--updates", dest="updates", type=count_or_forever)
    p.add_argument("--log-every", type=positive_int, default=100, metavar="N",
                   help="print the losses every N updates (default 100)")
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--sequence-length", type=int, default=20)
    p.add_argument("--recurrent", action="store_true", help="the LSTM agent (default feed-forward)")
    p.add_argument("--no-distributional", action="store_true", help="scalar critic (the Table II ablation)")
    p.add_argument("--state-inputs", choices=("raw", "relative"), default="raw",
                   help="relative: object positions minus the pinch point's, no wrist force/torque")
    p.add_argument("--bc-alpha", type=float, default=0.0, help="> 0: TD3+BC's actor regulariser (not the paper's)")
    p.add_argument("--bc-q-filter", action="store_true", help="with --bc-alpha: clone only actions the critic rates higher")
    p.add_argument("--bc-return-filter", action="store_true",
                   help="with --bc-alpha: clone only actions whose observed n-step return beats the state's value")
    p.add_argument("--bc-task-rows", action="store_true",
                   help="with --bc-alpha: clone only the batch's task-subset rows (the critic still sees all)")
    p.add_argument("--cql-alpha", type=float, default=0.0, help="> 0: CQL(H)'s conservative critic penalty (not the paper's)")
    p.add_argument("--dqda-clip", type=float, default=0.0, metavar="C",
                   help="> 0: clip dQ/da elementwise to [-C, C] before it reaches the policy (Acme's D4PG; default off)")
    p.add_argument("--layer-norm-torso", action="store_true",
                   help="torsos linear -> layer norm -> tanh instead of linear -> ReLU (Acme's D4PG)")
    p.add_argument("--policy-head-init-scale", type=float, default=0.0, metavar="S",
                   help="> 0: the policy's last layer starts at U(-S, S) weights, zero bias: near-zero first "
                        "actions (Acme's D4PG; default PyTorch's initialisation)")
    p.add_argument("--encoder", default=None, metavar="DIR_OR_FILE",
                   help="the pixel agent on a pre-trained vision encoder (`flywheel encoder train`'s v<n>/ or its "
                        "encoder.safetensors): the networks read its frozen features of the stored camera frames and "
                        "the proprio, and the weights broadcast to agent: actors carry it")
    p.add_argument("--encoder-cameras", default="", metavar="CAMS",
                   help="with --encoder: which of its cameras the agent reads, e.g. front_left,wrist (default: all of "
                        "the encoder's)")
    p.add_argument("--linger", action="store_true",
                   help="after --updates, keep serving the last weights to actors until stopped (collecting agent data)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--samples-per-insert", type=float, default=None, metavar="R",
                   help="online runs: at most R trained sequences per time step stored in NES (default: no limit)")
    p.add_argument("--min-steps-to-sample", type=int, default=1, help="stored steps before the first update (with R)")
    p.add_argument("--rate-tolerance", type=float, default=None,
                   help="sequences the learner may run ahead of the ratio (default: 2 batches)")
    add_bus_arguments(p, listen_by_default=False)
    p.set_defaults(func=main)


def agent_config(args: argparse.Namespace):
    """The learner's AgentConfig from its flags (ValueError on a bad value)."""
    from learner.d4pg.config import AgentConfig

    return AgentConfig(recurrent=args.recurrent, distributional=not args.no_distributional,
                       batch_size=args.batch_size, sequence_length=args.sequence_length,
                       state_inputs=args.state_inputs, bc_alpha=args.bc_alpha, bc_q_filter=args.bc_q_filter,
                       bc_return_filter=args.bc_return_filter, bc_task_rows=args.bc_task_rows,
                       cql_alpha=args.cql_alpha, dqda_clip=args.dqda_clip, layer_norm_torso=args.layer_norm_torso,
                       policy_head_init_scale=args.policy_head_init_scale)


def encoder_agent_from_args(args: argparse.Namespace, agent):
    """(agent, None) without `--encoder`; with it, the pixel variant of `agent`'s settings reading
    `--encoder-cameras` (default all of the encoder's) through the encoder, and its weights. UserError, one line:
    an encoder that does not load (`learner.d4pg.vision.encoder_agent`), a camera it was not trained on,
    `--encoder-cameras` without `--encoder`, `--state-inputs relative` (privileged state) with it."""
    cameras = tuple(c.strip() for c in args.encoder_cameras.split(",") if c.strip())
    if args.encoder is None:
        if cameras:
            raise UserError("--encoder-cameras: give --encoder too (the cameras are the pre-trained encoder's)")
        return agent, None
    if agent.state_inputs != "raw":
        raise UserError("--state-inputs relative reads the objects' privileged state; the agent on --encoder reads "
                        "the cameras and proprio")
    from learner.d4pg.vision import EncoderRefused, encoder_agent

    try:
        return encoder_agent(agent, args.encoder, cameras)
    except EncoderRefused as e:
        raise UserError(str(e)) from None


def loss_line(step: int, metrics: dict[str, float]) -> str:
    """The learner's periodic progress line: its step and the last update's losses and statistics."""
    return f"learner: step {step} " + " ".join(f"{k}={float(v):.4g}" for k, v in sorted(metrics.items()))


def agent_for_spec(agent, start):
    """The `AgentConfig` whose networks fit a task's recorded spec (the `EpisodeStart` of its first stored
    episode), and the "all of NES" filter its batches draw the rest from.

    The cage's layout (proprio[proprio_dim] and privileged[privileged_dim], 7 actions in [-1, 1]): `agent`
    itself and every episode. Another env's (`flywheel actor --env`): the state variant on every value of its
    1-D non-image streams in the order recorded, its action width, and its bounds when they are not [-1, 1];
    only that env's episodes. UserError, in one line, for what reads the cage's layouts alone: the pixel
    variant and relative state inputs; and for the pixel variant, a camera it reads that the episode lacks."""
    from dataclasses import replace

    from learner.d4pg.config import is_cage_layout, vector_streams_of
    from wire.specs import describe

    vectors = vector_streams_of(start.streams)
    low, high = (tuple(float(v) for v in b) for b in start.action_bounds())
    unit = all(v == -1 for v in low) and all(v == 1 for v in high)
    if is_cage_layout(vectors, agent.proprio_dim, agent.privileged_dim) and start.action_dim == agent.action_dim \
            and unit:
        recorded = [s.name for s in start.streams if s.kind == "camera"]
        missing = [c for c in agent.cameras if c not in recorded] if agent.variant == "pixel" else []
        if missing:
            raise UserError(f"task {start.task}: its episodes record {', '.join(recorded) or 'no camera'} (episode "
                            f"{start.episode_id}), not {', '.join(missing)}, which the agent reads; record them "
                            "(`flywheel actor --cameras`) or choose --encoder-cameras")
        return agent, "complete"
    theirs = f"task {start.task}: its episodes record {describe(start)}, not the cage's proprio[24], privileged[60] and 7 actions"
    if agent.variant != "state":
        raise UserError(f"{theirs}; the pixel variant reads the cage's cameras and proprio only (another env's task "
                        "trains the state variant on its recorded streams)")
    if agent.state_inputs != "raw":
        raise UserError(f"{theirs}; --state-inputs relative reads the cage's proprio and privileged layouts only "
                        "(leave it out: another env's streams are read raw)")
    if not vectors:
        raise UserError(f"{theirs}; the D4PG state variant needs at least one 1-D stream that is not an image")
    try:
        fitted = replace(agent, streams=vectors, action_dim=start.action_dim, action_low=() if unit else low,
                         action_high=() if unit else high)
    except ValueError as e:
        raise UserError(f"{theirs}; {e}") from None
    return fitted, f"env_name = '{start.env_name}' AND complete"


def config_for_task(session, config, stop):
    """`config` with the networks the task's recorded spec asks for (`agent_for_spec`), read from the task's
    first stored episode. A cage task with no stored episode yet (or storage not answering) keeps the cage's
    networks and waits for batches as ever; another env's task waits for its first episode (None if stopped
    first)."""
    from dataclasses import replace

    from actors.cage import TASKS as CAGE_TASKS  # the cage's task names (a task of its own needs no stored spec)
    from wire.keys import Keys
    from wire.nes import NesClient, NesError
    from wire.specs import first_episode_start, wait_for_first_episode_start

    nes = NesClient(session, Keys(config.bus.namespace), timeout_s=5.0)
    try:
        start = first_episode_start(nes, config.task)
    except NesError:
        start = None
    if start is None:
        if config.task in CAGE_TASKS:
            return config
        print(f"learner: waiting for the first stored episode of {config.task} (its recorded streams and actions "
              "set the networks' inputs)", flush=True)
        start = wait_for_first_episode_start(nes, config.task, stop)
        if start is None:
            return None
    agent, all_filter = agent_for_spec(config.agent, start)
    if agent is config.agent:
        return config
    low, high = agent.action_bounds()
    print(f"learner: {config.task} from episode {start.episode_id}: inputs "
          f"{', '.join(f'{n}[{w}]' for n, w in agent.streams)}, {agent.action_dim} actions in "
          f"[{', '.join(f'{v:g}' for v in low)}] .. [{', '.join(f'{v:g}' for v in high)}] (the policy's tanh output "
          f"scaled to them), batches from env {start.env_name}", flush=True)
    return replace(config, agent=agent, all_filter=all_filter)


def main(args: argparse.Namespace) -> int:
    from learner.rate_limiter import RateLimit
    from learner.d4pg.service import CheckpointMismatch, LearnerConfig, LearnerService  # torch: only when it runs

    from storage_service.sampler import REWARD_SOURCE_RE  # what storage will accept, checked before the bus opens

    if not REWARD_SOURCE_RE.match(args.reward_source):
        raise UserError(f"bad settings: --reward-source {args.reward_source!r}: give env, sketch:<annotator|any> "
                        "or annotation:<task>:<version|latest>")
    try:
        agent = agent_config(args)
    except ValueError as e:
        print(f"flywheel learner: bad settings: {e}", file=sys.stderr)
        return 2
    agent, image_encoder = encoder_agent_from_args(args, agent)  # the encoder loaded and checked before the bus
    try:
        config = LearnerConfig(bus=bus_config(args), policy_name=args.policy_name, task=args.task,
                               reward_source=args.reward_source, task_share=args.task_share, agent=agent,
                               image_encoder=image_encoder,
                               safety_terminal=args.safety_terminal,
                               checkpoint_dir=args.checkpoint_dir, publish_every=args.publish_every,
                               max_steps=args.updates, seed=args.seed, linger=args.linger,
                               rate_limit=None if args.samples_per_insert is None else RateLimit(
                                   args.samples_per_insert, args.min_steps_to_sample,
                                   2 * args.batch_size if args.rate_tolerance is None else args.rate_tolerance))
    except ValueError as e:
        print(f"flywheel learner: bad settings: {e}", file=sys.stderr)
        return 2
    stop = stop_event_on_signals()
    with open_session(config.bus, stop=stop) as session:
        config = config_for_task(session, config, stop)
        if config is None:
            return 0
        try:
            service = LearnerService(config, session)
        except CheckpointMismatch as e:
            raise UserError(str(e)) from None
        c = service.learner.config
        reads = "" if c.image_encoder is None else (f", reading encoder {args.encoder} (sha256 "
                                                     f"{c.image_encoder_sha256[:12]}) on {', '.join(c.cameras)} + "
                                                     f"proprio[{c.proprio_dim}]")
        print(f"learner: run {service.learner.run_id} at step {service.learner.steps}, policy {config.policy_name}"
              f"{reads}", flush=True)
        bar = progress_bar(config.max_steps, "learner", "update", initial=service.learner.steps)
        try:
            while not stop.is_set() and not service.done():  # service.run's loop, with a line every --log-every
                if service.step():
                    bar.update(service.learner.steps - bar.n)
                    if service.learner.steps % args.log_every == 0:
                        if "critic_loss" in service.metrics:
                            bar.set_postfix(critic_loss=f"{service.metrics['critic_loss']:.4g}", refresh=False)
                        say(loss_line(service.learner.steps, service.metrics))
            service.run(stop)  # the last publish, and --linger
        finally:
            bar.close()
            service.close()
    print(f"learner: stopped at step {service.learner.steps}, {service.published} versions published", flush=True)
    return 0
