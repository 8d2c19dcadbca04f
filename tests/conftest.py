import pytest

from aec_dist.config import Config
from aec_dist.sim import BinocularHeadEnv, StimulusSet


@pytest.fixture(scope="session")
def stimuli() -> StimulusSet:
    return StimulusSet()


@pytest.fixture(scope="module")
def env(stimuli):
    e = BinocularHeadEnv(Config(), stimuli)
    yield e
    e.close()


@pytest.hookimpl(tryfirst=True)  # before `-m` selects: `pytest -m "not ray"` leaves them out
def pytest_collection_modifyitems(config, items):
    """Every test under tests/integration is marked `ray` (it starts a real Ray)."""
    for item in items:
        if "integration" in item.path.parts:
            item.add_marker(pytest.mark.ray)
