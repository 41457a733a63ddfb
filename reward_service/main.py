"""`flywheel reward` (the reward service) and `flywheel oracle-sketch` (bulk sketches from the oracle)."""

from __future__ import annotations

import argparse
import logging
import sys
import uuid

from wire.cli import UserError, positive_int, add_bus_arguments, bus_config, stop_event_on_signals
from reward_service.config import VARIANTS, RewardServiceConfig
from wire.bus import open_session
from wire.keys import Keys
from wire.messages import EpisodeType, RewardSketch
from wire.nes import NesClient, NesError
from wire.progress import progress_bar, say

log = logging.getLogger(__name__)

UNSKETCHED_SQL = (
    "SELECT e.episode_id FROM episodes e WHERE e.task = ? AND e.complete AND e.file_path <> '' AND NOT EXISTS ("
    "SELECT 1 FROM reward_sketches s WHERE s.episode_id = e.episode_id AND s.task = ?) "
    "AND (? = '' OR e.episode_type = ?) AND (? = '' OR e.policy_name = ?) ORDER BY e.start_time_ns LIMIT ?"
)


def add_parsers(subparsers) -> None:
    from reward_service import report

    report.add_parser(subparsers)
    p = subparsers.add_parser("reward", help="run the reward service: train reward models from sketches, "
                                             "annotate every stored episode")
    p.add_argument("--tasks", default="lift_green,stack_green_on_red", help="comma-separated tasks")
    p.add_argument("--model-dir", default="data/reward_models")
    p.add_argument("--variant", choices=VARIANTS, default="state")
    p.add_argument("--encoder", default=None, metavar="DIR_OR_FILE",
                   help="with --variant pixel: a pre-trained vision encoder (`flywheel encoder train`'s v<n>/ or its "
                        "encoder.safetensors); the reward models read its frozen features of the cameras, only a small "
                        "head on them and the proprio trains (its sha256 recorded with every model)")
    p.add_argument("--min-sketches", type=int, default=20)
    p.add_argument("--retrain-every", type=int, default=50)
    p.add_argument("--train-steps", type=int, default=RewardServiceConfig.train_steps)
    p.add_argument("--mu-s", type=float, default=RewardServiceConfig.mu_s,
                   help="sketch margin of the rank loss (default %(default)s; the paper: 0.2)")
    p.add_argument("--mu-r", type=float, default=RewardServiceConfig.mu_r,
                   help="reward margin of the rank loss (default %(default)s; the paper: 0.1)")
    p.add_argument("--annotate-batch", type=int, default=32, help="episodes annotated per round and task")
    p.add_argument("--poll-interval-s", type=float, default=2.0)
    p.add_argument("--service-id", default="reward-0")
    add_bus_arguments(p, listen_by_default=False)
    p.set_defaults(func=main)

    o = subparsers.add_parser("oracle-sketch", help="sketch stored episodes from their privileged progress "
                                                    "(simulated annotators, for experiments and tests)")
    o.add_argument("--task", required=True)
    o.add_argument("--annotators", type=positive_int, default=2, help="simulated annotators per episode (default 2)")
    o.add_argument("--limit", type=positive_int, default=1000, help="episodes to sketch at most (default 1000; per round with --follow)")
    o.add_argument("--episode-type", default="", choices=["", *(t.value for t in EpisodeType)],
                   help="only episodes of this type, e.g. agent (default: every type)")
    o.add_argument("--policy-name", default="", metavar="NAME",
                   help="only episodes of this policy, e.g. one learner's (default: every policy)")
    o.add_argument("--follow", action="store_true",
                   help="keep sketching episodes as they land until stopped (stands in for people at `flywheel sketch`)")
    o.add_argument("--poll-interval-s", type=float, default=2.0, help="with --follow: seconds between rounds")
    add_bus_arguments(o, listen_by_default=False)
    o.set_defaults(func=oracle_main)


def check_task_layouts(session, config: RewardServiceConfig) -> None:
    """Each task's reward network from its recorded spec (`reward_service.service.model_config_for_spec`),
    with a line for another env's inputs; UserError in one line where the variant cannot read a task's
    streams (the pixel network on another env). A task with no stored episode yet, or storage not answering,
    is left to the service, which reads the spec when it first trains."""
    from learner.d4pg.config import is_cage_layout, vector_streams_of
    from reward_service.service import LayoutError, model_config_for_spec
    from wire.specs import first_episode_start

    nes = NesClient(session, Keys(config.bus.namespace), timeout_s=5.0)
    for task in config.tasks:
        try:
            start = first_episode_start(nes, task)
        except NesError:
            return
        if start is None or is_cage_layout(vector_streams_of(start.streams)):
            continue
        try:
            model = model_config_for_spec(config.variant, start)
        except LayoutError as e:
            raise UserError(str(e)) from None
        print(f"reward {config.service_id}: {task} from episode {start.episode_id}: inputs "
              f"{', '.join(f'{n}[{w}]' for n, w in model.streams)}", flush=True)


def main(args: argparse.Namespace) -> int:
    from reward_service.service import RewardService  # torch: imported only by the commands that need it

    try:
        config = RewardServiceConfig(
            bus=bus_config(args), tasks=tuple(t for t in args.tasks.split(",") if t), model_dir=args.model_dir,
            variant=args.variant, encoder=args.encoder, min_sketches=args.min_sketches, retrain_every=args.retrain_every,
            train_steps=args.train_steps, mu_s=args.mu_s, mu_r=args.mu_r, annotate_batch=args.annotate_batch,
            poll_interval_s=args.poll_interval_s, service_id=args.service_id,
        )
    except ValueError as e:
        raise UserError(f"bad settings: {e}") from None
    reads = ""
    if config.encoder is not None:  # refused in one line before the bus: no such file, not an encoder, other cameras
        from reward_service.networks import RewardModelConfig
        from reward_service.vision import EncoderRefused, with_pretrained_encoder

        try:
            reading, _ = with_pretrained_encoder(RewardModelConfig(variant=config.variant), config.encoder)
        except EncoderRefused as e:
            raise UserError(str(e)) from None
        reads = (f", reading encoder {config.encoder} (sha256 {reading.image_encoder_sha256[:12]}) on "
                 f"{', '.join(reading.cameras)} + proprio")
    stop = stop_event_on_signals()
    with open_session(config.bus, stop=stop) as session:
        check_task_layouts(session, config)
        service = RewardService(config, session)
        print(f"reward {config.service_id}: tasks {', '.join(config.tasks)}, models in {config.model_dir}{reads}",
              flush=True)
        try:
            run_with_progress(service, stop)
        finally:
            service.close()
    print(f"reward {config.service_id}: stopped; {dict(service.stats)}", flush=True)
    return 0


def run_with_progress(service, stop) -> None:
    """`service.run`'s loop with a bar of annotations stored and a line for each model trained and each
    round that annotated episodes."""
    name = f"reward {service.config.service_id}"
    bar = progress_bar(None, name, "annotation")
    newest: dict[str, tuple[int, int]] = {}
    try:
        while not stop.is_set():
            models, annotated = service.stats["models_trained"], service.stats["annotations_stored"]
            busy = service.step()
            if service.stats["models_trained"] > models:
                for task in service.config.tasks:
                    try:
                        latest = service.latest_model(task)
                    except NesError:  # storage away a moment: the next model's line says it
                        continue
                    if latest is not None and latest != newest.get(task):
                        newest[task] = latest
                        known = service.model_configs.get(task)  # read when it trained; another env's: its inputs
                        streams = known.streams if known is not None else ()
                        inputs = f" (inputs {', '.join(f'{n}[{w}]' for n, w in streams)})" if streams else ""
                        say(f"{name}: trained {task} v{latest[0]} on {latest[1]} sketches{inputs}")
            if (new := service.stats["annotations_stored"] - annotated) > 0:
                bar.update(new)
                say(f"{name}: {new} episodes annotated ({service.stats['annotations_stored']} in all)")
            if not busy:
                stop.wait(service.config.poll_interval_s)
    finally:
        bar.close()


def sketch_with_oracle(nes: NesClient, task: str, annotators: int, limit: int, episode_type: str = "",
                       policy_name: str = "") -> int:
    """Oracle sketches for `task`'s unsketched episodes of that task (their stored progress), oldest first,
    only of `episode_type` and of `policy_name` if given; returns how many."""
    from reward_service.oracle import oracle_sketch

    count = 0
    params = [task, task, episode_type, episode_type, policy_name, policy_name, limit]
    for (episode_id,) in nes.query(UNSKETCHED_SQL, params).rows:
        steps = nes.fetch_episode(episode_id).steps
        for a in range(annotators):
            try:
                values = oracle_sketch(steps.progress, episode_id, f"oracle-{a}", success=steps.env_success)
            except ValueError as e:  # no usable progress: this task has no measure the oracle can sketch from
                raise UserError(f"episode {episode_id} of task {task!r}: {e}; the oracle sketcher needs a task "
                                "with a progress measure") from None
            nes.record(RewardSketch(uuid.uuid4().hex, episode_id, f"oracle-{a}", task, values))
            count += 1
    return count


def oracle_main(args: argparse.Namespace) -> int:
    stop = stop_event_on_signals() if args.follow else None
    total = 0
    with open_session(bus_config(args), stop=stop) as session:
        nes = NesClient(session, Keys(args.namespace))
        while True:
            try:
                n = sketch_with_oracle(nes, args.task, args.annotators, args.limit, args.episode_type, args.policy_name)
            except NesError as e:
                if not args.follow:
                    raise UserError(f"storage did not answer: {e}") from None
                log.warning("oracle-sketch: storage did not answer (%s); trying again", e)
                n = 0
            total += n
            if n and args.follow:
                print(f"oracle-sketch: {n} sketches stored for {args.task} ({total} in all)", flush=True)
            if not args.follow or stop.wait(args.poll_interval_s):
                break
        if not total and not args.follow and not nes.query("SELECT 1 FROM episodes WHERE task = ? LIMIT 1",
                                                            [args.task]).rows:
            known = [t for (t,) in nes.query("SELECT DISTINCT task FROM episodes ORDER BY task").rows]
            print(f"oracle-sketch: NES has no episodes of task {args.task!r} (it has: {', '.join(known) or 'none'})",
                  file=sys.stderr)
    print(f"oracle-sketch: {total} sketches stored for {args.task}")
    return 0
