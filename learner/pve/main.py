"""`flywheel encoder train`: pre-train the vision encoder (SAC-PVE) on labelled episodes chosen by SQL.

    flywheel run-episodes ... --labels / flywheel actor --labels    # episodes with depth and segmentation
    flywheel encoder train --data-dir data --where "task = 'lift_green'" --steps 2000 --out data/encoders
    flywheel encoder train --connect tcp/127.0.0.1:7447 --where "task = 'reach'" --out data/encoders

Episodes come from a store on this machine (`--data-dir`, as `flywheel query` and `reward-metrics`
read it) or from a running storage over the bus (NES queries and fetches, as the reward service reads
them). Each training writes the next version `<out>/v<n>/`: encoder.safetensors, encoder.json (config,
the selection's SQL and episodes, the losses, the regression's per-dimension errors), loss.png and
predictions.png. docs/PVE.md is the user's page.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
from pathlib import Path

from wire.cli import UserError, add_bus_arguments, bus_config, positive_int
from wire.progress import progress_bar, say

SELECTION_SQL = ("SELECT episode_id FROM episodes WHERE complete AND file_path <> '' AND ({where}) "
                 "ORDER BY start_time_ns, episode_id")
PREVIEW_FRAMES = 3
"""Frames shown in predictions.png (held-out ones where there are any)."""


def add_parser(subparsers) -> None:
    from learner.pve.config import EncoderConfig, TrainConfig

    e = subparsers.add_parser("encoder", help="the pre-trained vision encoder (SAC-PVE): train it on labelled episodes")
    which = e.add_subparsers(dest="encoder_command", required=True)
    p = which.add_parser("train", help="train a versioned encoder on the labelled episodes an SQL condition selects "
                                       "(segmentation, depth, object auto-encoding, state regression)")
    p.add_argument("--where", required=True, help="SQL condition on the episodes table, e.g. \"task = 'reach'\" "
                                                  "(complete episodes with a data file only)")
    p.add_argument("--out", default="data/encoders", help="versions go to OUT/v<n>/ (default data/encoders)")
    p.add_argument("--data-dir", default=None, help="read a store on this machine instead of a running storage")
    p.add_argument("--db", default=None, help="with --data-dir: metadata URL (default <data-dir>/nes.sqlite3)")
    p.add_argument("--max-episodes", type=positive_int, default=1000, help="episodes read at most (default 1000)")
    d = EncoderConfig()
    t = TrainConfig()
    p.add_argument("--cameras", default=",".join(d.cameras), help=f"comma-separated (default {','.join(d.cameras)})")
    p.add_argument("--image-size", type=int, default=d.image_size, help=f"pixels a side (default {d.image_size})")
    p.add_argument("--channels", default=",".join(map(str, d.channels)),
                   help=f"encoder stage widths (default {','.join(map(str, d.channels))})")
    p.add_argument("--feature-dim", type=int, default=d.feature_dim, help=f"features per camera (default {d.feature_dim})")
    p.add_argument("--regress", default=",".join(d.regression_streams),
                   help="streams the state head regresses: privileged[,proprio] (default privileged)")
    for name in ("lambda_rgb", "lambda_depth", "lambda_segm", "object_weight", "depth_mu"):
        p.add_argument("--" + name.replace("_", "-"), type=float, default=getattr(d, name),
                       help=f"(default {getattr(d, name):g})")
    p.add_argument("--steps", type=int, default=t.steps, help=f"gradient steps (default {t.steps})")
    p.add_argument("--batch-size", type=int, default=t.batch_size, help=f"frames per step (default {t.batch_size})")
    p.add_argument("--learning-rate", type=float, default=t.learning_rate)
    p.add_argument("--eval-every", type=int, default=t.eval_every, help=f"steps between validation losses (default {t.eval_every})")
    p.add_argument("--max-frames", type=int, default=t.max_frames, help=f"frames kept at most, spread over the episodes "
                                                                        f"(default {t.max_frames})")
    p.add_argument("--seed", type=int, default=t.seed)
    p.add_argument("--threads", type=positive_int, default=1,
                   help="torch threads (default 1: on a shared or busy CPU, two threads measured 7 to 70 times slower "
                        "per step than one)")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object as the last line")
    add_bus_arguments(p, listen_by_default=False)
    p.set_defaults(func=train_main)


def _configs(args: argparse.Namespace):
    from learner.pve.config import EncoderConfig, TrainConfig

    try:
        config = EncoderConfig(cameras=tuple(c for c in args.cameras.split(",") if c), image_size=args.image_size,
                               channels=tuple(int(c) for c in args.channels.split(",") if c),
                               feature_dim=args.feature_dim, regression_streams=tuple(s for s in args.regress.split(",") if s),
                               lambda_rgb=args.lambda_rgb, lambda_depth=args.lambda_depth, lambda_segm=args.lambda_segm,
                               object_weight=args.object_weight, depth_mu=args.depth_mu)
        train = TrainConfig(steps=args.steps, batch_size=args.batch_size, learning_rate=args.learning_rate,
                            eval_every=args.eval_every, max_frames=args.max_frames, seed=args.seed)
    except ValueError as e:
        raise UserError(f"bad settings: {e}") from None
    return config, train


class _Source:
    """The selected episodes' ids and steps, from a store here (NesReader) or a running storage (NesClient)."""

    def __init__(self, args: argparse.Namespace, stack) -> None:
        if args.data_dir is not None:
            from storage_service.client import NesReader

            if not Path(args.data_dir).is_dir() and args.db is None:
                raise UserError(f"--data-dir {args.data_dir}: no such directory")
            self.reader = stack.enter_context(NesReader(args.data_dir, args.db))
            self.where = f"the store in {args.data_dir}"
        else:
            from wire.bus import open_session
            from wire.keys import Keys
            from wire.nes import NesClient

            config = bus_config(args)
            session = stack.enter_context(open_session(config))
            self.reader = NesClient(session, Keys(config.namespace), timeout_s=60.0)
            self.where = "storage"

    def ids(self, sql: str, limit: int) -> list[str]:
        return [str(r[0]) for r in self.reader.query(sql, [], max_rows=limit).rows]

    def steps(self, episode_id: str):
        if hasattr(self.reader, "fetch_episode"):
            data = self.reader.fetch_episode(episode_id)
        else:
            (stored,) = self.reader.episodes("SELECT episode_id FROM episodes WHERE episode_id = ?", [episode_id])
            data = stored.data()
        if data.steps is None:
            raise UserError(f"episode {episode_id} has no steps")
        return data.steps


def regression_names(streams: tuple[str, ...], sizes: dict[str, int]) -> list[str]:
    """A name for every regression dimension: the cage's layout field and index (stream[i] elsewhere)."""
    from actors.cage import PRIVILEGED_LAYOUT, PROPRIO_LAYOUT

    layouts = {"privileged": PRIVILEGED_LAYOUT, "proprio": PROPRIO_LAYOUT}
    names = []
    for s in streams:
        layout = layouts[s]
        if max(sl.stop for sl in layout.values()) != sizes[s]:
            names += [f"{s}[{i}]" for i in range(sizes[s])]
            continue
        for field, sl in layout.items():
            names += [f"{field}[{i}]" for i in range(sl.stop - sl.start)]
    return names


def train_main(args: argparse.Namespace) -> int:
    from contextlib import ExitStack

    import numpy as np
    import torch

    from learner.pve import plots
    from learner.pve.losses import LOSS_NAMES
    from learner.pve.training import LabelsMissing, evaluate, labelled_frames, save_encoder, train_encoder
    from reward_service.plots import save_png
    from reward_service.training import split_by_episode
    from storage_service.readonly import check_query
    from storage_service.schema import MetadataError
    from wire.nes import NesError

    config, train = _configs(args)
    torch.set_num_threads(args.threads)
    sql = SELECTION_SQL.format(where=args.where.strip() or "true")
    try:
        check_query(sql)
    except MetadataError as e:
        raise UserError(f"--where: {e}") from None
    with ExitStack() as stack:
        source = _Source(args, stack)
        try:
            ids = source.ids(sql, args.max_episodes)
        except (NesError, MetadataError) as e:
            raise UserError(f"the selection failed on {source.where}: {e}") from None
        if not ids:
            raise UserError(f"no complete episodes in {source.where} match --where {args.where!r}")
        per_episode = max(1, math.ceil(train.max_frames / len(ids)))
        bar = progress_bar(len(ids), "encoder: reading", "episode")
        sizes: dict[str, int] = {}

        def episodes():
            for episode_id in ids:
                steps = source.steps(episode_id)
                sizes.update({s: int(np.prod(steps.observations[s].shape[1:])) for s in config.regression_streams
                              if s in steps.observations})
                bar.update(1)
                yield episode_id, steps

        try:
            frames = labelled_frames(episodes(), config, per_episode)
        except LabelsMissing as e:
            raise UserError(f"{e}: the encoder trains on --labels episodes (flywheel run-episodes / actor --labels) "
                            f"of cameras {','.join(config.cameras)}") from None
        except NesError as e:
            raise UserError(f"storage did not answer: {e}") from None
        except ValueError as e:
            raise UserError(str(e)) from None
        finally:
            bar.close()
    config = dataclasses.replace(config, regression_dim=int(frames.state.shape[1]))
    say(f"encoder: {len(ids)} episodes, {len(frames)} frames of {','.join(config.cameras)} at "
        f"{config.image_size}x{config.image_size}; regressing {config.regression_dim} values "
        f"({','.join(config.regression_streams)})")
    bar = progress_bar(train.steps, "encoder: training", "step")

    def on_eval(step: int, mean: dict, val: dict | None) -> None:
        bar.update(step - bar.n)
        line = " ".join(f"{k}={mean[k]:.4g}" for k in LOSS_NAMES)
        say(f"encoder: step {step}/{train.steps} train {line}" + (f" | validation total={val['total']:.4g}" if val else ""))

    try:
        model, report = train_encoder(frames, config, train, on_eval)
    except FloatingPointError as e:
        raise UserError(f"training diverged: {e}; try a smaller --learning-rate") from None
    finally:
        bar.close()
    train_ids, val_ids = split_by_episode(frames.episode_ids, train.val_fraction, train.seed)
    shown = frames.subset(val_ids or train_ids)
    names = regression_names(config.regression_streams, sizes)
    regression = _regression_errors(model, shown, names)
    first, last = (float(np.mean([r["total"] for r in part])) for part in (report.train_loss[:20], report.train_loss[-20:]))
    final = evaluate(model, shown)
    metadata = {
        "selection": {"where": args.where, "sql": sql, "source": "store" if args.data_dir else "storage",
                      "episodes": len(ids), "episode_ids": ids, "frames": len(frames),
                      "train_episode_ids": train_ids, "val_episode_ids": val_ids},
        "train_config": train.to_json_dict(),
        "losses": {"train": report.train_loss, "val": report.val_loss,
                   "first_20_mean_total": first, "last_20_mean_total": last,
                   ("val_final" if val_ids else "train_final"): final},
        "regression": regression,
        "wall_time_s": report.wall_time_s, "torch_threads": torch.get_num_threads(),
    }
    out = save_encoder(model, args.out, metadata)
    lambdas = {"auto_encoding": config.lambda_rgb, "depth": config.lambda_depth, "segmentation": config.lambda_segm}
    save_png(plots.loss_curve(report.train_loss, report.val_loss, lambdas), out / "loss.png")
    pick = torch.linspace(0, len(shown) - 1, min(PREVIEW_FRAMES, len(shown))).round().long()
    with torch.no_grad():
        pred = model(shown.rgb[pick])
    save_png(plots.predictions(config.cameras, shown.rgb[pick].numpy(), shown.segmentation[pick].numpy(),
                               shown.depth[pick].numpy(), {k: pred[k].numpy() for k in ("segmentation", "depth", "rgb")},
                               config.object_class, config.depth_clip_m), out / "predictions.png")
    summary = {"out": str(out), "episodes": len(ids), "frames": len(frames), "steps": train.steps,
               "first_20_mean_total": first, "last_20_mean_total": last, "wall_time_s": round(report.wall_time_s, 1),
               "final": final, "final_on": "validation" if val_ids else "training"}
    say(f"encoder: wrote {out} ({len(ids)} episodes, {train.steps} steps in {report.wall_time_s:.0f} s); total loss "
        f"{first:.4g} -> {last:.4g} (first / last 20 steps); {summary['final_on']} losses "
        + " ".join(f"{k}={final[k]:.4g}" for k in LOSS_NAMES))
    shown_dims = sorted(regression["dims"], key=lambda r: -r["mean_rmse"])[:6]
    if shown_dims:
        say(f"encoder: regression RMSE on {summary['final_on']} frames, model vs training mean (largest): "
            + ", ".join(f"{r['name']} {r['rmse']:.3g} vs {r['mean_rmse']:.3g}" for r in shown_dims))
    if args.json:
        print(json.dumps(summary))
    return 0


def _regression_errors(model, frames, names: list[str]) -> dict:
    """Per regressed dimension over `frames`, in the stream's units: the model's RMSE beside the RMSE of
    answering the training frames' mean (what a head that learnt nothing scores); dimensions constant in
    training (std below the floor) are left out."""
    import torch

    from learner.pve.networks import STATE_STD_FLOOR

    with torch.no_grad():
        pred = torch.cat([model.predict_state(frames.rgb[i:i + 64]) for i in range(0, len(frames), 64)])
    truth = frames.state
    rmse = (pred - truth).pow(2).mean(0).sqrt()
    baseline = (model.state_mean - truth).pow(2).mean(0).sqrt()
    varies = model.state_std > STATE_STD_FLOOR
    dims = [{"name": n, "rmse": float(r), "mean_rmse": float(b)}
            for n, r, b, v in zip(names, rmse, baseline, varies) if bool(v)]
    return {"frames": len(frames), "dims": dims}
