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


@pytest.fixture(scope="module")
def cached_env(stimuli):
    """The evaluators' simulator, frame cache included: a controlled episode's frame seen
    before is not rendered again (a hit is the frame of the same state: test_evaluate checks
    a cached protocol against an uncached one), so replaying costs the looks alone."""
    from aec_dist.learner.evaluation import EVAL_FRAME_CACHE

    e = BinocularHeadEnv(Config(), stimuli, frame_cache=EVAL_FRAME_CACHE)
    yield e
    e.close()


@pytest.hookimpl(tryfirst=True)  # before `-m` selects: `pytest -m "not ray"` leaves them out
def pytest_collection_modifyitems(config, items):
    """Every test under tests/integration is marked `ray` (it starts a real Ray)."""
    for item in items:
        if "integration" in item.path.parts:
            item.add_marker(pytest.mark.ray)
