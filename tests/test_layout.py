"""The layering of the packages, checked on the source (every import statement, inside functions too)
and by importing in a fresh interpreter: the wire carries bytes (no torch), services stand on the wire
and never on deploy/, the actor side of each network imports no learner machinery, and importing the
learner never imports an experiment driver or a plotting script."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SERVICES = ("wire", "actors", "storage_service", "reward_service", "learner")
OURS = (*SERVICES, "deploy")


def imports_of(path: Path, package: str | None = None) -> list[tuple[int, str]]:
    """(line, module) of every import in a file, relative imports resolved against its package."""
    if package is None:
        package = ".".join(path.relative_to(REPO).with_suffix("").parts[:-1])
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parent = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*parent, base] if base else parent)
            out += [(node.lineno, f"{base}.{a.name}" if base in OURS or base.split(".")[0] in OURS else base)
                    for a in node.names]
    return out


def sources(*packages: str) -> list[Path]:
    return sorted(p for pkg in packages for p in (REPO / pkg).rglob("*.py"))


def offending(packages: tuple[str, ...], forbidden) -> list[str]:
    return [f"{p.relative_to(REPO)}:{line} imports {module}"
            for p in sources(*packages) for line, module in imports_of(p) if forbidden(module)]


def test_the_source_scan_finds_imports_of_every_form(tmp_path):
    """The scanner itself: top-level, in a function, `from x import y` and relative imports all count."""
    probe = tmp_path / "probe.py"
    probe.write_text("import torch\nfrom torch import nn\ndef f():\n    from deploy.up import plan\nfrom . import codec\n")
    assert sorted(imports_of(probe, package="wire")) == [(1, "torch"), (2, "torch"), (4, "deploy.up.plan"),
                                                         (5, "wire.codec")]


def test_no_module_of_the_wire_imports_torch_or_a_package_above_it():
    assert offending(("wire",), lambda m: m.split(".")[0] == "torch") == []
    assert offending(("wire",), lambda m: m.split(".")[0] in OURS and m.split(".")[0] != "wire") == []


def test_no_service_package_imports_deploy():
    assert offending(SERVICES, lambda m: m.split(".")[0] == "deploy") == []


def test_nothing_in_the_library_imports_an_experiment_driver():
    library = [p for p in sources(*OURS) if "experiments" not in p.parts]
    drivers = ("learner.experiments", "reward_service.experiment")
    # `flywheel online run|report` import the experiment when they run, in learner/online/main.py's _experiment
    allowed = {("learner/online/main.py", "learner.experiments.online")}
    bad = [f"{p.relative_to(REPO)}:{line} imports {m}" for p in library for line, m in imports_of(p)
           if m.startswith(drivers) and (str(p.relative_to(REPO)), m) not in allowed]
    assert bad == []


def test_building_the_flywheel_command_line_imports_no_experiment():
    """Every service process starts through deploy.cli: building its parser must not load a driver."""
    modules = _modules_after("import deploy.cli; deploy.cli.build_parser()")
    assert not any(m.startswith(("learner.experiments", "reward_service.experiment")) for m in modules)


def _modules_after(code: str) -> set[str]:
    out = subprocess.run([sys.executable, "-c", code + "\nimport sys, json; print(json.dumps(sorted(sys.modules)))"],
                         cwd=REPO, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return set(json.loads(out.stdout.strip().splitlines()[-1]))


def test_importing_the_whole_wire_loads_no_torch():
    modules = _modules_after("import wire, wire.batches, wire.bus, wire.cli, wire.codec, wire.episode_file, "
                             "wire.keys, wire.messages, wire.nes, wire.policy_weights, wire.telemetry")
    assert "torch" not in modules and not any(m.startswith(("learner", "actors", "deploy")) for m in modules)


@pytest.mark.parametrize("module", ["learner.d4pg.service", "learner.d4pg.main", "learner.online.service",
                                    "learner.online.main", "learner.online.loop", "learner.online.cage"])
def test_importing_the_learner_never_imports_an_experiment_or_a_plot(module):
    modules = _modules_after(f"import {module}")
    assert not any(m.startswith(("learner.experiments", "reward_service.experiment", "deploy")) for m in modules)


@pytest.mark.parametrize("module,machinery", [
    ("actors.policies.agent", ("learner.d4pg.learning", "learner.d4pg.losses", "learner.d4pg.service")),
    ("actors.policies.online", ("learner.online.sac", "learner.online.trainer", "learner.online.service")),
])
def test_actors_run_the_learners_networks_without_their_training_machinery(module, machinery):
    modules = _modules_after(f"import {module}")
    assert not any(m.startswith((*machinery, "storage_service", "reward_service", "deploy")) for m in modules)


ACTOR_SIDE = ("learner.d4pg.networks", "learner.d4pg.config", "learner.d4pg.weights", "learner.online.networks",
              "learner.weights", "learner.encoders")
"""The learner modules actors may import: the networks they run, their configs and weights formats."""


def test_actors_import_of_the_learner_only_its_network_definitions():
    bad = offending(("actors",), lambda m: m.startswith("learner") and not m.startswith(ACTOR_SIDE))
    assert bad == []
    assert offending(("actors",), lambda m: m.split(".")[0] in ("storage_service", "reward_service")) == []


def test_the_reward_service_shares_only_the_encoder_with_the_learner():
    """The paper's image encoder and the agent's config checks, and SAC-PVE's pre-trained encoder: its network,
    its config and its loader (the pixel reward model on it, `reward_service.vision`); no other learner code."""
    shared = ("learner.encoders", "learner.d4pg.config", "learner.pve.config", "learner.pve.networks",
              "learner.pve.training.load_pretrained_encoder", "learner.pve.training.EncoderRefused")
    bad = offending(("reward_service",), lambda m: m.startswith("learner") and not m.startswith(shared))
    assert bad == []
