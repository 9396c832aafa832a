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


@pytest.fixture
def rng():
    return np.random.default_rng(1234)
