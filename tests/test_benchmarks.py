"""The benchmarks' own arithmetic (their timings are not tests)."""

import pytest

from benchmarks.learner import update_gflop
from benchmarks.learning import first_staying_below
from benchmarks.run_summary import where_time_went


def test_update_flop_count_matches_spec():
    assert update_gflop() == pytest.approx(21.2, abs=0.1)  # SPEC §6: ~21 GFLOP per batch of 200


def test_first_episode_staying_below_one():
    assert first_staying_below([0, 500, 1000, 1500, 2000], [3.0, 0.9, 1.2, 0.8, 0.7]) == 1500
    assert first_staying_below([0, 500], [3.0, 1.5]) is None
    assert first_staying_below([0, 500], [0.5, 0.4]) == 0


def test_where_a_runs_time_went():
    applied = [{"perf/sim_s": 0.05, "perf/gradient_s": 0.1, "perf/cycle_cpu_s": 0.2},
               {"perf/sim_s": 0.07, "perf/gradient_s": 0.3, "perf/cycle_cpu_s": 0.2},
               {"perf/sim_s": 0.06, "perf/gradient_s": 0.2}]  # e.g. a record from before cycle_cpu_s
    tests = [{"perf/eval_s": 10.0}, {"perf/eval_s": 20.0}, {"errors/test_pan": 1.0}]
    out = where_time_went(applied, tests, wall_s=120.0)
    assert out["cycle_ms_median"] == pytest.approx({"simulator": 60.0, "gradient": 200.0, "cycle, CPU time": 200.0})
    assert out["evaluations"] == {"count": 2, "mean_s": 15.0, "running_share_of_wall": 0.25}
