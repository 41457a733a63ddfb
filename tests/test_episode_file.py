"""The MCAP layout: written atomically, read back bit for bit, readable by the stock mcap reader."""

from __future__ import annotations

import numpy as np
import pytest
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from mcap.reader import make_reader

from tests import samples
from wire.episode_file import EpisodeFileWriter, concat_batches, read_episode_file, write_episode_file
from wire.errors import WireError


def _episode(n_batches: int = 3, n: int = 4):
    eid = samples.episode_id(9)
    batches = [samples.batch(eid=eid, first_step=i * n, n=n, last=i == n_batches - 1) for i in range(n_batches)]
    end = samples.end(eid=eid, num_steps=n * n_batches, num_batches=n_batches)
    return samples.start(eid=eid), batches, end


def test_round_trip_bit_for_bit(tmp_path):
    start, batches, end = _episode()
    path = write_episode_file(tmp_path / "ep.mcap", start, batches, end)
    data = read_episode_file(path)
    assert data.start == start and data.end == end
    assert data.steps == concat_batches(batches)
    assert not list(tmp_path.glob("*.tmp"))


def test_stock_reader_sees_foxglove_images_and_metadata(tmp_path):
    start, batches, end = _episode()
    path = write_episode_file(tmp_path / "ep.mcap", start, batches, end)
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {c.topic: c for c in summary.channels.values()}
        assert summary.statistics.message_count == 12 * len(topics)
        assert summary.schemas[topics["/camera/wrist"].schema_id].name == "foxglove.RawImage"
        images = [RawImage.FromString(m.data) for _, c, m in reader.iter_messages(topics=["/camera/wrist"])]
        assert {m.name for m in reader.iter_metadata()} == {"flywheel.episode_start", "flywheel.episode_end"}
    assert len(images) == 12 and images[0].encoding == "rgb8" and (images[0].height, images[0].width) == (6, 4)
    first = concat_batches(batches).observations["wrist"][0]
    assert np.frombuffer(images[0].data, np.uint8).reshape(6, 4, 3).tobytes() == first.tobytes()
    assert set(topics) >= {"/camera/front_left", "/obs/proprio", "/obs/privileged", "/action", "/reward", "/step_type"}


def test_unfinished_file_is_never_visible(tmp_path):
    start, batches, _ = _episode()
    writer = EpisodeFileWriter(tmp_path / "ep.mcap", start)
    writer.add_batch(batches[0])
    assert not (tmp_path / "ep.mcap").exists()  # only the .tmp exists until finish()
    writer.abort()
    assert list(tmp_path.iterdir()) == []


def test_writer_rejects_gaps_mismatches_and_wrong_count(tmp_path):
    start, batches, end = _episode()
    writer = EpisodeFileWriter(tmp_path / "a.mcap", start)
    with pytest.raises(WireError, match="expected step 0"):
        writer.add_batch(batches[1])
    writer.add_batch(batches[0])
    with pytest.raises(WireError) as info:
        writer.finish(end)
    assert info.value.field == "num_steps"
    writer.abort()
    with pytest.raises(WireError):
        write_episode_file(tmp_path / "b.mcap", start, [samples.batch(eid=samples.episode_id(1))], end)
    assert list(tmp_path.iterdir()) == []


def test_reader_refuses_a_foreign_mcap(tmp_path):
    from mcap.writer import Writer

    path = tmp_path / "other.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        w.finish()
    with pytest.raises(WireError, match="not a flywheel episode"):
        read_episode_file(path)
