import pytest
import torch

from planner_service.checkpoint import make_demo_checkpoint


@pytest.fixture(autouse=True)
def _deterministic():
    torch.manual_seed(0)
    yield


@pytest.fixture(scope="session")
def ckpt(tmp_path_factory):
    """A seeded tiny-preset checkpoint holding both branches, shared by the planner and server tests."""
    path = tmp_path_factory.mktemp("ckpt") / "tiny"
    make_demo_checkpoint(path, preset="tiny", seed=0)
    return path
