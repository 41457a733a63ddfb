"""A process supervisor: start OS processes, restart the ones that die with backoff, stop them in order.

Nothing in it knows Flywheel; `deploy.up` is the Flywheel plan on top of it. Each `ProcessSpec` is a
command line (`command` + its argv), a role, and whether it is finite: a finite process that exits 0 has
done its work and stays down; any other exit is restarted after an exponential backoff (first
`backoff_first_s`, doubling to `backoff_max_s`, reset once a process ran `stable_after_s`), and every
exit and restart is an event (printed, kept, appended to `events_path`). `stop()` goes through the stop
stages in order: SIGTERM to the stage's processes, wait up to its grace, SIGKILL what is left. Children
run in their own process group (a terminal's Ctrl-C reaches only the supervisor, which orders the
stop) and get SIGTERM if the supervisor itself dies (`die_with_parent`).

    sup = Supervisor(specs, logs_dir, env, logs_dir / "events.log", command=(sys.executable, "-m", "app"),
                     stop_stages=(StopStage(None, 8.0), StopStage(frozenset({"db"}), 6.0)))
    sup.start(); ...; sup.poll()  # in the caller's loop
    sup.snapshot({})              # pid, alive, restarts, exits, done per process
    sup.stop()
"""

from __future__ import annotations

import ctypes
import signal
import subprocess
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

BACKOFF_FIRST_S, BACKOFF_MAX_S, STABLE_AFTER_S = 0.5, 10.0, 30.0


@dataclass(frozen=True)
class ProcessSpec:
    name: str
    role: str
    argv: tuple[str, ...]
    finite: bool  # it exits 0 when its work is done; the others run until stopped


@dataclass(frozen=True)
class StopStage:
    """One step of an ordered stop: the processes of these roles (None: every role no other stage names)
    get SIGTERM together and `grace_s` seconds to exit before SIGKILL."""

    roles: frozenset[str] | None
    grace_s: float


DEFAULT_STOP = (StopStage(None, 8.0),)


class Managed:
    """One supervised process: its current OS process, restarts and exits."""

    def __init__(self, spec: ProcessSpec, log_path: Path, env: dict[str, str], command: tuple[str, ...] = (),
                 backoff_first_s: float = BACKOFF_FIRST_S) -> None:
        self.spec, self.log_path, self.env, self.command = spec, log_path, env, command
        self.proc: subprocess.Popen | None = None
        self.restarts = 0
        self.exits: list[int] = []
        self.done = False  # a finite process that exited 0
        self.started_at = 0.0
        self.restart_at: float | None = None
        self._backoff = backoff_first_s

    @property
    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def start(self) -> None:
        with open(self.log_path, "ab") as out:
            self.proc = subprocess.Popen([*self.command, *self.spec.argv], stdout=out,
                                         stderr=subprocess.STDOUT, env=self.env, process_group=0,
                                         preexec_fn=die_with_parent)
        self.started_at = time.monotonic()
        self.restart_at = None

    def signal(self, signum: int) -> None:
        if self.alive:
            try:
                self.proc.send_signal(signum)
            except ProcessLookupError:
                pass


class Supervisor:
    """Starts the processes, restarts the ones that die, and stops them in order."""

    def __init__(self, specs: Sequence[ProcessSpec], logs: Path, env: dict[str, str], events_path: Path,
                 command: tuple[str, ...] = (), stop_stages: Sequence[StopStage] = DEFAULT_STOP,
                 backoff_first_s: float = BACKOFF_FIRST_S, backoff_max_s: float = BACKOFF_MAX_S,
                 stable_after_s: float = STABLE_AFTER_S) -> None:
        """`command` is put before every spec's argv; `logs/<name>.log` gets each process's output."""
        if len({s.name for s in specs}) != len(specs):
            raise ValueError("process names must be distinct")
        self.processes = {s.name: Managed(s, logs / f"{s.name}.log", env, command, backoff_first_s) for s in specs}
        self.stop_stages = tuple(stop_stages)
        self.backoff_first_s, self.backoff_max_s, self.stable_after_s = backoff_first_s, backoff_max_s, stable_after_s
        self.events: list[str] = []
        self._events_path = events_path
        self.stopping = False

    def event(self, text: str) -> None:
        line = f"{time.strftime('%H:%M:%S')} {text}"
        self.events.append(line)
        print(f"event: {text}", flush=True)
        with open(self._events_path, "a") as f:
            f.write(line + "\n")

    def start(self, names: list[str] | None = None) -> None:
        for name, m in self.processes.items():
            if names is None or name in names:
                m.start()

    def poll(self) -> None:
        """Notice exits; restart what died (after its backoff) unless it finished its work."""
        now = time.monotonic()
        for name, m in self.processes.items():
            if m.done or self.stopping:
                continue
            if m.restart_at is not None:
                if now >= m.restart_at:
                    m.restarts += 1
                    m.start()
                continue
            code = m.proc.poll() if m.proc is not None else None
            if code is None:
                continue
            m.exits.append(code)
            if code == 0 and m.spec.finite:
                m.done = True
                self.event(f"{name} finished its work")
                continue
            if now - m.started_at >= self.stable_after_s:
                m._backoff = self.backoff_first_s
            delay, m._backoff = m._backoff, min(m._backoff * 2, self.backoff_max_s)
            m.restart_at = now + delay
            self.event(f"{name} exited ({_describe(code)}); restarting in {delay:.1f} s (restart {m.restarts + 1}, "
                       f"log {m.log_path})")

    def finite_work_done(self) -> bool:
        finite = [m for m in self.processes.values() if m.spec.finite]
        return bool(finite) and all(m.done for m in finite)

    def stages(self) -> list[tuple[list[Managed], float]]:
        """The processes of each stop stage, in stop order: a process goes to the first stage naming its
        role, else to the stage with `roles=None` (else to the last stage)."""
        named = [stage for stage in self.stop_stages if stage.roles is not None]
        catch_all = next((i for i, s in enumerate(self.stop_stages) if s.roles is None), len(self.stop_stages) - 1)
        groups: list[list[Managed]] = [[] for _ in self.stop_stages]
        for m in self.processes.values():
            index = next((self.stop_stages.index(s) for s in named if m.spec.role in s.roles), catch_all)
            groups[index].append(m)
        return [(group, stage.grace_s) for group, stage in zip(groups, self.stop_stages)]

    def stop(self) -> None:
        """Stage by stage: SIGTERM, wait up to the stage's grace, SIGKILL whatever outlives it."""
        self.stopping = True
        for group, grace in self.stages():
            for m in group:
                m.signal(signal.SIGTERM)
            deadline = time.monotonic() + grace
            for m in group:
                if m.proc is None:
                    continue
                try:
                    m.proc.wait(timeout=max(0.05, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    self.event(f"{m.spec.name} did not stop within {grace:.0f} s; killed")
                    m.proc.kill()
                    m.proc.wait()

    def snapshot(self, statuses: dict[str, dict]) -> dict:
        return {name: {"role": m.spec.role, "pid": m.proc.pid if m.proc else None, "alive": m.alive,
                       "restarts": m.restarts, "exits": m.exits, "done": m.done,
                       "status": statuses.get(name)} for name, m in self.processes.items()}


def _describe(code: int) -> str:
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"signal {-code}"
    return f"exit code {code}"


def die_with_parent() -> None:
    """Run in a child between fork and exec (`preexec_fn`): it gets SIGTERM when its parent dies (Linux
    PR_SET_PDEATHSIG), so a SIGKILLed `flywheel up` leaves no orphans holding ports; and SIGINT/SIGTERM
    act by default again (a shell's background job inherits SIGINT ignored, and the `rerun` hub is
    stopped with SIGINT)."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG = 1
        for signum in (signal.SIGINT, signal.SIGTERM):
            libc.signal(signum, 0)  # SIG_DFL; libc, not signal.signal: no Python-level handler state here
    except (OSError, AttributeError):
        pass
