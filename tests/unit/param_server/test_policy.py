"""What the parameter server accepts: the staleness bound and the push checks (pure: no Ray)."""

import math

import pytest

from aec_dist.config import Config, ConfigError
from aec_dist.interfaces import DropReason
from aec_dist.param_server.modes import Mode, mode_of
from aec_dist.param_server.policy import (
    StalenessBound,
    check_magnitude,
    check_staleness_bound,
    staleness_bound,
    staleness_warning,
)


def test_the_default_staleness_bound_follows_the_workers():
    assert [staleness_bound(Config(workers=n).max_staleness, n) for n in (1, 2, 12, 64)] == [11, 14, 44, 200]
    assert staleness_bound(5, 64) == 5  # an explicit bound is kept


@pytest.mark.parametrize("workers, bound, refused", [(2, 0, True), (12, 8, True), (12, 11, False), (1, 0, False)])
def test_a_bound_that_drops_most_gradients_is_refused(workers, bound, refused):
    config = Config(workers=workers, max_staleness=bound)  # a checkpoint's config stays readable
    if refused:  # the launch refuses it (run/inputs.check_inputs)
        with pytest.raises(ConfigError, match="would drop most gradients"):
            check_staleness_bound(config.max_staleness, config.workers)
    else:
        check_staleness_bound(config.max_staleness, config.workers)
    check_staleness_bound(bound, workers, Mode("learner"))  # in learner mode nothing is stale: any bound is fine
    with pytest.raises(ConfigError, match="max_staleness must be >= 0, or -1"):
        Config(max_staleness=-2)


def test_a_bound_below_twice_the_workers_warns():
    assert "expect some gradients dropped as stale" in staleness_warning(10, 12)
    assert staleness_warning(-1, 12) == staleness_warning(24, 12) == staleness_warning(0, 1) == ""
    assert staleness_warning(10, 12, mode=Mode("learner")) == ""  # learner mode drops no gradient as stale



def test_a_gradient_is_judged_by_the_most_workers_since_its_weights():
    bound = StalenessBound(-1, 10)
    bound.set_workers(100, 1)  # shrunk to 1 worker at version 100
    assert bound() == 11 and bound(150) == 11  # computed after the shrink: 1 worker's bound
    assert bound(50) == 38  # computed before it, with 10 workers
    bound.set_workers(200, 4)
    assert bound(120) == 20 and bound(250) == 20 and bound(20) == 38


def test_magnitudes_that_are_dropped():
    assert check_magnitude(3.0, 1e6) is None
    assert check_magnitude(math.inf, 1e6) == check_magnitude(math.nan, 1e6) == DropReason.NONFINITE == "nonfinite"
    assert check_magnitude(2e6, 1e6) == DropReason.TOO_LARGE


def test_the_mode_is_read_in_one_place_and_says_what_each_side_does():
    gradients, sharded, learner = (mode_of(Config(mode=m, shards=k)) for m, k in
                                   (("gradients", 1), ("gradients", 3), ("learner", 1)))
    assert gradients.worker_computes_gradients and gradients.can_be_stale and gradients.mirror_on_apply
    assert not gradients.mirror_patches and gradients.server_cpus(Config()) == 0
    assert sharded.shards == 3 and "in 3 shards" in sharded.words(Config(shards=3))
    assert learner.learner and not learner.worker_computes_gradients and not learner.can_be_stale
    assert learner.mirror_patches and not learner.mirror_on_apply
    assert learner.server_cpus(Config(mode="learner", torch_threads=2)) == 2
    assert learner.server_gpus(Config(mode="learner", learner_device="cuda")) == 1
