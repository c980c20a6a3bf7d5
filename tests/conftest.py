import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import pytest


@pytest.fixture
def one_torch_thread():
    """torch on one thread for the test (small nets; the cores go to the parallel test workers), restored after."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(autouse=True, scope="session")
def _sb3_logs_in_the_session_tmp(tmp_path_factory):
    """SB3's ``learn`` makes a folder under the system temp dir per call (``configure(folder=None)``):
    the suite's tests point it at one folder of pytest's own temp tree instead, which pytest prunes."""
    old = os.environ.get("SB3_LOGDIR")
    os.environ["SB3_LOGDIR"] = str(tmp_path_factory.mktemp("sb3_logs"))
    yield
    if old is None:
        os.environ.pop("SB3_LOGDIR", None)
    else:
        os.environ["SB3_LOGDIR"] = old
