"""The reward-sketch UI against a real storage service filled by real actors, over Zenoh on loopback:
its JSON API with urllib, then the page end to end in headless Chromium driven by Playwright."""

from __future__ import annotations

import gzip
import http.client
import json
import os
import shutil
import urllib.error
import urllib.parse
import urllib.request
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from reward_service import sketch_cli
from reward_service.sketch_ui import CAGE_TASKS, SketchApi, SketchServer, SketchUiConfig
from storage_service.client import NesReader
from tests.conftest import free_port
from tests.inprocess import running_storage
from wire.bus import BusConfig, open_session
from wire.keys import Keys
from wire.nes import NesClient

NAMESPACE = "sketchui"
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
PAD_PX = 8  # app.js: the strip's margin above value 1 and below value 0

pytestmark = pytest.mark.timeout(120)


@dataclass
class Store:
    data_dir: Path
    port: int
    random_ids: list[str]  # random_watcher episodes, oldest first
    scripted_id: str       # the scripted (expert) reach episode: a demonstration of reach

    def local(self) -> NesReader:
        return NesReader(self.data_dir)


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """A storage service thread holding 2 random_watcher reach episodes and then 1 scripted one, with a camera."""
    tmp = tmp_path_factory.mktemp("sketch_nes")
    port = free_port()
    with running_storage(tmp / "nes", port, NAMESPACE) as running:
        for actor_id, policy, episodes in (("a0", "random_watcher", 2), ("a1", "expert", 1)):
            running.deliver(actor_id, episodes, policy=policy, cameras=("front_left",))
        rows = running.metadata.query("SELECT episode_id, episode_type FROM episodes ORDER BY start_time_ns").rows
        assert [t for _, t in rows] == ["random_watcher", "random_watcher", "scripted"]
        yield Store(running.config.data_dir, port, [rows[0][0], rows[1][0]], rows[2][0])


@pytest.fixture(scope="module")
def ui(store):
    """The sketch server on a free port, in its own Zenoh session, as `flywheel sketch` runs it."""
    with open_session(BusConfig.loopback(store.port, listen=False, namespace=NAMESPACE)) as session:
        api = SketchApi(NesClient(session, Keys(NAMESPACE)), SketchUiConfig(port=0))
        with SketchServer(api) as server:
            yield server


def call(url: str, *, data: bytes | None = None, headers: dict | None = None, method: str | None = None):
    """(status, headers, body) of one request; error statuses are returned, not raised."""
    request = urllib.request.Request(url, data=data, headers=headers or {}, method=method)
    try:
        with urllib.request.urlopen(request, timeout=30) as resp:
            return resp.status, resp.headers, resp.read()
    except urllib.error.HTTPError as e:
        return e.code, e.headers, e.read()


def get_json(url: str):
    status, _, body = call(url)
    return status, json.loads(body)


def post_sketch(ui, payload, *, raw: bytes | None = None, content_type="application/json"):
    status, _, body = call(ui.url + "api/sketches", data=raw if raw is not None else json.dumps(payload).encode(),
                           headers={"Content-Type": content_type})
    return status, json.loads(body)


def episode_steps(store, episode_id: str) -> int:
    with store.local() as nes:
        return nes.metadata.get_episode(episode_id).num_steps


# ------------------------------------------------------------------------------------------ JSON API


def test_page_static_files_and_unknown_paths(ui):
    status, headers, body = call(ui.url)
    assert status == 200 and headers["Content-Type"].startswith("text/html") and b'id="sketch"' in body
    for name, kind in (("app.js", "text/javascript"), ("style.css", "text/css")):
        status, headers, body = call(ui.url + "static/" + name)
        assert status == 200 and headers["Content-Type"].startswith(kind) and body
    for path in ("static/../server.py", "static/%2e%2e/server.py", "nope", "api/nope", "api/episodes/x/y/z"):
        status, _, body = call(ui.url + path)
        assert status == 404 and "error" in json.loads(body), path
    assert ui.url.startswith("http://127.0.0.1:")


def test_tasks_and_default_queue_puts_demonstrations_first(ui, store):
    status, tasks = get_json(ui.url + "api/tasks")
    assert status == 200 and set(tasks["tasks"]) == set(CAGE_TASKS)  # reach is both in NES and a cage task
    status, queue = get_json(ui.url + "api/queue?task=reach")
    assert status == 200
    assert [e["episode_id"] for e in queue["episodes"]] == [store.scripted_id, *store.random_ids]
    first = queue["episodes"][0]
    assert first["episode_type"] == "scripted" and first["num_steps"] == episode_steps(store, store.scripted_id)
    # For another task the reach demonstration is just another episode: oldest first.
    status, queue = get_json(ui.url + "api/queue?task=stack_green_on_red&limit=2")
    assert status == 200 and [e["episode_id"] for e in queue["episodes"]] == store.random_ids


def test_custom_filters(ui, store):
    status, queue = get_json(ui.url + "api/queue?" + urllib.parse.urlencode(
        {"task": "reach", "filter": "episode_type = 'random_watcher' -- a trailing comment"}))
    assert status == 200 and [e["episode_id"] for e in queue["episodes"]] == store.random_ids
    full = f"SELECT episode_id FROM episodes WHERE episode_id IN ('{store.random_ids[1]}', '{store.scripted_id}') " \
           "ORDER BY start_time_ns DESC"
    status, queue = get_json(ui.url + "api/queue?" + urllib.parse.urlencode({"task": "reach", "filter": full}))
    assert status == 200 and [e["episode_id"] for e in queue["episodes"]] == [store.scripted_id, store.random_ids[1]]
    bad = {"no_such_column = 1": "no_such_column",
           "SELECT task FROM episodes": "episode_id column",
           "1); DELETE FROM episodes; --": "filter",
           "DELETE FROM episodes": "filter"}
    for sql, message in bad.items():
        status, reply = get_json(ui.url + "api/queue?" + urllib.parse.urlencode({"task": "reach", "filter": sql}))
        assert status == 400 and message in reply["error"], (sql, reply)
    for query in ("task=no%20spaces", "", "task=reach&limit=0", "task=reach&limit=x"):
        status, reply = get_json(ui.url + "api/queue?" + query)
        assert status == 400 and reply["error"], query
    with store.local() as nes:
        assert nes.metadata.count_episodes() == 3  # nothing was deleted


def test_episode_and_frames_equal_the_stored_episode(ui, store):
    with store.local() as nes:
        stored = {e.row.episode_id: e.data() for e in nes.episodes("SELECT episode_id FROM episodes")}
    for episode_id, data in stored.items():
        status, meta = get_json(ui.url + f"api/episodes/{episode_id}")
        assert status == 200 and meta["num_steps"] == data.steps.num_steps
        assert meta["cameras"] == [{"name": "front_left", "height": 80, "width": 128}]
        expected = data.steps.observations["front_left"]
        status, headers, body = call(ui.url + f"api/episodes/{episode_id}/frames?camera=front_left")
        assert status == 200 and headers["Content-Type"] == "application/octet-stream"
        assert tuple(map(int, headers["X-Frame-Shape"].split(","))) == expected.shape == (meta["num_steps"], 80, 128, 3)
        assert body == expected.tobytes()
    # Browsers ask for gzip: the same bytes come back compressed.
    status, headers, body = call(ui.url + f"api/episodes/{episode_id}/frames?camera=front_left",
                                 headers={"Accept-Encoding": "gzip, deflate"})
    assert headers["Content-Encoding"] == "gzip" and len(body) < expected.nbytes
    assert gzip.decompress(body) == expected.tobytes()
    for path, code in ((f"api/episodes/{episode_id}/frames?camera=wrist", 404),
                       (f"api/episodes/{episode_id}/frames", 404),
                       (f"api/episodes/{uuid.uuid4().hex}", 404),
                       (f"api/episodes/{uuid.uuid4().hex}/frames?camera=front_left", 404),
                       ("api/episodes/..%2F..%2Fetc%2Fpasswd", 400),
                       ("api/episodes/ABC/frames?camera=front_left", 400)):
        status, _, body = call(ui.url + path)
        assert status == code and json.loads(body)["error"], path


def test_submit_stores_sketches_and_counts_them(ui, store):
    episode_id = store.random_ids[0]
    steps = episode_steps(store, episode_id)
    values = np.linspace(0, 1, steps).round(4).tolist()
    sketch = {"episode_id": episode_id, "task": "lift_green", "annotator": "api_bob", "values": values,
              "sketch_id": uuid.uuid4().hex}
    status, reply = post_sketch(ui, sketch)
    assert status == 200 and reply["status"] == "stored" and reply["sketch_id"] == sketch["sketch_id"]
    status, reply = post_sketch(ui, sketch)  # a retry after a lost reply
    assert status == 200 and reply["status"] == "duplicate"
    status, reply = post_sketch(ui, {**sketch, "annotator": "api_carol", "sketch_id": None})  # a second person
    assert status == 200 and reply["status"] == "stored" and len(reply["sketch_id"]) == 32
    with store.local() as nes:
        rows = nes.metadata.sketches(episode_id)
    assert [(s.annotator, s.task) for s in rows] == [("api_bob", "lift_green"), ("api_carol", "lift_green")]
    np.testing.assert_allclose(rows[0].values, values, atol=1e-6)
    status, counts = get_json(ui.url + "api/counts")
    assert status == 200 and {"task": "lift_green", "sketches": 2, "episodes": 1} in counts["counts"]
    status, queue = get_json(ui.url + "api/queue?task=lift_green")  # sketched for lift_green: out of its queue
    assert status == 200 and episode_id not in [e["episode_id"] for e in queue["episodes"]]
    status, meta = get_json(ui.url + f"api/episodes/{episode_id}")
    assert [s["annotator"] for s in meta["sketches"]] == ["api_bob", "api_carol"]
    np.testing.assert_allclose(meta["sketches"][0]["values"], values, atol=1e-6)


def test_bad_submissions_get_4xx_and_the_server_lives_on(ui, store):
    episode_id = store.random_ids[1]
    steps = episode_steps(store, episode_id)
    good = {"episode_id": episode_id, "task": "lift_cloth", "annotator": "mallory", "values": [0.5] * steps}
    cases = [
        (None, b"{not json", 400, "not valid JSON"),
        (None, b"[" * 100_000, 400, "not valid JSON"),
        (None, b"\xff\xfe", 400, "not valid JSON"),
        ([1, 2], None, 400, "JSON object"),
        ({"episode_id": episode_id}, None, 400, "missing"),
        ({**good, "values": [0.5] * (steps - 1)}, None, 400, f"of {steps} steps"),
        ({**good, "values": [0.5] * (steps - 1) + [1.5]}, None, 400, f"values[{steps - 1}]"),
        ({**good, "values": [0.5] * (steps - 1) + ["x"]}, None, 400, "values"),
        ({**good, "values": []}, None, 400, "values"),
        (None, json.dumps({**good, "values": [float("nan")] * steps}).encode(), 400, "values[0]"),
        ({**good, "annotator": "no spaces"}, None, 400, "annotator"),
        ({**good, "task": ""}, None, 400, "task"),
        ({**good, "episode_id": "../etc"}, None, 400, "episode_id"),
        ({**good, "sketch_id": "short"}, None, 400, "sketch_id"),
        ({**good, "episode_id": uuid.uuid4().hex}, None, 404, "no episode"),
    ]
    for payload, raw, code, message in cases:
        status, reply = post_sketch(ui, payload, raw=raw)
        assert status == code and message in reply["error"], (payload, reply)
    status, reply = post_sketch(ui, good, content_type="text/plain")
    assert status == 415
    status, _, body = call(ui.url + "api/sketches", data=b"", method="PUT")
    assert status == 405
    connection = http.client.HTTPConnection("127.0.0.1", ui.port, timeout=30)
    connection.request("POST", "/api/sketches", body=b"{}",
                       headers={"Content-Type": "application/json", "Content-Length": str(1 << 30)})
    assert connection.getresponse().status == 413  # refused unread, without waiting for 1 GiB
    connection.close()
    status, _, body = call(ui.url + "api/tasks", headers={"Host": "evil.example:80"})  # DNS rebinding
    assert status == 403
    with store.local() as nes:
        assert [s.annotator for s in nes.metadata.sketches(episode_id)] == []
    status, reply = post_sketch(ui, good)
    assert status == 200 and reply["status"] == "stored"


def test_storage_unreachable_is_reported_not_fatal(store):
    with open_session(BusConfig.loopback(store.port, listen=False, namespace="nobody-home")) as session:
        api = SketchApi(NesClient(session, Keys("nobody-home"), timeout_s=0.5), SketchUiConfig(port=0))
        with SketchServer(api) as server:
            assert call(server.url)[0] == 200  # the page still loads and shows the error
            for path in ("api/tasks", "api/counts", "api/queue?task=reach", f"api/episodes/{store.scripted_id}"):
                status, reply = get_json(server.url + path)
                assert status == 503 and "storage unreachable" in reply["error"], path
            status, reply = post_sketch(server, {"episode_id": store.scripted_id, "task": "reach", "annotator": "x",
                                                 "values": [0.5]})
            assert status == 503


def test_cli_parses_and_configures():
    import argparse

    parser = argparse.ArgumentParser()
    sketch_cli.add_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["sketch", "--port", "0", "--task", "reach", "--annotator", "ann", "--filter",
                              "episode_type = 'agent'", "--namespace", "ns1", "--connect", "tcp/127.0.0.1:7999"])
    assert args.func is sketch_cli.main and (args.port, args.task, args.annotator) == (0, "reach", "ann")
    assert args.namespace == "ns1" and args.connect == ["tcp/127.0.0.1:7999"]
    with pytest.raises(ValueError, match="annotator"):
        SketchUiConfig(annotator="two words")


# ------------------------------------------------------------------------------------------ browser


@pytest.fixture(scope="module")
def browser():
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed (pip install '.[test]')")
    if not (os.path.exists(CHROMIUM) or shutil.which("chromium")):
        pytest.skip(f"no Chromium at {CHROMIUM}: apt-get install -y chromium (.ci/run does)")
    with sync_api.sync_playwright() as p:
        chromium = p.chromium.launch(executable_path=CHROMIUM if os.path.exists(CHROMIUM) else shutil.which("chromium"),
                                     args=CHROMIUM_ARGS)
        try:
            yield chromium
        finally:
            chromium.close()


def stroke(page, box, points, *, screenshot_after: int | None = None, screenshot: str | None = None):
    """Press, move through (fraction of width, value) points (few, far apart: a fast stroke), release."""
    def at(fx, v):
        return box["x"] + fx * box["width"], box["y"] + PAD_PX + (1 - v) * (box["height"] - 2 * PAD_PX)

    page.mouse.move(*at(*points[0]))
    page.mouse.down()
    for i, point in enumerate(points[1:], 1):
        page.mouse.move(*at(*point))
        if screenshot and i == screenshot_after:
            page.screenshot(path=screenshot, full_page=True)
    page.mouse.up()


def test_the_page_shows_an_unreachable_storage(store, browser):
    with open_session(BusConfig.loopback(store.port, listen=False, namespace="nobody-home")) as session:
        api = SketchApi(NesClient(session, Keys("nobody-home"), timeout_s=0.3), SketchUiConfig(port=0))
        with SketchServer(api) as server:
            page = browser.new_page()
            try:
                page.goto(server.url)
                page.wait_for_function("!document.getElementById('banner').hidden")
                assert "storage unreachable" in page.inner_text("#banner")
                assert page.locator("#task option").count() == len(CAGE_TASKS)  # still usable once NES is back
            finally:
                page.close()


def video_pixels(page) -> str:
    return page.evaluate("document.getElementById('video').toDataURL()")


def test_sketch_an_episode_in_the_browser(ui, store, browser):
    page = browser.new_page(viewport={"width": 1400, "height": 980})
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.set_default_timeout(15_000)
    try:
        page.goto(ui.url)
        page.wait_for_function("document.body.dataset.ready === '1'")
        assert "Enter" in page.inner_text(".keys") and "skip" in page.inner_text(".keys")
        page.select_option("#task", "reach")
        page.fill("#annotator", "e2e_alice")
        # The reach demonstration comes first in reach's queue and opens by itself.
        page.wait_for_function(f"document.body.dataset.episode === '{store.scripted_id}' && "
                               "document.body.dataset.framesReady === 'front_left'")
        steps = episode_steps(store, store.scripted_id)
        assert page.locator("#submit").is_disabled()
        box = page.locator("#sketch").bounding_box()

        # Scrubbing without the button: the frame follows the cursor.
        page.mouse.move(box["x"] + 2, box["y"] + box["height"] / 2)
        first = (page.get_attribute("#video", "data-step"), video_pixels(page))
        page.mouse.move(box["x"] + box["width"] - 2, box["y"] + box["height"] / 2)
        last = (page.get_attribute("#video", "data-step"), video_pixels(page))
        assert first[0] == "0" and last[0] == str(steps - 1) and first[1] != last[1]
        assert f"step {steps - 1} / {steps - 1}" in page.inner_text("#cursor")

        # A flat stroke, cleared with c; then a partial one: submit stays disabled while steps are missing.
        stroke(page, box, [(0.0, 0.5), (0.5, 0.5), (1.02, 0.5)])
        assert page.locator("#submit").is_enabled()
        page.keyboard.press("c")
        assert page.locator("#submit").is_disabled() and page.inner_text("#coverage").startswith("0 /")
        stroke(page, box, [(0.0, 0.5), (0.4, 0.5)])
        assert page.locator("#submit").is_disabled() and "incomplete" in page.get_attribute("#coverage", "class")
        # Redrawn over the flat part by a rising stroke from below 0 to above the success band: 9 samples
        # over the whole width (several steps apart), overshooting both edges.
        rising = [(0.0, 0.0)] + [(i / 8, 0.05 + 0.9 * i / 8) for i in range(1, 8)] + [(1.05, 1.1)]
        stroke(page, box, rising)
        assert page.inner_text("#coverage") == f"{steps} / {steps} steps drawn"
        assert page.locator("#submit").is_enabled()

        page.keyboard.press("Enter")
        page.wait_for_function(f"(document.body.dataset.lastSubmit || '') === 'stored {store.scripted_id}'")
        assert "stored" in page.inner_text("#status")
        page.wait_for_function(f"document.body.dataset.episode === '{store.random_ids[0]}' && "
                               "document.body.dataset.framesReady === 'front_left'")  # on to the next one
        page.wait_for_function("document.getElementById('counts').innerText.includes('reach')")

        with store.local() as nes:
            mine = [s for s in nes.metadata.sketches(store.scripted_id) if s.annotator == "e2e_alice"]
        assert len(mine) == 1 and mine[0].task == "reach"
        values = mine[0].values
        assert values.shape == (steps,) and values.dtype == np.float32
        assert values[0] <= 0.1 and values[-1] >= 0.95  # from the bottom into the success band
        assert np.all(np.diff(values) >= -1e-6)  # rising where it was drawn rising, flat stroke overwritten
        assert np.corrcoef(values, np.arange(steps))[0, 1] > 0.97

        # The next episode (101 steps) in one fast stroke of 5 samples, ~25 steps apart: up, then down.
        steps = episode_steps(store, store.random_ids[0])
        box = page.locator("#sketch").bounding_box()
        # FLYWHEEL_SKETCH_SCREENSHOT=docs/images/sketch_ui.png saves the page mid-stroke (docs/SKETCHING.md).
        stroke(page, box, [(0.0, 0.1), (0.25, 0.5), (0.5, 0.9), (0.62, 0.75), (0.75, 0.5), (1.05, 0.1)],
               screenshot=os.environ.get("FLYWHEEL_SKETCH_SCREENSHOT"), screenshot_after=3)
        assert page.inner_text("#coverage") == f"{steps} / {steps} steps drawn"
        page.keyboard.press("Enter")
        page.wait_for_function(f"(document.body.dataset.lastSubmit || '') === 'stored {store.random_ids[0]}'")
        with store.local() as nes:
            (values,) = [s.values for s in nes.metadata.sketches(store.random_ids[0]) if s.annotator == "e2e_alice"]
        peak = int(np.argmax(values))
        assert abs(peak - steps // 2) <= 3 and values[peak] > 0.85 and values[0] < 0.15 and values[-1] < 0.15
        assert np.all(np.diff(values[:peak + 1]) >= -1e-6) and np.all(np.diff(values[peak:]) <= 1e-6)

        # A bad filter is shown to the user, and the page keeps working.
        page.click("#advanced summary")
        page.fill("#filter", "no_such_column = 1")
        page.click("#apply-filter")
        page.wait_for_function("!document.getElementById('banner').hidden")
        assert "no_such_column" in page.inner_text("#banner")
        page.click("#reset-filter")
        page.wait_for_function("document.getElementById('banner').hidden && document.body.dataset.framesReady")
        assert errors == []
    finally:
        page.close()
