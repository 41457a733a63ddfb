"""TrainingBatch (kind 10): round trips through the codec, and every rule rejected by name."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests import samples
from wire import codec
from wire.errors import WireError
from wire.keys import Keys
from wire.messages import StepType, TrainingBatch

B, L, A = samples.TB_SHAPE
training_batch = samples.training_batch


def test_round_trip_is_bit_exact_and_zero_copy():
    msg = training_batch()
    buf = codec.encode(msg)
    assert codec.peek_kind(buf) == codec.Kind.TRAINING_BATCH == 10
    back = codec.decode(buf)
    assert isinstance(back, TrainingBatch) and back == msg
    assert back.episode_ids == msg.episode_ids and back.start_steps == (0, 5, 11)
    assert back.batch_size == B and back.sequence_length == L
    assert not back.reward.flags.writeable and not back.reward.flags.owndata  # a view of the buffer
    assert back.observations["front_left"].shape == (B, L, 8, 12, 3)


def test_header_carries_ids_as_json_lists():
    buf = codec.encode(training_batch())
    header_len = int.from_bytes(buf[8:12], "little")
    header = json.loads(buf[20 : 20 + header_len])
    assert header["fields"]["episode_ids"][1] == samples.episode_id(2)
    assert header["fields"]["start_steps"] == [0, 5, 11]
    assert [b["name"] for b in header["buffers"]][:5] == ["step_type", "reward", "discount", "action", "mask"]


def _bad(field_name: str, **changes) -> None:
    with pytest.raises(WireError) as e:
        training_batch(**changes)
    assert e.value.field.startswith(field_name), e.value


def _with(name: str, fn):
    arr = training_batch().__getattribute__(name).copy() if name != "observations" else None
    fn(arr)
    return {name: arr}


def test_rejections_name_the_field():
    good = training_batch()
    _bad("episode_ids", episode_ids=("nothex",) * B)
    _bad("episode_ids", episode_ids=())
    _bad("start_steps", start_steps=(0, 5))
    _bad("task_rows", task_rows=B + 1)
    _bad("reward", reward=good.reward.astype(np.float64))
    _bad("reward", reward=np.zeros((B, L + 1), np.float32))
    _bad("action", action=np.zeros((B, L), np.float32))
    _bad("observations.proprio", observations={"proprio": np.zeros((B, L - 1, 5), np.float32)})
    _bad("observations", observations={})
    nan = good.reward.copy()
    nan[0, 0] = np.nan
    _bad("reward", reward=nan)
    _bad("discount", **_with("discount", lambda a: a.__setitem__((0, 1), 1.5)))
    _bad("step_type", **_with("step_type", lambda a: a.__setitem__((0, 1), 3)))
    _bad("step_type", **_with("step_type", lambda a: a.__setitem__((1, 0), StepType.FIRST)))  # not episode step 0
    _bad("step_type", **_with("step_type", lambda a: a.__setitem__((0, 0), StepType.MID)))  # step 0 must be FIRST
    _bad("step_type", **_with("step_type", lambda a: a.__setitem__((0, 2), StepType.LAST)))  # LAST mid-row
    _bad("mask", **_with("mask", lambda a: a.__setitem__((0, 1), 0)))  # a hole in the real steps
    _bad("mask", **_with("mask", lambda a: a.__setitem__(1, 0)))  # a row with no real step
    _bad("mask", **_with("mask", lambda a: a.__setitem__((0, 0), 2)))
    _bad("step_type", **_with("mask", lambda a: a.__setitem__((0, 3), 0)))  # padding without an episode end
    _bad("mask", **_with("reward", lambda a: a.__setitem__((2, 3), 0.5)))  # padding must be zeros


def test_decode_rejects_forged_batches():
    buf = codec.encode(training_batch())
    header_len = int.from_bytes(buf[8:12], "little")
    header = json.loads(buf[20 : 20 + header_len])

    def forge(mutate) -> bytes:
        h = json.loads(json.dumps(header))
        mutate(h)
        return _reencode(buf, header_len, h)

    for mutate, name in (
        (lambda h: h["fields"].update(surprise=1), "surprise"),
        (lambda h: h["fields"].pop("task_rows"), "task_rows"),
        (lambda h: h["fields"].update(start_steps=[0, 5, "x"]), "start_steps"),
        (lambda h: h["fields"].update(episode_ids="abc"), "episode_ids"),
        (lambda h: h["buffers"][4].update(name="obs/mask2"), "mask"),
        (lambda h: h["buffers"][0].update(name="acted_by"), "step_type"),  # step_type missing
    ):
        with pytest.raises(WireError) as e:
            codec.decode(forge(mutate))
        assert name in e.value.field or name in str(e.value), (name, e.value)
    for cut in (10, 100, len(buf) - 8):
        with pytest.raises(WireError):
            codec.decode(buf[:cut])


def _reencode(buf: bytes, header_len: int, header: dict) -> bytes:
    """The same data section under a new header (offsets are relative to the data section)."""
    data_start = 20 + header_len + (-(20 + header_len)) % 8
    data = buf[data_start:]
    new_header = json.dumps(header, separators=(",", ":")).encode()
    start = 20 + len(new_header) + (-(20 + len(new_header))) % 8
    out = bytearray(start) + data
    codec.PREFIX.pack_into(out, 0, codec.MAGIC, codec.CODEC_VERSION, int(codec.Kind.TRAINING_BATCH), 0,
                           len(new_header), len(out))
    out[20 : 20 + len(new_header)] = new_header
    return bytes(out)


def test_bounded_fuzz_never_crashes():
    rng = np.random.default_rng(1)
    base = codec.encode(training_batch())
    outcomes = {"ok": 0, "rejected": 0}
    for _ in range(500):
        buf = bytearray(base)
        for _ in range(rng.integers(1, 4)):
            buf[int(rng.integers(0, min(len(buf), 600)))] = int(rng.integers(0, 256))
        try:
            codec.decode(bytes(buf))
            outcomes["ok"] += 1
        except WireError:
            outcomes["rejected"] += 1
    assert outcomes["rejected"] > 300


def test_batches_key():
    assert Keys("lab").nes_batches() == "flywheel/lab/nes/batches"
