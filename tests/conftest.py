import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.fixture(autouse=True)
def _isolated_dirs(tmp_path, monkeypatch):
    """Every test gets its own cache and figures folder; nothing touches the repo's."""
    monkeypatch.setenv("OSIL_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setenv("OSIL_FIGURES_DIR", str(tmp_path / "figures"))
    monkeypatch.delenv("OSIL_SCALE", raising=False)


@pytest.fixture(autouse=True, scope="session")
def _shared_build_dir(tmp_path_factory):
    """The attention's C++ scoring kernel is built once per test session (~40 s) into a folder
    every test and its subprocesses share, not into each test's own cache."""
    os.environ.setdefault("OSIL_BUILD_DIR", str(tmp_path_factory.mktemp("build")))


@pytest.fixture(autouse=True, scope="session")
def _one_torch_thread():
    """Tiny tensors on a shared CPU: one intra-op thread is fastest (restored afterwards)."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture
def rng():
    return np.random.default_rng(1234)
