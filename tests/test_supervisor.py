"""The process supervisor on its own (deploy.supervisor), with real OS processes: restarts with backoff,
finite work, ordered stop stages, SIGKILL after the grace, status snapshots, no orphans."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from deploy.supervisor import ProcessSpec, StopStage, Supervisor

PY = (sys.executable, "-c")


def _python(name: str, code: str, finite: bool, role: str = "worker") -> ProcessSpec:
    return ProcessSpec(name, role, (code,), finite)


def _until(condition, timeout_s: float, sup: Supervisor | None = None) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        if sup is not None:
            sup.poll()
        time.sleep(0.02)


def _on_term(marker: Path, then: str = "exit(0)") -> str:
    """Code for a process that runs until SIGTERM, then writes `marker` (its stop time) and does `then`."""
    return (f"import signal, time, pathlib\n"
            f"def h(*a):\n    pathlib.Path({str(marker)!r}).write_text(repr(time.time()))\n    {then}\n"
            f"signal.signal(signal.SIGTERM, h)\n"
            f"pathlib.Path({str(marker)!r} + '.ready').touch()\n"
            f"while True: time.sleep(0.05)\n")


def test_supervisor_restarts_with_backoff_and_keeps_finished_work_down(tmp_path):
    specs = [
        _python("crasher", "import sys; sys.exit(3)", finite=True),
        _python("worker", "print('working')", finite=True),
        _python("server", _on_term(tmp_path / "server"), finite=False),
    ]
    sup = Supervisor(specs, tmp_path, env={}, events_path=tmp_path / "events.log", command=PY)
    sup.start()
    _until(lambda: sup.processes["crasher"].restarts >= 3, 20, sup)
    crasher, worker = sup.processes["crasher"], sup.processes["worker"]
    assert crasher.restarts == 3 and crasher.exits[:3] == [3, 3, 3] and not crasher.done
    assert worker.done and worker.exits == [0] and worker.restarts == 0
    assert not sup.finite_work_done()  # the crasher never finishes
    assert any("restarting in 0.5 s (restart 1" in e for e in sup.events)
    assert any("restarting in 2.0 s (restart 3" in e for e in sup.events)  # 0.5, 1, 2: doubling
    assert "exit code 3" in (tmp_path / "events.log").read_text()
    assert (tmp_path / "worker.log").read_text() == "working\n"  # each process's output in its own log
    _until(lambda: (tmp_path / "server.ready").exists(), 10)
    (tmp_path / "server.ready").unlink()
    sup.processes["server"].proc.send_signal(signal.SIGKILL)
    sup.processes["server"].proc.wait()
    sup.poll()
    assert "server exited (killed by SIGKILL)" in sup.events[-1]
    _until(lambda: sup.processes["server"].alive, 5, sup)
    snap = sup.snapshot({"server": {"stored": 1}})
    assert snap["server"]["restarts"] == 1 and snap["server"]["exits"] == [-9] and snap["server"]["alive"]
    assert snap["server"]["status"] == {"stored": 1} and snap["worker"]["done"] and snap["worker"]["pid"] > 0
    _until(lambda: (tmp_path / "server.ready").exists(), 10)  # the new one's handler is installed
    began = time.monotonic()
    sup.stop()
    assert time.monotonic() - began < 5 and (tmp_path / "server").exists()
    assert not any(m.alive for m in sup.processes.values())


def test_backoff_resets_after_a_stable_run(tmp_path):
    spec = _python("flaky", "import time, sys; time.sleep(0.4); sys.exit(1)", finite=False)
    sup = Supervisor([spec], tmp_path, env={}, events_path=tmp_path / "events.log", command=PY,
                     backoff_first_s=0.2, backoff_max_s=5.0, stable_after_s=0.3)
    sup.start()
    _until(lambda: sup.processes["flaky"].restarts >= 3, 20, sup)
    delays = [e.split("restarting in ")[1].split(" s")[0] for e in sup.events if "restarting in" in e]
    assert delays[:3] == ["0.2", "0.2", "0.2"]  # each run outlived stable_after_s: no doubling
    sup.stop()


def test_stop_goes_stage_by_stage_and_kills_what_outlives_its_grace(tmp_path):
    specs = [
        _python("db", _on_term(tmp_path / "db"), finite=False, role="storage"),
        _python("producer-0", _on_term(tmp_path / "producer-0"), finite=False, role="actor"),
        _python("stubborn", _on_term(tmp_path / "stubborn", then="pass"), finite=False, role="learner"),
    ]
    stages = (StopStage(None, 1.0), StopStage(frozenset({"storage"}), 3.0))
    sup = Supervisor(specs, tmp_path, env={}, events_path=tmp_path / "events.log", command=PY, stop_stages=stages)
    assert [[m.spec.name for m in group] for group, _ in sup.stages()] == [["producer-0", "stubborn"], ["db"]]
    sup.start()
    _until(lambda: all((tmp_path / f"{s.name}.ready").exists() for s in specs), 20)
    sup.stop()
    stopped = {s.name: float((tmp_path / s.name).read_text()) for s in specs}
    # the producers got SIGTERM first; storage only once the first stage was over (the stubborn one killed)
    assert stopped["producer-0"] < stopped["db"] and stopped["stubborn"] < stopped["db"]
    assert stopped["db"] - stopped["stubborn"] >= 0.9
    assert any("stubborn did not stop within 1 s; killed" in e for e in sup.events)
    assert sup.processes["stubborn"].proc.returncode == -signal.SIGKILL
    assert sup.processes["db"].proc.returncode == 0 and sup.processes["producer-0"].proc.returncode == 0


def test_distinct_names_are_required(tmp_path):
    with pytest.raises(ValueError, match="distinct"):
        Supervisor([_python("a", "pass", True), _python("a", "pass", True)], tmp_path, env={},
                   events_path=tmp_path / "e.log", command=PY)


_PARENT = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    from deploy.supervisor import ProcessSpec, Supervisor
    out = Path(sys.argv[1])
    sup = Supervisor([ProcessSpec("child", "worker", ("import time; time.sleep(120)",), False)], out, env={},
                     events_path=out / "events.log", command=(sys.executable, "-c"))
    sup.start()
    print(sup.processes["child"].proc.pid, flush=True)
    time.sleep(120)
""")


def test_a_killed_supervisor_leaves_no_orphans(tmp_path):
    parent = subprocess.Popen([sys.executable, "-c", _PARENT, str(tmp_path)], stdout=subprocess.PIPE, text=True,
                              cwd=Path(__file__).resolve().parents[1])
    try:
        child = int(parent.stdout.readline())
        os.kill(child, 0)  # running
        parent.kill()
        parent.wait()

        def gone() -> bool:
            try:
                os.kill(child, 0)
            except ProcessLookupError:
                return True
            with open(f"/proc/{child}/stat") as f:  # a zombie awaiting its reaper is gone too
                return f.read().split(") ")[1].startswith("Z")

        _until(gone, 10)
    finally:
        parent.kill()
