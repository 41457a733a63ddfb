import pytest

from tests import samples
from wire.errors import WireError
from wire.keys import EpisodeKey, Keys


def test_episode_keys_round_trip():
    keys, eid = Keys("lab-a"), samples.episode_id(3)
    assert keys.episode_start("actor-1", eid) == f"flywheel/lab-a/episodes/actor-1/{eid}/start"
    assert keys.episode_steps("actor-1", eid, 12) == f"flywheel/lab-a/episodes/actor-1/{eid}/steps/12"
    assert keys.parse_episode_key(keys.episode_steps("actor-1", eid, 12)) == EpisodeKey("actor-1", eid, "steps", 12)
    assert keys.parse_episode_key(keys.episode_end("actor-1", eid)) == EpisodeKey("actor-1", eid, "end")
    assert keys.all_episodes() == "flywheel/lab-a/episodes/**"


def test_every_key_is_namespaced():
    a, b = Keys("a"), Keys("b")
    eid = samples.episode_id()
    builders = [
        lambda k: k.episode_start("x", eid), lambda k: k.ack("x", eid), lambda k: k.acks_for("x"),
        lambda k: k.policy("p"), lambda k: k.nes_query(), lambda k: k.alive("actor", "x"),
        lambda k: k.errors("storage", "s0"), lambda k: k.all_policies(), lambda k: k.all_alive(),
    ]
    for build in builders:
        assert build(a).startswith("flywheel/a/") and build(b).startswith("flywheel/b/")
        assert build(a) != build(b)


@pytest.mark.parametrize("bad", ["", "*", "**", "a/b", "$*", "a b", "x" * 65, "a?b", "a#b"])
def test_segments_cannot_smuggle_wildcards_or_slashes(bad):
    keys = Keys("lab")
    with pytest.raises(WireError):
        keys.episode_start(bad, samples.episode_id())
    with pytest.raises(WireError):
        keys.policy(bad)
    with pytest.raises(WireError):
        keys.alive("actor", bad)


@pytest.mark.parametrize("bad", ["", "Upper", "-lead", "a/b", "a*", "x" * 64])
def test_namespace_validated(bad):
    with pytest.raises(WireError) as info:
        Keys(bad)
    assert info.value.field == "namespace"


def test_bad_episode_id_and_batch_index():
    keys = Keys("lab")
    with pytest.raises(WireError):
        keys.episode_start("a", "ABC")
    with pytest.raises(WireError):
        keys.episode_steps("a", samples.episode_id(), -1)
    with pytest.raises(WireError):
        keys.episode_steps("a", samples.episode_id(), True)


@pytest.mark.parametrize(
    "key",
    [
        "flywheel/other/episodes/a/00000000000000000000000000000001/start",  # other namespace
        "flywheel/lab/episodes/a/00000000000000000000000000000001",
        "flywheel/lab/episodes/a/00000000000000000000000000000001/steps",
        "flywheel/lab/episodes/a/00000000000000000000000000000001/start/3",
        "flywheel/lab/episodes/a/00000000000000000000000000000001/steps/x",
        "flywheel/lab/episodes/a/00000000000000000000000000000001/middle",
        "flywheel/lab/episodes/a/NOTHEX/start",
        "flywheel/lab/acks/a/00000000000000000000000000000001",
    ],
)
def test_parse_rejects_foreign_keys(key):
    with pytest.raises(WireError):
        Keys("lab").parse_episode_key(key)


def test_role_segment_is_lowercase_word():
    with pytest.raises(WireError):
        Keys("lab").alive("Actor", "x")
