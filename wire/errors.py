"""The one exception type of the wire: every rejection names the field that caused it."""

from __future__ import annotations


class WireError(ValueError):
    """A message, key or config that does not satisfy the wire contract.

    `field` is the dotted name of the offending part (``"action"``, ``"header.version"``,
    ``"observations.wrist"``), so a log line or an error reply says exactly what was wrong.
    """

    def __init__(self, field: str, problem: str) -> None:
        super().__init__(f"{field}: {problem}")
        self.field = field
        self.problem = problem
