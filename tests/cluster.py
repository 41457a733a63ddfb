"""Process-level test harness: real `flywheel` processes on loopback, and ways to look at them."""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path


from wire.bus import free_port
from wire.nes import storage_status

ROOT = Path(__file__).resolve().parents[1]
FLYWHEEL = [sys.executable, "-m", "deploy.cli"]


def wait_for(predicate, timeout_s: float, what: str, interval_s: float = 0.1):
    """Poll `predicate` until it returns something truthy or `timeout_s` passes (then fail naming `what`)."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(interval_s)


def sqlite_rows(path: Path, sql: str) -> list[tuple]:
    """Rows of `sql` on a store's SQLite file, read-only; [] while it or its schema does not exist yet."""
    if not path.exists():
        return []
    conn = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    try:
        return conn.execute(sql).fetchall()
    except sqlite3.OperationalError:
        return []  # schema not created yet, or busy
    finally:
        conn.close()


@dataclass
class Cluster:
    """One namespace, one storage port, a data dir; starts and kills processes."""

    tmp: Path
    namespace: str = "t"
    port: int = field(default_factory=free_port)
    db_url: str | None = None
    procs: list[subprocess.Popen] = field(default_factory=list)

    @property
    def data_dir(self) -> Path:
        return self.tmp / "nes"

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.port}"

    def _spawn(self, args: list[str], log_name: str, env: dict | None = None) -> subprocess.Popen:
        log = open(self.tmp / f"{log_name}.log", "ab")
        proc = subprocess.Popen([*FLYWHEEL, "--log-level", "INFO", *args], cwd=ROOT, stdout=log, stderr=subprocess.STDOUT,
                                env={**os.environ, "MUJOCO_GL": "egl", **(env or {})})
        self.procs.append(proc)
        return proc

    def storage(self, *extra: str, env: dict | None = None) -> subprocess.Popen:
        args = ["storage", "--data-dir", str(self.data_dir), "--namespace", self.namespace, "--listen", self.endpoint,
                "--incomplete-after-s", "5", *extra]
        if self.db_url:
            args += ["--db", self.db_url]
        return self._spawn(args, "storage", env)

    def actor(self, actor_id: str, episodes: int | str, *extra: str, task: str = "reach", policy: str = "random_watcher",
              cameras: str = "none", seed: int = 0) -> subprocess.Popen:
        args = ["actor", "--actor-id", actor_id, "--episodes", str(episodes), "--task", task, "--policy", policy,
                "--cameras", cameras, "--seed", str(seed), "--namespace", self.namespace, "--connect", self.endpoint,
                "--spool-dir", str(self.tmp / "spool"), "--record", str(self.record_dir(actor_id)),
                "--resend-after-s", "3", *extra]
        return self._spawn(args, actor_id)

    def reward(self, *extra: str, tasks: str = "lift_green", env: dict | None = None) -> subprocess.Popen:
        args = ["reward", "--tasks", tasks, "--model-dir", str(self.tmp / "reward_models"), "--namespace", self.namespace,
                "--connect", self.endpoint, "--poll-interval-s", "0.5", *extra]
        return self._spawn(args, "reward", env)

    def learner(self, *extra: str, task: str = "reach") -> subprocess.Popen:
        args = ["learner", "--policy-name", task, "--task", task, "--checkpoint-dir", str(self.tmp / "learner"),
                "--namespace", self.namespace, "--connect", self.endpoint, *extra]
        return self._spawn(args, "learner")

    def run_cli(self, *args: str, timeout_s: float = 120) -> subprocess.CompletedProcess:
        return subprocess.run([*FLYWHEEL, *args, "--namespace", self.namespace, "--connect", self.endpoint],
                              cwd=ROOT, capture_output=True, text=True, timeout=timeout_s,
                              env={**os.environ, "MUJOCO_GL": "egl"})

    def record_dir(self, actor_id: str) -> Path:
        return self.tmp / "produced" / actor_id

    def spool_files(self, actor_id: str) -> list[Path]:
        return sorted((self.tmp / "spool" / actor_id).glob("*"))

    def produced(self, actor_id: str) -> list[Path]:
        """The episodes an actor finished producing (its own local copies)."""
        return sorted(self.record_dir(actor_id).glob("*.mcap"))

    def stored_files(self) -> list[Path]:
        return sorted((self.data_dir / "episodes").glob("*/*.mcap"))

    def rows(self, sql: str = "SELECT episode_id, complete, num_steps, file_path, end_reason FROM episodes"):
        if self.db_url:
            import psycopg

            with psycopg.connect(self.db_url) as conn:
                return conn.execute(sql).fetchall()
        return sqlite_rows(self.data_dir / "nes.sqlite3", sql)

    def storage_status(self, storage_id: str = "storage-0", timeout_s: float = 5.0) -> dict | None:
        return storage_status(self.endpoint, self.namespace, storage_id=storage_id, timeout_s=timeout_s)

    def kill(self, proc: subprocess.Popen) -> None:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)

    def stop_all(self) -> None:
        for proc in self.procs:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in self.procs:
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()

    def log(self, name: str) -> str:
        path = self.tmp / f"{name}.log"
        return path.read_text(errors="replace") if path.exists() else ""
