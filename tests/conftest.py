import os

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")


from wire.bus import free_port  # noqa: E402  (re-exported for the tests)
from actors.cage.env import load_triton_before_gl  # noqa: E402

# Whatever a test renders first (the cage, a Gymnasium MuJoCo env), triton (PyPI's torch) is loaded before it.
load_triton_before_gl()


@pytest.fixture
def port() -> int:
    return free_port()


@pytest.fixture
def one_torch_thread():
    """torch on one thread for the test, as `flywheel online run` and the learners run: tiny models gain nothing
    from more, and on a shared 2-core machine two threads made each small pass many times slower. A module
    takes it for all its tests with `pytestmark = pytest.mark.usefixtures("one_torch_thread")`."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
