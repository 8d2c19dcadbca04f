"""The sweep's grid: seeds, typed grid values and trial names in the order they run."""

import pytest

from aec_dist.report.sweep import group_key
from aec_dist.run.grid import SweepError, parse_grid, parse_seeds, trials


def test_seeds_grid_and_trial_names():
    assert parse_seeds("1-3,8,2") == [1, 2, 3, 8]
    assert parse_grid(["ae-lr=1e-4,5e-4", "tensorboard=false"]) == {"ae_lr": [1e-4, 5e-4], "tensorboard": [False]}
    names = [t["name"] for t in trials([1, 2], ["new", "old"], {"stimuli": ["/data/mcgill/"]})]
    assert names == ["reward-new_stimuli-mcgill_seed-1", "reward-old_stimuli-mcgill_seed-1",
                     "reward-new_stimuli-mcgill_seed-2", "reward-old_stimuli-mcgill_seed-2"]  # seed by seed
    assert group_key({"reward": "new", "stimuli": "x", "seed": 3}) == "reward=new stimuli=x"


@pytest.mark.parametrize("text", ["", "one", "3-x"])
def test_seeds_that_are_not_numbers_are_refused(text):
    with pytest.raises(SweepError, match="--seeds"):
        parse_seeds(text)
