"""Configuration of a teleoperation session (`flywheel teleop`)."""

from __future__ import annotations

from dataclasses import dataclass

from actors.config import ActorConfig

MODES = ("teleop", "intervene")


@dataclass(frozen=True)
class TeleopConfig:
    actor: ActorConfig
    """The actor underneath: task, episodes, spool, bus. Its `policy` is the base policy in
    intervene mode ("human" in teleop mode); `batch_steps` 1 streams every step as it happens."""
    mode: str = "teleop"
    """"teleop": the person drives every step (recorded as `teleoperation`, policy_name "human").
    "intervene": the base policy drives until the person takes over ("t") and hands back ("g")."""
    step_gate: bool = False
    """Wait for the "." key before each step instead of ticking in real time (tests, slow motion)."""
    viewer: str = "auto"
    """"auto": MuJoCo's viewer window when $DISPLAY is set, else the cameras go to Rerun; "none"."""
    joysticks: bool = True
    """Also drive with any gamepad or SpaceMouse found at /dev/input/js* (actors/teleop/joystick.py)."""

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        if self.viewer not in ("auto", "window", "rerun", "none"):
            raise ValueError(f"viewer must be auto, window, rerun or none, got {self.viewer!r}")
        if self.mode == "teleop" and self.actor.policy != "human":
            raise ValueError("teleop mode has no base policy: set the actor's policy to 'human'")
        if self.mode == "intervene" and self.actor.policy == "human":
            raise ValueError("intervene mode needs a base policy to take over from (expert, random_watcher, agent:<name>)")
