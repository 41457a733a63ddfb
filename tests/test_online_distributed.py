"""The online loop distributed (issue 6, item 6): storage, a scripted expert, the online learner and
two exploring online actors as processes, fixed seeds, a short budget. From the store alone: the
agent episodes' policy versions rise and the last agent episodes succeed more than the first."""

from __future__ import annotations

import json
import pickle
import time

import pytest

from deploy.up import config_from_toml
from tests.cluster import ROOT, Cluster, wait_for
from tests.test_nes_processes import wait_exit, wait_ready
from wire import codec
from wire.bus import BusConfig, open_session, put_data
from wire.keys import Keys
from wire.messages import PolicyWeights

pytestmark = pytest.mark.slow

K = 30
"""Agent episodes compared: the first K of a learned version against the last K."""
# The learner's settings are deploy/online.toml's (what `flywheel up --config deploy/online.toml` runs): what
# improved fastest in this budget (docs/ONLINE.md, "Which method, measured"): DDPG + R2 + n-step + SAIL with a
# strong unfiltered BC term on a fixed 25% demo share; replay ratio 4 and no pre-training, so the learner waits
# for data and the first versions are still weak when the first agent episodes run.
_SETTINGS = config_from_toml((ROOT / "deploy" / "online.toml").read_text()).learner
UPDATES = _SETTINGS.steps
LEARNER = ("--method", _SETTINGS.method, *_SETTINGS.args, "--publish-every", str(_SETTINGS.publish_every),
           "--updates", str(UPDATES))
AGENT_EPISODES = ("SELECT actor_id, policy_version, env_success, num_steps FROM episodes "
                  "WHERE episode_type = 'agent' AND complete ORDER BY start_time_ns, episode_id")


def online_learner(c: Cluster, *extra: str):
    return c._spawn(["online", "serve", "--policy-name", "reach", "--task", "reach", *LEARNER, *extra,
                     "--namespace", c.namespace, "--connect", c.endpoint], "online")


def learner_status(session, keys: Keys) -> dict:
    for reply in session.get(keys.status("online_learner", "online-0"), timeout=2.0):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
    return {}


def test_distributed_online_loop_improves_and_versions_rise(tmp_path):
    began = time.monotonic()
    c = Cluster(tmp_path)
    try:
        c.storage()
        wait_ready(c)
        expert = c.actor("demo", 40, policy="expert", seed=1000)
        learner = online_learner(c)
        for i in range(2):
            c.actor(f"online{i}", "forever", policy="online:reach", seed=100_000 * (i + 1))
        keys = Keys(c.namespace)
        with open_session(BusConfig(namespace=c.namespace, connect=(c.endpoint,))) as session:
            status = wait_for(lambda: (lambda st: st if st.get("published") else None)(learner_status(session, keys)),
                              120, "the first broadcast")
            assert status["algorithm"] == "ddpg" and status["demos"] >= 20
            # a pickle dressed as a newer version: every actor logs and rejects it, and goes on
            bad = PolicyWeights.from_bytes("reach", 10**6, 0, pickle.dumps({"w": list(range(10))}))
            put_data(session, keys.policy("reach"), codec.encode(bad))
            for i in range(2):
                wait_for(lambda: "rejected weights v1000000: not safetensors" in c.log(f"online{i}"), 60,
                         f"online{i} to reject the pickle")
        assert wait_exit(learner, 240, c, "online") == 0, c.log("online")[-3000:]
        wait_exit(expert, 30, c, "demo")
        c.stop_all()
        rows = c.rows(AGENT_EPISODES)
        learned = [(a, v, bool(s)) for a, v, s, _ in rows if v > 0]
        for actor in ("online0", "online1"):
            mine = [v for a, v, _ in learned if a == actor]
            assert mine == sorted(mine) and len(set(mine)) >= 3, f"{actor}: versions {mine}"
        assert len(learned) >= 2 * K, f"only {len(learned)} learned agent episodes"
        first = sum(s for _, _, s in learned[:K]) / K
        last = sum(s for _, _, s in learned[-K:]) / K
        by_version: dict[int, list[bool]] = {}
        for _, v, s in learned:
            by_version.setdefault(v, []).append(s)
        figures = {"wall_s": round(time.monotonic() - began, 1), "first": first, "last": last,
                   "learned_episodes": len(learned), "random_episodes": sum(v == 0 for _, v, _, _ in rows),
                   "by_version": {v: f"{sum(x)}/{len(x)}" for v, x in sorted(by_version.items())}}
        print(json.dumps(figures))
        (tmp_path / "figures.json").write_text(json.dumps(figures))
        assert last > first, figures
        versions = [v for (v,) in c.rows("SELECT version FROM policies WHERE name = 'reach' ORDER BY version")]
        assert versions == sorted(versions) and versions[-1] == UPDATES and 10**6 not in versions
    finally:
        c.stop_all()
