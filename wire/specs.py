"""A task's recorded spec, as consumers of stored episodes read it from NES: the streams, action width and
bounds of the task's first stored episode (every episode of a task comes from the same env).

    start = first_episode_start(nes, "InvertedPendulum-v5")     # EpisodeStart, or None while NES has none
    describe(start)                                              # "streams state[4], 1 actions"

The learners and the reward service build their inputs from it (`learner.online.networks.features_of_streams`,
`learner.d4pg.main.agent_for_spec`, `reward_service.service.model_config_for_spec`; docs/PLUGINS.md).
"""

from __future__ import annotations

import logging
import threading

from wire.messages import IMAGE_KINDS, EpisodeStart
from wire.nes import NesError

log = logging.getLogger(__name__)

FIRST_EPISODE_SQL = ("SELECT episode_id FROM episodes WHERE task = ? AND complete AND file_path <> '' "
                     "ORDER BY stored_time_ns, episode_id LIMIT 1")


def first_episode_start(nes, task: str) -> EpisodeStart | None:
    """The start of `task`'s first complete stored episode (a `wire.nes.NesClient`), or None if there is
    none yet; NesError if storage does not answer."""
    rows = nes.query(FIRST_EPISODE_SQL, [task]).rows
    return nes.fetch_episode(rows[0][0]).start if rows else None


def wait_for_first_episode_start(nes, task: str, stop: threading.Event, poll_interval_s: float = 1.0,
                                  who: str = "learner") -> EpisodeStart | None:
    """`first_episode_start`, asked again every `poll_interval_s` until the task has an episode (storage not
    answering is retried, with a warning naming `who`); None if `stop` is set first."""
    while not stop.is_set():
        try:
            start = first_episode_start(nes, task)
            if start is not None:
                return start
        except NesError as e:
            log.warning("%s: asking NES for the first episode of %s: %s", who, task, e)
        stop.wait(poll_interval_s)
    return None


def describe(start: EpisodeStart) -> str:
    """e.g. "streams state[4], 1 actions" (images left out)."""
    vectors = [f"{s.name}{list(s.shape)}" for s in start.streams if s.kind not in IMAGE_KINDS]
    cameras = [s.name for s in start.cameras]
    return (f"streams {', '.join(vectors) or 'none'}" + (f" and cameras {', '.join(cameras)}" if cameras else "")
            + f", {start.action_dim} actions")
