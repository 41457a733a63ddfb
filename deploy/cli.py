"""The `flywheel` command: one entry point, subcommands implemented in the folders they belong to."""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys

from wire.cli import USER_ERRORS


COMMANDS = (
    # (module, its function that adds the subparsers, the commands it adds), in `flywheel --help` order
    ("deploy.up", "add_parser", ("up",)),
    ("deploy.certs", "add_parser", ("certs",)),
    ("actors.episodes", "add_parser", ("run-episodes",)),
    ("actors.main", "add_parser", ("actor",)),
    ("actors.teleop.main", "add_parser", ("teleop",)),
    ("actors.evaluate", "add_parser", ("eval",)),
    ("storage_service.main", "add_parser", ("storage",)),
    ("learner.d4pg.main", "add_parser", ("learner",)),
    ("learner.online.main", "add_parser", ("online",)),
    ("storage_service.query_cli", "add_parsers", ("query", "tag")),
    ("storage_service.datasets.cli", "add_parsers", ("export", "import")),
    ("reward_service.main", "add_parsers", ("reward", "oracle-sketch", "reward-metrics")),
    ("reward_service.sketch_cli", "add_parser", ("sketch",)),
    ("learner.pve.main", "add_parser", ("encoder",)),
    ("deploy.rerun_screenshot", "add_parser", ("rerun-screenshot",)),
)
"""Every subcommand's module is imported only to parse its own command line (or for --help): building all
of them imports MuJoCo, the cage and the rest, about 3 s on a busy machine, which every command paid before
it started (the sketch page answered only after it)."""
BENCHES = ("actors.bench", "storage_service.bench_ingest", "storage_service.bench_query",
           "reward_service.bench_annotate", "learner.d4pg.bench", "learner.d4pg.bench_broadcast",
           "learner.online.bench", "learner.pve.bench", "deploy.bench_telemetry", "deploy.bench_soak")
"""The modules of `flywheel bench`'s benchmarks, each with an `add_parser`."""


def _command_of(argv: list[str] | None) -> str | None:
    """The subcommand `argv` names (its first positional argument after the global flags), if any."""
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--log-level")
    pre.add_argument("command", nargs="?")
    known, _ = pre.parse_known_args(sys.argv[1:] if argv is None else argv)
    return known.command


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The whole command line; with `argv`, only the subcommand it names is built (all if it names none
    that is known, so that --help and a misspelt command list every one)."""
    command = _command_of(argv) if argv is not None else None
    known = {c for _, _, commands in COMMANDS for c in commands} | {"bench"}
    wanted = command if command in known else None
    parser = argparse.ArgumentParser(prog="flywheel", description="Flywheel: a data flywheel for robot learning.")
    parser.add_argument("--log-level", default="WARNING", help="logging level (default WARNING)")
    sub = parser.add_subparsers(dest="command", required=True)
    for module, adder, commands in COMMANDS:
        if wanted is None or wanted in commands:
            getattr(importlib.import_module(module), adder)(sub)
    if wanted in (None, "bench"):
        benches = sub.add_parser("bench", help="benchmarks; each prints one JSON object as its last line")
        which = benches.add_subparsers(dest="bench", required=True)
        for module in BENCHES:
            importlib.import_module(module).add_parser(which)
    return parser


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")  # software rendering without a display
    argv = sys.argv[1:] if argv is None else argv
    args = build_parser(argv).parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        return args.func(args) or 0
    except USER_ERRORS as e:  # a bad value, no storage, plaintext beyond loopback: one line, not a traceback
        print(f"flywheel {args.command}: {' '.join(str(e).split())}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
