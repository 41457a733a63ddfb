"""The actor's status key: answered from the moment it is declared."""

from __future__ import annotations


def test_an_actor_answers_a_status_query_while_it_is_still_building_its_env_and_policy(tmp_path, port):
    """The status queryable is declared before the env and the policy exist: a query in between gets a status
    (policy version 0), not a callback error."""
    import json
    import threading
    import time

    from actors.config import ActorConfig
    from actors.service import ActorService
    from wire.bus import BusConfig, open_session
    from wire.keys import Keys

    building, answered = threading.Event(), threading.Event()
    replies: list[dict] = []

    class SlowToBuild(ActorService):
        def make_env(self):
            building.set()
            assert answered.wait(30), "no status reply while the env was being built"
            return super().make_env()

    with open_session(BusConfig.loopback(port, namespace="status")) as listening, \
            open_session(BusConfig.loopback(port, listen=False, namespace="status")) as asking:
        def ask():
            assert building.wait(30)
            deadline = time.monotonic() + 20  # until the link is up and the queryable's declaration has arrived
            while not replies and time.monotonic() < deadline:
                for reply in asking.get(Keys("status").status("actor", "a0"), timeout=1.0):
                    if reply.ok is not None:
                        replies.append(json.loads(reply.ok.payload.to_bytes()))
                time.sleep(0.1)
            answered.set()

        asker = threading.Thread(target=ask)
        asker.start()
        actor = SlowToBuild(ActorConfig(bus=BusConfig.loopback(port, namespace="status"), actor_id="a0", task="reach",
                                        policy="expert", episodes=1, spool_dir=tmp_path / "spool"), listening)
        asker.join(timeout=60)
        actor.close()
    assert replies and replies[0]["actor_id"] == "a0" and replies[0]["policy_version"] == 0
