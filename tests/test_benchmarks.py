"""The benchmarks' own arithmetic (their timings are not tests)."""

import pytest

from benchmarks.learner import update_gflop
from benchmarks.learning import first_staying_below


def test_update_flop_count_matches_spec():
    assert update_gflop() == pytest.approx(21.2, abs=0.1)  # SPEC §6: ~21 GFLOP per batch of 200


def test_first_episode_staying_below_one():
    assert first_staying_below([0, 500, 1000, 1500, 2000], [3.0, 0.9, 1.2, 0.8, 0.7]) == 1500
    assert first_staying_below([0, 500], [3.0, 1.5]) is None
    assert first_staying_below([0, 500], [0.5, 0.4]) == 0
