"""The reward-sketch UI: a local web page on which a person draws, while scrubbing through an episode's
video, how close each moment is to success (Sec. II-C of the sketching paper). It talks to NES only
through `wire.nes.NesClient`; `server.py` is the HTTP side, `static/` the page. See docs/SKETCHING.md.
"""

from reward_service.sketch_ui.server import CAGE_TASKS, SketchApi, SketchServer, SketchUiConfig

__all__ = ["CAGE_TASKS", "SketchApi", "SketchServer", "SketchUiConfig"]
