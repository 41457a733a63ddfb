"""`flywheel bench encoder` (issue 17, item 6): the encoder's forward passes, then the actor's env steps/s with the
encoder in the loop against without, in the same run, as the last line's JSON. Real MuJoCo rendering, tiny sizes."""

from __future__ import annotations

import json

import pytest

from deploy import cli

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # the bench sets torch's threads; put back after each test

TINY = ["--image-size", "16", "--channels", "4,8", "--feature-dim", "8", "--batch", "4", "--seconds", "0.2",
        "--hidden", "16,16"]


def _last_json(capsys) -> tuple[dict, list[str]]:
    lines = capsys.readouterr().out.strip().splitlines()
    return json.loads(lines[-1]), lines


def test_pve_bench_encoder_measures_the_actor_loop_with_and_without_the_encoder(capsys):
    assert cli.main(["bench", "encoder", *TINY, "--actor-seconds", "1"]) == 0
    result, lines = _last_json(capsys)
    actor = result["actor"]
    assert actor["task"] == "reach" and actor["cameras"] == ["front_left", "wrist"] and actor["hidden"] == [16, 16]
    assert all(n > 0 for n in actor["steps"]) and actor["rounds"] == 4
    # the printed rates are rounded to 0.1 step/s, the ratio to 0.001 of the unrounded ones
    assert actor["ratio"] == pytest.approx(actor["encoder_steps_per_s"] / actor["state_steps_per_s"], abs=0.01)
    assert actor["encoder_ms_per_step"] == pytest.approx(1000 / actor["encoder_steps_per_s"], rel=0.01)
    # both loops render the two cameras; without them the cage steps several times faster (measured ~5x)
    assert actor["no_render_steps_per_s"] > 1.5 * actor["state_steps_per_s"]
    assert any(line.startswith("actor on reach") and "ratio" in line for line in lines[:-1])


def test_pve_bench_encoder_without_the_actor_loops(capsys):
    assert cli.main(["bench", "encoder", *TINY, "--actor-seconds", "0"]) == 0
    result, lines = _last_json(capsys)
    assert "actor" not in result and result["batch1_frames_per_s"] > 0 and len(lines) == 2
