"""`flywheel rerun-screenshot RUN.rrd`: the Rerun web viewer showing a recording, shot in headless Chromium.

`rerun RUN.rrd --web-viewer --bind 127.0.0.1` serves the file and the viewer on loopback; Playwright
drives Debian's Chromium (`/usr/bin/chromium`, never `playwright install`) with WebGL on SwiftShader,
the software rasteriser, since these machines have no GPU. The viewer is left `--wait-s` seconds to
load and draw before the picture is taken (the web viewer gives no "drawn" event to wait on).
"""

from __future__ import annotations

import argparse
import logging
import os
import shutil
import subprocess
import tempfile
import time
import urllib.parse
from pathlib import Path

from wire.bus import free_port
from deploy.rerun_hub import START_TIMEOUT_S, _wait_listening, rerun_binary, rerun_env

log = logging.getLogger(__name__)

CHROMIUM = "/usr/bin/chromium"
SOFTWARE_WEBGL = ["--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist"]


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("rerun-screenshot", help="screenshot of the Rerun web viewer showing an .rrd "
                                                       "(headless Chromium)")
    p.add_argument("rrd", help="the recording, e.g. data/run.rrd")
    p.add_argument("--out", default="docs/images/rerun_web_viewer.png")
    p.add_argument("--width", type=int, default=1600)
    p.add_argument("--height", type=int, default=1000)
    p.add_argument("--wait-s", type=float, default=40.0, help="time for the viewer to load and draw (default 40)")
    p.add_argument("--blueprint", metavar="RBL", help="lay the views out by this .rbl instead of the one in the .rrd")
    p.set_defaults(func=main)


def screenshot(rrd: Path, out: Path, *, width: int, height: int, wait_s: float, blueprint: Path | None = None) -> Path:
    from playwright.sync_api import sync_playwright

    chromium = CHROMIUM if os.path.exists(CHROMIUM) else shutil.which("chromium")
    if chromium is None:
        raise FileNotFoundError("no Chromium: apt-get install -y chromium")
    web_port, grpc_port = free_port(), free_port()
    config_dir = tempfile.TemporaryDirectory(prefix="flywheel-rerun-")
    sources = [str(rrd)] + ([str(blueprint)] if blueprint else [])
    viewer = subprocess.Popen([rerun_binary(), *sources, "--web-viewer", "--bind", "127.0.0.1", "--web-viewer-port",
                               str(web_port), "--port", str(grpc_port)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              env={**rerun_env(Path(config_dir.name)), "BROWSER": "true"})  # no browser of its own
    try:
        _wait_listening(web_port, viewer, START_TIMEOUT_S)
        source = urllib.parse.quote(f"rerun+http://127.0.0.1:{grpc_port}/proxy", safe="")
        url = f"http://127.0.0.1:{web_port}/?url={source}&renderer=webgl"
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=chromium, args=SOFTWARE_WEBGL)
            try:
                page = browser.new_page(viewport={"width": width, "height": height})
                page.goto(url)
                time.sleep(wait_s)  # nothing to wait on: the viewer draws into a canvas with no ready signal
                out.parent.mkdir(parents=True, exist_ok=True)
                page.screenshot(path=str(out), timeout=120_000)
            finally:
                browser.close()
    finally:
        viewer.terminate()
        viewer.wait(timeout=10)
        config_dir.cleanup()
    return out


def main(args: argparse.Namespace) -> int:
    out = screenshot(Path(args.rrd), Path(args.out), width=args.width, height=args.height, wait_s=args.wait_s,
                     blueprint=Path(args.blueprint) if args.blueprint else None)
    print(f"saved {out}")
    return 0
