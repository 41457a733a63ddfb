"""`flywheel bench soak`: storage, a learner and N actors run for minutes while storage and the learner
are SIGKILLed at random and the actors' link flaps; then a drain, and acknowledged vs stored."""

from __future__ import annotations

import argparse


def add_parser(bench_subparsers) -> None:
    p = bench_subparsers.add_parser("soak", help="N actors, storage and learner SIGKILLed at random, a link flap: "
                                                 "acknowledged vs stored, duplicates, corrupt files, RSS")
    p.set_defaults(func=bench_soak)


def bench_soak(args: argparse.Namespace) -> int:
    raise SystemExit("flywheel bench soak: not implemented yet")
