"""The actor's spool: finished episodes survive until acknowledged; cut-off ones become `aborted`."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest

from actors.spool import DONE, PART, Spool, read_frames
from tests import samples
from wire import codec
from wire.messages import EndReason, EpisodeEnd, EpisodeStart


def _spool_episode(spool: Spool, eid: str, n_batches: int = 3, end: bool = True) -> list[bytes]:
    frames = [spool.append(samples.start(eid=eid))]
    for i in range(n_batches):
        frames.append(spool.append(samples.batch(eid=eid, first_step=4 * i, n=4, last=end and i == n_batches - 1)))
    if end:
        frames.append(spool.append(samples.end(eid=eid, num_steps=4 * n_batches, num_batches=n_batches)))
    return frames


def test_finished_episode_waits_for_its_ack(tmp_path):
    spool = Spool(tmp_path)
    eid = samples.episode_id(1)
    frames = _spool_episode(spool, eid)
    assert spool.pending() == [eid] and spool.frames(eid) == frames
    assert Spool(tmp_path).pending() == [eid]  # a new process sees it too
    assert spool.acknowledge(eid) and spool.pending() == []
    assert not spool.acknowledge(eid)  # a second ack is harmless


def test_recover_seals_a_cut_off_episode_as_aborted(tmp_path):
    spool = Spool(tmp_path)
    eid = samples.episode_id(2)
    frames = _spool_episode(spool, eid, n_batches=2, end=False)
    spool.close()
    # a torn frame at the end, as a crash mid-append leaves
    with open(tmp_path / f"{eid}{PART}", "ab") as f:
        f.write(b"\xff\x00\x00\x00partial")
    recovered = Spool(tmp_path)
    assert recovered.recover() == [eid]
    out = recovered.frames(eid)
    assert out[:3] == frames  # the complete frames, byte for byte
    end = codec.decode(out[-1])
    assert isinstance(end, EpisodeEnd) and end.end_reason == EndReason.ABORTED
    assert end.num_steps == 8 and end.num_batches == 2
    assert not list(tmp_path.glob(f"*{PART}"))


def test_recover_drops_a_part_without_start(tmp_path):
    (tmp_path / f"{samples.episode_id(3)}{PART}").write_bytes(b"\x03\x00\x00\x00abc")
    spool = Spool(tmp_path)
    assert spool.recover() == [] and spool.pending() == []


def test_messages_of_other_episodes_are_refused(tmp_path):
    spool = Spool(tmp_path)
    with pytest.raises(RuntimeError):
        spool.append(samples.batch())
    spool.append(samples.start(eid=samples.episode_id(4)))
    with pytest.raises(RuntimeError):
        spool.append(samples.batch(eid=samples.episode_id(5)))


def test_sigkill_mid_episode_leaves_a_recoverable_part(tmp_path):
    """A real process appends an episode's first batches and is SIGKILLed before its end."""
    code = textwrap.dedent(f"""
        import os, signal
        from actors.spool import Spool
        from tests import samples
        spool = Spool({str(tmp_path)!r})  # the default, as actors run it
        eid = samples.episode_id(6)
        spool.append(samples.start(eid=eid))
        spool.append(samples.batch(eid=eid, first_step=0, n=4))
        spool.append(samples.batch(eid=eid, first_step=4, n=4))
        os.kill(os.getpid(), signal.SIGKILL)
    """)
    proc = subprocess.run([sys.executable, "-c", code], cwd=os.path.dirname(os.path.dirname(__file__)))
    assert proc.returncode == -9
    spool = Spool(tmp_path)
    assert spool.recover() == [samples.episode_id(6)]
    messages = [codec.decode(f) for f in spool.frames(samples.episode_id(6))]
    assert isinstance(messages[0], EpisodeStart) and len(messages) == 4
    assert messages[-1].end_reason == EndReason.ABORTED and messages[-1].num_steps == 8


def test_read_frames_stops_at_a_torn_length(tmp_path):
    path = tmp_path / f"x{DONE}"
    path.write_bytes(b"\x02\x00\x00\x00ab\x05\x00")
    assert list(read_frames(path)) == [b"ab"]
