"""Experiment: what makes SAC-STIR2 slow on reach, measured cause by cause with 3 seeds (issue 18, item 3).

    python -m learner.experiments.online_causes run --out runs/online_causes           # every variant, seeds 0-2
    python -m learner.experiments.online_causes run --out runs/online_causes --only r2-L5 bc-sum
    python -m learner.experiments.online_causes report --out runs/online_causes \
        --json docs/results/online_causes_reach.json                                    # the records + the table
    python -m learner.experiments.online_causes run --records docs/results/online_causes_reach.json  # the rest
    python -m learner.experiments.online_causes table docs/results/online_causes_reach.json         # the docs' table

`run` runs each variant of `VARIANTS` (a method of Table 5.1 plus `--set` overrides of its config) for each
seed as its own `python -m learner.experiments.online run` process, `--jobs` at a time, into
`<out>/<variant>/`. A run whose file is already there and complete is skipped, and so is one that the
records file given with `--records` holds (a report's `--json`, committed), so an interrupted study
resumes where it stopped (a session's processes end with it, and runs/ with the machine). `report` reads every run and writes one
record per run: final and best training success, updates to 90%, how long its successes are, the BC
Q-filter's pass rate, SAIL's correction, and the critic's over-estimation (its Q of the agent's own
steps against their Monte-Carlo return), then prints the table of means over seeds.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from learner.experiments.online import THRESHOLD, first_reaching
from learner.online.r2 import max_bonus

TASK = "reach"
"""The study's task; `--task push_button` runs the same variants there (Table 5.1's other column)."""
DEMO_STEPS = 5.7
"""Mean length of reach's successful expert demonstrations (docs/ONLINE.md); sacr2's N."""
SACR2_BONUS = round(100.0 / (DEMO_STEPS - 1.0), 2)
"""sacr2's b = R / (N - 1) (its Sec. 3: "b ~ R / (N - 1) provided good results")."""

VARIANTS: dict[str, tuple[str, str, dict]] = {
    # name: (study, method, overrides of the method's config)
    "stir2": ("baseline", "sac-stir2", {}),
    "r2-L3": ("R2 window and bonus", "sac-stir2", {"r2_relabel_steps": 3}),
    "r2-L5": ("R2 window and bonus", "sac-stir2", {"r2_relabel_steps": 5}),
    "r2-L3-sacr2": ("R2 window and bonus", "sac-stir2", {"r2_relabel_steps": 3, "r2_bonus": SACR2_BONUS}),
    "r2-L5-sacr2": ("R2 window and bonus", "sac-stir2", {"r2_relabel_steps": 5, "r2_bonus": SACR2_BONUS}),
    "r2-L10-sacr2": ("R2 window and bonus", "sac-stir2", {"r2_bonus": SACR2_BONUS}),
    "qfilter-off": ("BC's Q-filter", "sac-stir2", {"bc_q_filter": False}),
    "bc-sum": ("BC summed", "sac-stir2", {"bc_reduction": "sum"}),
    "sail-0": ("SAIL's weight", "sac-stir2", {"sail_weight": 0.0}),
    "sail-0.3": ("SAIL's weight", "sac-stir2", {"sail_weight": 0.3}),
    "timeout-terminal": ("value levers", "sac-stir2", {"time_limit_terminal": True}),
    "tau-0.02": ("value levers", "sac-stir2", {"target_smoothing": 0.02}),
    "r2-L5-tt": ("value levers", "sac-stir2", {"r2_relabel_steps": 5, "time_limit_terminal": True}),
    "stir2-no-r2": ("value levers", "sac-stir2", {"r2": False}),
    "sac-demo-tt": ("value levers", "sac-demo", {"time_limit_terminal": True}),
    "sac-fd-tt": ("value levers", "sac-fd", {"time_limit_terminal": True}),
    "sac-demo": ("over-estimation per method", "sac-demo", {}),
    "sac-bc": ("over-estimation per method", "sac-bc", {}),
    "sac-sail": ("over-estimation per method", "sac-sail", {}),
    "sac-fd": ("over-estimation per method", "sac-fd", {}),
    "sac-r2": ("over-estimation per method", "sac-r2", {}),
}
HIDDEN = "128,128"
"""The hidden widths of every results row in docs/ONLINE.md (half the config's cost per update)."""


def run_file(out: Path, variant: str, seed: int, task: str = TASK) -> Path:
    return out / variant / f"{task}__{VARIANTS[variant][1]}__s{seed}.json"


def done(path: Path) -> bool:
    try:
        return not json.loads(path.read_text())["partial"]
    except (OSError, ValueError, KeyError):
        return False


AUDIT_EPISODES = 20
"""Each run ends with a value audit of this many rollouts (learner.online.audit); 0 in `run --audit 0`."""


def command(out: Path, variant: str, seed: int, updates: int, task: str = TASK, audit: int = AUDIT_EPISODES) -> list[str]:
    _, method, overrides = VARIANTS[variant]
    cmd = [sys.executable, "-m", "learner.experiments.online", "run", "--task", task, "--method", method,
           "--seed", str(seed), "--updates", str(updates), "--hidden", HIDDEN, "--out", str(out / variant),
           "--log-every", "1000000", "--audit-episodes", str(audit)]
    for key, value in overrides.items():
        cmd += ["--set", f"{key}={json.dumps(value)}"]
    return cmd


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    unknown = sorted(set(args.only or ()) - set(VARIANTS))
    if unknown:
        raise SystemExit(f"unknown variant(s) {unknown}; known: {sorted(VARIANTS)}")
    recorded = set()
    if args.records and Path(args.records).is_file() and not args.rerun:  # runs a report committed: runs/ does not outlive a session
        recorded = {(r["variant"], r["seed"]) for r in json.loads(Path(args.records).read_text()) if r["task"] == args.task}
    todo = [(v, s) for v in (args.only or VARIANTS) for s in args.seeds
            if (v, s) not in recorded and not done(run_file(out, v, s, args.task))]
    print(f"online causes: {len(todo)} runs to do, {args.jobs} at a time, {args.updates} updates each", flush=True)

    def one(job: tuple[str, int]) -> int:
        variant, seed = job
        (out / variant).mkdir(parents=True, exist_ok=True)
        log = (out / variant / f"s{seed}.log").open("w")
        started = time.time()
        rc = subprocess.call(["nice", "-n", str(args.nice), *command(out, variant, seed, args.updates, args.task, args.audit)],
                             stdout=log, stderr=subprocess.STDOUT, env={**os.environ, "MUJOCO_GL": os.environ.get(
                                 "MUJOCO_GL", "egl")})
        print(f"online causes: {variant} seed {seed} rc {rc} in {time.time() - started:.0f} s", flush=True)
        return rc

    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        codes = list(pool.map(one, todo))
    return int(any(codes))


def _mean(values: list) -> float | None:
    values = [v for v in values if v is not None]
    return float(np.mean(values)) if values else None


def record(variant: str, doc: dict, min_episodes: int) -> dict:
    """One run's record (see the module docstring); the means over its online episodes (after pre-training)."""
    study, method, overrides = VARIANTS[variant]
    summary, config = doc["summary"], doc["config"]
    hist = summary["history"]
    online = [h for h in hist if h["updates"] > 0]
    last = hist[-100:]
    hit = first_reaching(hist, THRESHOLD, min_episodes)
    gaps = [h["q_episode"] - h["return_episode"] for h in online if h.get("q_episode") is not None]
    relabelled_gaps = [h["q_episode"] - h["return_episode_relabelled"] for h in online
                       if h.get("return_episode_relabelled") is not None]
    failed_q = [h["q_episode"] for h in online if h.get("q_episode") is not None and not h["success"]]
    last_gaps = [h["q_episode"] - h["return_episode"] for h in last if h.get("q_episode") is not None]
    success_steps = [h["steps"] for h in last if h["success"]]
    bonus = config["r2_bonus"] if config["r2_bonus"] is not None else max_bonus(
        config["success_reward"], config["discount"], config["r2_relabel_steps"])
    return {
        "study": study, "variant": variant, "task": doc["task"], "method": method, "overrides": overrides,
        "seed": doc["seed"], "updates": summary["updates"], "env_steps": summary["env_steps"], "episodes": len(hist),
        "final": hist[-1]["success_rate"], "best": max(h["success_rate"] for h in hist if h["episode"] + 1 >= min_episodes)
        if len(hist) >= min_episodes else None,
        "updates_to_90": hit["updates"] if hit else None,
        "success_steps_last_100": _mean(success_steps),
        "demo_steps_mean": summary["demo_transitions"] / max(1, summary["demo_episodes"]),
        "r2_window": config["r2_relabel_steps"] if config["r2"] else None, "r2_bonus": bonus if config["r2"] else None,
        "bc_filter_pass": _mean([h.get("bc_filter_pass") for h in online]),
        "bc_filter_pass_last_100": _mean([h.get("bc_filter_pass") for h in last]),
        "sail_correction": _mean([h.get("sail_correction") for h in online]),
        "q_target": _mean([h.get("q_target") for h in online]),
        "over_estimation": _mean(gaps), "over_estimation_last_100": _mean(last_gaps),
        "over_estimation_relabelled": _mean(relabelled_gaps), "q_failed_episodes": _mean(failed_q),
        "q_episode_last_100": _mean([h.get("q_episode") for h in last]),
        "return_last_100": _mean([h.get("return_episode") for h in last]),
        "wall_s": doc["wall_s"], "cpu_s": doc["cpu_s"], "load_average": doc["compute"]["load_average"],
        "cpu": doc["compute"].get("cpu"),
        **({f"audit_{k}": v for k, v in doc["value_audit"].items() if k != "first_steps"} if "value_audit" in doc else {}),
    }


def _fmt(value, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def table(records: list[dict]) -> str:
    """Means over seeds per variant, in VARIANTS' order."""
    lines = ["| variant | study | seeds | final (per seed) | best | to 90% (seeds) | success steps | BC filter pass | SAIL correction "
             "| Q - G (all) | Q - G (last 100) | Q of failed episodes | CPU |", "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for variant in VARIANTS:
        rs = [r for r in records if r["variant"] == variant]
        if not rs:
            continue
        reached = [r["updates_to_90"] for r in rs if r["updates_to_90"] is not None]
        to90 = f"{np.mean(reached) / 1000:.1f}k ({len(reached)}/{len(rs)})" if reached else f"- (0/{len(rs)})"
        m = lambda key: _mean([r[key] for r in rs])  # noqa: E731
        lines.append(f"| {variant} | {rs[0]['study']} | {','.join(str(r['seed']) for r in rs)} | {_fmt(m('final'), '.2f')} "
                     f"({', '.join(format(r['final'], '.2f') for r in rs)}) "
                     f"| {_fmt(m('best'), '.2f')} | {to90} | {_fmt(m('success_steps_last_100'), '.1f')} "
                     f"| {_fmt(m('bc_filter_pass'), '.2f')} | {_fmt(m('sail_correction'), '.1f')} "
                     f"| {_fmt(m('over_estimation'), '.1f')} | {_fmt(m('over_estimation_last_100'), '.1f')} "
                     f"| {_fmt(m('q_failed_episodes'), '.1f')} | {', '.join(sorted({r.get('cpu') or 'not recorded' for r in rs}))} |")
    audited = [v for v in VARIANTS if any(r["variant"] == v and "audit_q" in r for r in records)]
    if audited:
        lines += ["", "The value audit at each run's end (learner.online.audit: the trained policy rolled out from the task's "
                  "start states with the time limit raised to the audit's horizon; Q against the returns the critic is trained "
                  "towards; means over seeds):", "",
                  "| variant | seeds | rollouts x horizon | rollout success | alpha | Q | G (env) | G soft (+ entropy) "
                  "| G R2 (+ bonus) | Q - G R2 | Q - G |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for variant in audited:
        rs = [r for r in records if r["variant"] == variant and "audit_q" in r]
        m = lambda key: _mean([r[key] for r in rs])  # noqa: E731
        lines.append(f"| {variant} | {','.join(str(r['seed']) for r in rs)} | {rs[0]['audit_episodes']} x {rs[0]['audit_horizon']} "
                     f"| {_fmt(m('audit_success_rate'), '.2f')} | {_fmt(m('audit_alpha'), '.3f')} | {_fmt(m('audit_q'), '.1f')} "
                     f"| {_fmt(m('audit_return'), '.1f')} | {_fmt(m('audit_soft_return'), '.1f')} "
                     f"| {_fmt(m('audit_relabelled_return'), '.1f')} | {_fmt(m('audit_over_estimation'), '.1f')} "
                     f"| {_fmt(m('audit_over_estimation_env'), '.1f')} |")
    return "\n".join(lines)


def report(args: argparse.Namespace) -> int:
    out = Path(args.out)
    records = []
    for variant in VARIANTS:
        for path in sorted((out / variant).glob(f"{args.task}__*__s*.json")):
            doc = json.loads(path.read_text())
            if doc.get("partial"):
                print(f"{path}: still partial, left out", file=sys.stderr)
                continue
            records.append(record(variant, doc, args.min_episodes))
    if args.json and Path(args.json).is_file():  # an earlier session's records stay, unless rerun here
        have = {(r["variant"], r["seed"]) for r in records}
        earlier = [r for r in json.loads(Path(args.json).read_text()) if (r["variant"], r["seed"]) not in have]
        records = sorted(earlier + records, key=lambda r: (list(VARIANTS).index(r["variant"]), r["seed"]))
    if args.json:
        Path(args.json).write_text(json.dumps(records, indent=1) + "\n")
    print(table(records))
    return 0


def table_main(args: argparse.Namespace) -> int:
    print(table(json.loads(Path(args.records).read_text())))
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="run the variants' seeds that are not done yet")
    r.add_argument("--out", default="runs/online_causes")
    r.add_argument("--task", default=TASK, choices=("reach", "push_button"))
    r.add_argument("--only", nargs="*", help=f"variants to run (default: all of {', '.join(VARIANTS)})")
    r.add_argument("--seeds", type=int, nargs="*", default=[0, 1, 2])
    r.add_argument("--updates", type=int, default=12000)
    r.add_argument("--records", help="skip the runs this report's records file already holds (report --json)")
    r.add_argument("--rerun", action="store_true", help="run the records file's runs again too (e.g. to add an audit)")
    r.add_argument("--audit", type=int, default=AUDIT_EPISODES, metavar="N",
                   help=f"value-audit rollouts at each run's end (default {AUDIT_EPISODES}; 0: none)")
    r.add_argument("--jobs", type=int, default=2)
    r.add_argument("--nice", type=int, default=10)
    r.set_defaults(func=run)
    p = sub.add_parser("report", help="one record per finished run, and the table of means")
    p.add_argument("--out", default="runs/online_causes")
    p.add_argument("--task", default=TASK, choices=("reach", "push_button"))
    p.add_argument("--json", help="write the records here (a list of objects)")
    p.add_argument("--min-episodes", type=int, default=100)
    p.set_defaults(func=report)
    t = sub.add_parser("table", help="the table of means from a records file (report --json), as docs/ONLINE.md embeds it")
    t.add_argument("records")
    t.set_defaults(func=table_main)
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
