import pytest
import torch
from hypothesis import settings


def pytest_addoption(parser):
    parser.addoption("--run-slow", action="store_true", help="also run the slow-marked tests")


def pytest_collection_modifyitems(config, items):
    if config.getoption("--run-slow"):
        return
    skip = pytest.mark.skip(reason="slow (training to convergence or several processes): pass --run-slow")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


# Property tests run the same examples on every run (CI must not flake); `--hypothesis-profile=explore` draws new ones.
settings.register_profile("default", derandomize=True, deadline=None)
settings.register_profile("explore", derandomize=False, deadline=None, max_examples=1000)
settings.load_profile("default")
