"""docs/PROTOCOL.md against the code, wherever a statement of it can be checked mechanically: the message
kinds and their header field order, the header JSON's form and padding, the default namespace, Zenoh's
wait_before_close value, the steps/<n> number, the latest-weights query's empty reply, the error code
storage sends, the weights metadata formats, and the two config schemas of PolicyWeights."""

from __future__ import annotations

import dataclasses
import inspect
import json
import re
import struct
from pathlib import Path

import pytest

from tests import samples
from wire import codec
from wire.bus import BusConfig, reply_latest
from wire.errors import WireError
from wire.keys import Keys

DOC = (Path(__file__).resolve().parents[1] / "docs" / "PROTOCOL.md").read_text()
FLAT = " ".join(DOC.split())  # statements wrap across lines
SAMPLES = {"EpisodeStart": samples.start, "StepBatch": samples.batch, "EpisodeEnd": samples.end, "Ack": samples.ack,
           "PolicyWeights": samples.weights, "Error": samples.error, "RewardSketch": samples.sketch,
           "RewardModelRecord": samples.reward_model, "RewardAnnotation": samples.annotation,
           "TrainingBatch": samples.training_batch}


def header_of(data: bytes) -> bytes:
    (header_len,) = struct.unpack_from("<I", data, 8)
    return data[20:20 + header_len]


def section(title_pattern: str) -> str:
    """The text from a heading matching `title_pattern` to the next heading."""
    m = re.search(rf"^#+ {title_pattern}.*?$(.*?)(?=^#+ )", DOC, re.M | re.S)
    assert m, f"no section {title_pattern!r} in PROTOCOL.md"
    return m.group(1)


def table_after(marker: str) -> list[list[str]]:
    """The cells of the first markdown table after `marker` (header and rule rows left out)."""
    rest = DOC[DOC.index(marker):]
    lines = rest[rest.index("\n|"):].strip().splitlines()
    rows = []
    for line in lines[2:]:
        if not line.startswith("|"):
            break
        rows.append([c.strip() for c in line.strip().strip("|").split("|")])
    return rows


def test_every_message_kind_is_documented_and_every_documented_one_exists():
    documented = {name: int(kind) for name, kind in re.findall(r"^### (\w+) \(kind (\d+)\)", DOC, re.M)}
    assert documented == {cls.__name__: int(kind) for cls, kind in codec.KIND_OF.items()}
    kinds_row = next(line for line in DOC.splitlines() if line.startswith("| 5 | 1 | kind |"))
    assert dict((n, int(k)) for k, n in re.findall(r"(\d+) (\w+)", kinds_row.split("|")[4])) == documented


@pytest.mark.parametrize("name", sorted(SAMPLES))
def test_header_order_lines_are_the_encoders_field_order(name):
    line = re.search(rf"^### {name} \(kind \d+\).*?^Header order: (.*?)\.$", DOC, re.M | re.S).group(1)
    documented = re.findall(r"`(\w+)`", line)
    header = json.loads(header_of(codec.encode(SAMPLES[name]())))
    assert list(header) == ["fields", "buffers"]
    assert list(header["fields"]) == documented
    cls = type(SAMPLES[name]())
    buffers = {d["name"] for d in header["buffers"]}
    carried = {f.name for f in dataclasses.fields(cls)} - set(documented)
    # every other field travels as a buffer the section names (observations as obs/<stream>)
    text = section(rf"{name} \(kind")
    for field in carried:
        assert re.search(r"obs/" if field == "observations" else rf"\b{field}\b", text), f"{name}.{field} undocumented"
    for b in buffers:
        assert re.search(r"obs/" if b.startswith("obs/") else rf"\b{b}\b", text), f"{name} buffer {b} undocumented"


def test_documented_table_rows_name_real_fields():
    for name, make in SAMPLES.items():
        text = section(rf"{name} \(kind").split("Two payloads travel")[0]  # PolicyWeights' configs: tested below
        names = {f.name for f in dataclasses.fields(type(make()))} | {"obs/`<stream>`"}
        for table in re.findall(r"^\| (?:field|buffer) \|.*?\n(?:\|.*\n)+", text, re.M):
            rows = re.findall(r"^\| ([^|]+) \|", table, re.M)[2:]  # past the header and rule rows
            cells = [cell.strip() for row in rows for cell in row.split(",")]
            assert cells and set(cells) <= names, f"{name}: the table names {sorted(set(cells) - names)}"


def test_header_json_is_compact_ascii_and_messages_without_buffers_are_padded():
    end = codec.encode(samples.end())
    header = header_of(end)
    assert header == json.dumps(json.loads(header), separators=(",", ":")).encode()
    assert len(end) % 8 == 0 and len(end) == 20 + len(header) + (-(20 + len(header))) % 8
    assert not json.loads(header)["buffers"]
    start = codec.encode(samples.start(task="reach", env_config_json=json.dumps({"note": "é"}, ensure_ascii=False)))
    assert header_of(start).isascii()
    # one padding byte more, or fewer (total_len adjusted), is refused
    with pytest.raises(WireError):
        longer = bytearray(end + b"\0" * 8)
        struct.pack_into("<Q", longer, 12, len(longer))
        codec.decode(bytes(longer))
    assert "a message without buffers is 20 + header_len rounded up to a multiple of 8 bytes" in FLAT


def test_the_worked_ack_example():
    ack = codec.encode(samples.ack(eid="0123456789abcdef" * 2, stored_time_ns=1_700_000_000_000_000_000))
    assert len(ack) == 160 and struct.unpack_from("<I", ack, 8)[0] == 140
    assert "46 4c 59 57 01 04 00 00 8c 00 00 00 a0 00 00 00" in DOC and ack[:16].hex(" ") == \
        "46 4c 59 57 01 04 00 00 8c 00 00 00 a0 00 00 00"


def test_default_namespace_and_wait_before_close():
    assert "**default namespace is `default`**" in FLAT
    assert Keys().namespace == BusConfig(connect=("tcp/127.0.0.1:7447",)).namespace == "default"
    bus = BusConfig(connect=("tcp/127.0.0.1:7447",))
    micros = bus.block_timeout_ms * 1000
    assert f"the value written into the Zenoh configuration is `{micros}`" in FLAT
    config = bus.to_zenoh()
    assert json.loads(config.get_json("transport/link/tx/queue/congestion_control/block/wait_before_close")) == micros


@pytest.mark.parametrize("text", ["²", "٣", "+1", "-1", " 1", "1\n", "10000000", "", "0x1"])
def test_a_batch_number_is_ascii_decimal_only(text):
    keys = Keys("t")
    with pytest.raises(WireError, match="batch"):  # "²" once raised ValueError, which storage's ingest loop did not catch
        keys.parse_episode_key(f"flywheel/t/episodes/a0/{samples.episode_id()}/steps/{text}")


def test_a_batch_number_as_documented():
    keys = Keys("t")
    eid = samples.episode_id()
    assert keys.parse_episode_key(f"flywheel/t/episodes/a0/{eid}/steps/007").batch_index == 7
    assert keys.parse_episode_key(f"flywheel/t/episodes/a0/{eid}/steps/9999999").batch_index == 9999999
    assert keys.episode_steps("a0", eid, 12).endswith("/steps/12")
    assert "1 to 7 digits (at most 9999999" in FLAT


def test_latest_weights_empty_reply_and_the_error_code():
    missing = inspect.signature(reply_latest).parameters["missing"].default.decode()
    assert f"one reply error whose payload is UTF-8 `{missing}`" in FLAT
    from storage_service.service import StorageService

    assert 'code="validation"' in inspect.getsource(StorageService._reject)
    assert "always with `code` `validation`" in FLAT


def test_weights_formats():
    pytest.importorskip("torch")
    from learner.d4pg.weights import FORMAT as POLICY_FORMAT
    from learner.online.networks import FORMAT as ONLINE_FORMAT

    assert f"`{POLICY_FORMAT}`" in DOC and f"`{ONLINE_FORMAT}`" in DOC


def test_agent_config_schema_table_is_every_field_with_its_default():
    from learner.d4pg.config import AgentConfig

    rows = table_after("**AgentConfig** (the batch-RL policy's `config`)")
    documented = {r[0].strip("`"): r for r in rows}
    defaults = AgentConfig().to_json_dict()
    assert set(documented) == set(defaults)
    for name, row in documented.items():
        assert json.loads(row[2].strip("`")) == defaults[name], f"{name}: documented default {row[2]}"
        kind = {bool: "bool", int: "int", float: "number", str: "string"}.get(type(defaults[name]), None)
        assert kind is None or row[1] == kind, f"{name}: documented as {row[1]}, is {kind}"


def test_default_learner_tensors_table():
    pytest.importorskip("torch")
    from learner.d4pg.config import AgentConfig
    from learner.d4pg.weights import policy_spec

    rows = table_after("exactly these 12, all `F32`")
    documented = {}
    for r in rows:
        for name, shape in ((r[0], r[1]), (r[2], r[3])):
            documented[name.strip("`")] = tuple(json.loads(shape))
    spec = policy_spec(AgentConfig(recurrent=False))
    assert documented == {k: tuple(shape) for k, (shape, _) in spec.items()}
    assert {dtype for _, dtype in spec.values()} == {"F32"}


def test_online_actor_config_schema_table():
    pytest.importorskip("torch")
    from learner.online.networks import OnlineActorConfig, StateFeatures

    rows = table_after("**OnlineActorConfig** (the online actor's `config`)")
    assert {r[0].strip("`") for r in rows} == {f.name for f in dataclasses.fields(OnlineActorConfig)}
    features = next(r for r in rows if r[0] == "`features`")[2]
    assert set(re.findall(r'"(\w+)"', features)) == {f.name for f in dataclasses.fields(StateFeatures)}


def test_several_storages_keys_as_documented():
    text = " ".join(section(r"2\.3 Several storage services").split())
    keys = Keys("ns")
    assert "`flywheel/<ns>/episodes/P/**`" in text
    assert keys.episodes_of("robot2-$*") == "flywheel/ns/episodes/robot2-$*/**"
    assert "the default `*` subscribes to `flywheel/<ns>/episodes/**`" in text
    assert keys.episodes_of("*") == keys.all_episodes() == "flywheel/ns/episodes/**"
    assert "`flywheel/<ns>/alive/storage/<storage-id>`" in text
    assert keys.alive("storage", "s1") == "flywheel/ns/alive/storage/s1"
