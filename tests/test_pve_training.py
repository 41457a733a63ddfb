"""The pre-trained vision encoder trained end to end on labelled episodes the real cage recorded into a
real store (in-process storage, a real actor over Zenoh), through `flywheel encoder train`; its
refusals; and the whole path as separate processes (slow)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from deploy import cli
from learner.pve.training import load_encoder
from storage_service.client import NesReader
from tests.cluster import Cluster, wait_for
from tests.inprocess import running_storage
from tests.test_nes_processes import wait_exit

TINY_ARGS = ["--image-size", "16", "--channels", "8,16", "--feature-dim", "8", "--batch-size", "16",
             "--eval-every", "50"]


@pytest.fixture(scope="module")
def labelled_store(tmp_path_factory):
    """A store holding 5 labelled expert reach episodes (actor `lab`, front_left + wrist) and one without
    labels (actor `plain`)."""
    from actors.config import ActorConfig
    from actors.service import ActorService
    from wire.bus import free_port
    import threading

    root = tmp_path_factory.mktemp("pve")
    with running_storage(root / "nes", free_port(), "pve") as running:
        for actor_id, episodes, labels in (("lab", 5, True), ("plain", 1, False)):
            actor = ActorService(ActorConfig(bus=running.client_bus, actor_id=actor_id, task="reach", policy="expert",
                                             episodes=episodes, seed=100 if labels else 7,
                                             cameras=("front_left", "wrist"), labels=labels,
                                             spool_dir=root / "spool", drain_timeout_s=30), running.session)
            try:
                assert actor.run(threading.Event()) == 0
            finally:
                actor.close()
    return root / "nes"


def _train(store, out, *extra: str) -> int:
    return cli.main(["encoder", "train", "--data-dir", str(store), "--out", str(out), *TINY_ARGS, *extra])


def test_pve_training_on_real_labelled_episodes_lowers_the_loss_and_saves_a_version(labelled_store, tmp_path, capsys):
    where = "actor_id = 'lab' AND task = 'reach'"
    assert _train(labelled_store, tmp_path / "enc", "--where", where, "--steps", "150", "--json") == 0
    out = capsys.readouterr().out
    summary = json.loads(out.strip().splitlines()[-1])
    version = tmp_path / "enc" / "v1"
    assert summary["out"] == str(version) and summary["episodes"] == 5
    doc = json.loads((version / "encoder.json").read_text())
    assert doc["selection"]["episodes"] == 5 and where in doc["selection"]["sql"]
    assert len(doc["selection"]["train_episode_ids"]) == 4 and len(doc["selection"]["val_episode_ids"]) == 1
    train = doc["losses"]["train"]
    assert len(train) == 150 and set(train[0]) == {"step", "total", "regression", "auto_encoding", "depth", "segmentation"}
    first = np.mean([r["total"] for r in train[:20]])
    last = np.mean([r["total"] for r in train[-20:]])
    assert last < 0.7 * first, (first, last)
    for name in ("segmentation", "depth"):  # the image objectives learn too, not only the regression
        assert np.mean([r[name] for r in train[-20:]]) < 0.8 * np.mean([r[name] for r in train[:20]]), name
    assert doc["config"]["regression_dim"] == 60 and doc["regression"]["dims"]
    assert "encoder: step 150/150" in out and "regression RMSE" in out
    for png in ("loss.png", "predictions.png"):
        assert (version / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    # loads back, twice alike, and encodes the store's own frames to the agent's image state
    model, again = load_encoder(version), load_encoder(version / "encoder.safetensors")
    with NesReader(labelled_store) as nes:
        stored = next(iter(nes.episodes("SELECT episode_id FROM episodes WHERE actor_id = 'lab' LIMIT 1")))
        obs = stored.data().steps.observations
    with torch.no_grad():
        features = model.image_state({c: obs[c][:4] for c in ("front_left", "wrist")})
        assert features.shape == (4, 16) and torch.isfinite(features).all()
        assert torch.equal(features, again.image_state({c: obs[c][:4] for c in ("front_left", "wrist")}))

    assert _train(labelled_store, tmp_path / "enc", "--where", where, "--steps", "2") == 0  # the next version
    assert (tmp_path / "enc" / "v2" / "encoder.safetensors").exists()


@pytest.mark.parametrize("args, message", [
    (["--where", "actor_id = 'plain'"], "has no front_left_depth"),
    (["--where", "task = 'lift_green'"], "no complete episodes in the store"),
    (["--where", "1 = 1; DROP TABLE episodes"], "--where"),
    (["--where", "actor_id = 'lab'", "--cameras", "back_left"], "has no back_left"),
    (["--where", "actor_id = 'lab'", "--image-size", "18"], "bad settings: image_size 18"),
    (["--where", "actor_id = 'lab'", "--lambda-rgb", "-1"], "bad settings: lambda_rgb"),
])
def test_pve_train_refuses_in_one_line(labelled_store, tmp_path, capsys, args, message):
    assert _train(labelled_store, tmp_path / "enc", "--steps", "1", *args) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("flywheel encoder: ") and message in err and "\n" not in err, err
    assert not (tmp_path / "enc" / "v1").exists()


def test_pve_train_names_the_labels_flag_for_unlabelled_episodes(labelled_store, tmp_path, capsys):
    assert _train(labelled_store, tmp_path, "--where", "actor_id = 'plain'", "--steps", "1") == 2
    assert "--labels" in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_pve_encoder_trains_from_a_running_storage_fed_by_a_labelled_actor_process(tmp_path):
    c = Cluster(tmp_path)
    try:
        c.storage()
        wait_for(c.storage_status, 60, "storage to answer")
        actor = c.actor("a0", 4, "--labels", task="reach", policy="expert", cameras="front_left,wrist")
        assert wait_exit(actor, 300, c, "a0") == 0
        run = c.run_cli("encoder", "train", "--where", "task = 'reach'", "--steps", "60", "--out", str(tmp_path / "enc"),
                        *TINY_ARGS, "--json", timeout_s=300)
        assert run.returncode == 0, run.stderr[-3000:]
        summary = json.loads(run.stdout.strip().splitlines()[-1])
        assert summary["episodes"] == 4 and summary["last_20_mean_total"] < summary["first_20_mean_total"]
        doc = json.loads((tmp_path / "enc" / "v1" / "encoder.json").read_text())
        assert doc["selection"]["source"] == "storage" and doc["selection"]["episodes"] == 4
        assert load_encoder(tmp_path / "enc" / "v1").config.cameras == ("front_left", "wrist")
    finally:
        c.stop_all()
