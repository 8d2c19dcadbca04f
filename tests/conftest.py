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
