"""The run's Rerun hub: one `rerun` process that every Flywheel process streams into (docs/RERUN.md).

    hub = start_hub(data_dir, viewer=False, web=False)
    child_env = {**os.environ, **hub.env}      # FLYWHEEL_RERUN_URL, FLYWHEEL_RERUN_RECORDING_ID
    ...                                        # start and stop the services with child_env
    hub.stop()                                 # after they have exited: <data_dir>/run.rrd is complete

The hub is the `rerun` CLI that rerun-sdk ships, run as `rerun --serve-grpc --save <data_dir>/run.rrd
--bind 127.0.0.1`: a gRPC proxy on loopback that writes everything it receives to the `.rrd` as it
comes and keeps it in memory for viewers that connect later. `viewer=True` also opens the native
viewer connected to it (needs a display); `web=True` serves the web viewer on loopback for a browser
(`hub.web_url`). Nothing binds anything but 127.0.0.1. `stop()` interrupts the hub (the CLI has no
other way to end `--save`) and rewrites the file compacted and with its footer (`rerun rrd optimize`):
a seventh of the size, loaded at once by viewers and readers.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import signal
import socket
import subprocess
import time
import urllib.parse
import uuid
from dataclasses import dataclass, field
from pathlib import Path

from deploy.supervisor import die_with_parent
from wire.bus import free_port
from wire.telemetry import RECORDING_ID_ENV, URL_ENV, Telemetry, blueprint

log = logging.getLogger(__name__)

START_TIMEOUT_S = 15.0
STOP_TIMEOUT_S = 10.0
SETTLE_S = 0.5
"""After its last client has gone, the hub is left this long to write what it still holds."""


def rerun_binary() -> str:
    """The `rerun` executable itself (not the Python wrapper in .venv/bin, which does not pass signals on)."""
    override = os.environ.get("RERUN_CLI_PATH")
    if override:
        return override
    try:
        import rerun_cli

        path = Path(rerun_cli.__file__).parent / "rerun"
        if path.exists():
            return str(path)
    except ImportError:
        pass
    found = shutil.which("rerun")
    if found is None:
        raise FileNotFoundError("no rerun executable: pip install rerun-sdk")
    return found


def rerun_env(config_dir: Path) -> dict[str, str]:
    """Environment for `rerun` processes: analytics off (its own config dir), nothing else changed."""
    analytics = config_dir / "rerun" / "analytics.json"
    if not analytics.exists():
        analytics.parent.mkdir(parents=True, exist_ok=True)
        analytics.write_text(json.dumps({"analytics_enabled": False, "analytics_id": uuid.uuid4().hex, "metadata": {}}))
    return {**os.environ, "XDG_CONFIG_HOME": str(config_dir)}


def _wait_listening(port: int, proc: subprocess.Popen, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"rerun exited with status {proc.returncode} before listening on {port}")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return
        except OSError:
            time.sleep(0.05)  # polling a port that is not open yet: nothing to wait on but time
    raise TimeoutError(f"rerun did not listen on 127.0.0.1:{port} within {timeout_s} s")


@dataclass
class RerunHub:
    """A running hub; `env` is what child processes need to log into it."""

    rrd_path: Path
    url: str
    recording_id: str
    grpc_port: int
    web_url: str | None = None
    procs: list[subprocess.Popen] = field(default_factory=list)
    """The saver first, then the viewers."""
    log_path: Path | None = None
    native_viewer: subprocess.Popen | None = None

    @property
    def env(self) -> dict[str, str]:
        return {URL_ENV: self.url, RECORDING_ID_ENV: self.recording_id}

    def telemetry(self, process_name: str = "hub") -> Telemetry:
        return Telemetry.connect(process_name, self.url, self.recording_id)

    def send_blueprint(self, actor_ids=(), cameras=("front_left", "back_left", "wrist"), tasks=("lift_green",)) -> None:
        """Lay the views out for these actors, cameras and reward tasks (resend when they change)."""
        t = self.telemetry()
        try:
            t.send_blueprint(blueprint(actor_ids, cameras, tasks))
        finally:
            t.close()

    def alive(self) -> bool:
        return bool(self.procs) and self.procs[0].poll() is None

    def stop(self, *, keep_viewer: bool = False) -> Path:
        """Stop viewers and hub; returns the finished `.rrd`. Call after the logging processes have exited.

        `keep_viewer`: leave a native viewer open (it holds what it has received) for the person to look on.
        """
        viewers = [p for p in self.procs[1:] if not (keep_viewer and p is self.native_viewer)]
        for proc in viewers:
            if proc.poll() is None:
                proc.terminate()
        time.sleep(SETTLE_S)  # the saver writes as messages arrive; this covers a last chunk in flight
        for proc in [self.procs[0], *viewers]:
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        self.procs = []
        if self.rrd_path.exists() and self.rrd_path.stat().st_size:
            self._finish_file()
        return self.rrd_path

    def _finish_file(self) -> None:
        """`rerun --save` ends at a signal without the footer (chunk index), and live logging leaves many
        small chunks (each costs a schema: ~3 KB a step measured, 86% of it overhead). `rerun rrd optimize`
        compacts them and writes the footer; the live file is kept if it fails."""
        optimized = self.rrd_path.with_suffix(".optimized.rrd")
        done = subprocess.run([rerun_binary(), "rrd", "optimize", str(self.rrd_path), "-o", str(optimized)],
                              capture_output=True, text=True, timeout=300,
                              env=rerun_env(self.rrd_path.parent / "rerun_config"))
        if done.returncode != 0 or not optimized.exists():
            log.warning("rerun rrd optimize failed (the .rrd stays as saved, without footer): %s", done.stderr[-500:])
            optimized.unlink(missing_ok=True)
            return
        os.replace(optimized, self.rrd_path)


def start_hub(data_dir: str | os.PathLike, *, viewer: bool = False, web: bool = False, port: int | None = None,
              web_port: int | None = None, recording_id: str | None = None, actor_ids=(),
              cameras=("front_left", "back_left", "wrist"), tasks=("lift_green",)) -> RerunHub:
    """Start the hub saving to `<data_dir>/run.rrd` (and the viewers asked for); send the blueprint.

    `port`/`web_port`: loopback ports (default: free ones). `actor_ids`, `cameras`, `tasks` shape the
    blueprint; `RerunHub.send_blueprint` sends a new one later.
    """
    data_dir = Path(data_dir)
    data_dir.mkdir(parents=True, exist_ok=True)
    logs = data_dir / "logs"
    logs.mkdir(exist_ok=True)
    env = rerun_env(data_dir / "rerun_config")
    port = port or free_port()
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    rrd_path = data_dir / "run.rrd"
    log_path = logs / "rerun.log"
    out = open(log_path, "ab")
    saver = subprocess.Popen([rerun_binary(), "--serve-grpc", "--save", str(rrd_path), "--bind", "127.0.0.1",
                              "--port", str(port)], stdout=out, stderr=subprocess.STDOUT, env=env,
                              preexec_fn=die_with_parent)
    hub = RerunHub(rrd_path=rrd_path, url=url, recording_id=recording_id or uuid.uuid4().hex, grpc_port=port,
                   procs=[saver], log_path=log_path)
    try:
        _wait_listening(port, saver, START_TIMEOUT_S)
        if web:
            web_port = web_port or free_port()
            viewer_grpc_port = free_port()  # the web viewer process hosts its own (loopback) gRPC endpoint too
            hub.procs.append(subprocess.Popen(
                [rerun_binary(), "--web-viewer", "--bind", "127.0.0.1", "--web-viewer-port", str(web_port),
                 "--port", str(viewer_grpc_port), url], stdout=out, stderr=subprocess.STDOUT, env=env,
                preexec_fn=die_with_parent))
            hub.web_url = f"http://127.0.0.1:{web_port}/?url={urllib.parse.quote(url, safe='')}"
            _wait_listening(web_port, hub.procs[-1], START_TIMEOUT_S)
        if viewer and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            log.warning("rerun hub: no display for the native viewer; connect one with `rerun --connect %s`", url)
        elif viewer:
            hub.native_viewer = subprocess.Popen(
                [rerun_binary(), "--bind", "127.0.0.1", "--port", str(free_port()), "--connect", url],
                stdout=out, stderr=subprocess.STDOUT, env=env)  # may outlive us (keep_viewer): no death signal
            hub.procs.append(hub.native_viewer)
        hub.send_blueprint(actor_ids, cameras, tasks)
    except BaseException:
        hub.stop()
        raise
    finally:
        out.close()  # the children hold their own descriptors
    log.info("rerun hub on %s saving to %s%s", url, rrd_path, f"; web viewer {hub.web_url}" if hub.web_url else "")
    return hub
