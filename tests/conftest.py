import os

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")


from wire.bus import free_port  # noqa: E402  (re-exported for the tests)


@pytest.fixture
def port() -> int:
    return free_port()
