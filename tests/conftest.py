import pytest
import torch
from hypothesis import settings


def pytest_addoption(parser):
    parser.addoption("--run-benchmarks", action="store_true", help="run the long benchmark-marked tests")


def pytest_collection_modifyitems(config, items):
    if config.getoption("--run-benchmarks"):
        return
    skip = pytest.mark.skip(reason="long run: pass --run-benchmarks")
    for item in items:
        if "benchmark" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


# Property tests run the same examples on every run (CI must not flake); `--hypothesis-profile=explore` draws new ones.
settings.register_profile("default", derandomize=True, deadline=None)
settings.register_profile("explore", derandomize=False, deadline=None, max_examples=1000)
settings.load_profile("default")
