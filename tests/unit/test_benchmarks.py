"""The benchmarks' own arithmetic (their timings are not tests)."""

import math
from pathlib import Path

import pytest

from aec_dist.config import Config
from aec_dist.report.curves import first_staying_below
from benchmarks.learner import update_gflop
from experiments.learning import summarise
from experiments.run_summary import compute_share, schedule_share, where_time_went


def test_update_flop_count_matches_spec_and_reads_the_network():
    assert update_gflop() == pytest.approx(21.2, abs=0.1)  # SPEC §6: ~21 GFLOP per batch of 200
    # "deeper" adds a hidden -> hidden layer: counted from the modules, not from constants
    assert update_gflop(network="deeper") > 1.2 * update_gflop()


def test_first_episode_staying_below_one():
    assert first_staying_below([0, 500, 1000, 1500, 2000], [3.0, 0.9, 1.2, 0.8, 0.7]) == 1500
    assert first_staying_below([0, 500], [3.0, 1.5]) is None
    assert first_staying_below([0, 500], [0.5, 0.4]) == 0


def test_a_learning_runs_summary_says_when_each_joint_and_all_stay_below_one(tmp_path):
    import json

    tests = {"pan": [2.0, 0.9, 0.8], "tilt": [0.5, 1.1, 0.6], "vergence": [0.9, 0.7, 0.6]}
    log = tmp_path / "metrics.jsonl"
    log.write_text("".join(json.dumps({"step": 500 * (i + 1), **{f"errors/test_{j}": v[i] for j, v in tests.items()}})
                           + "\n" for i in range(3)))
    out = summarise(log)
    assert out["first_staying_below_1"] == {"pan": 1000, "tilt": 1500, "vergence": 500}
    assert out["all_joints_first_staying_below_1"] == 1500 and out["test_curve"]["episode"] == [500, 1000, 1500]


def test_where_a_runs_time_went():
    applied = [{"perf/sim_s": 0.05, "perf/gradient_s": 0.1, "perf/cycle_cpu_s": 0.2},
               {"perf/sim_s": 0.07, "perf/gradient_s": 0.3, "perf/cycle_cpu_s": 0.2},
               {"perf/sim_s": 0.06, "perf/gradient_s": 0.2}]  # e.g. a record from before cycle_cpu_s
    tests = [{"perf/eval_s": 10.0}, {"perf/eval_s": 20.0}, {"errors/test_pan": 1.0}]
    out = where_time_went(applied, tests, wall_s=120.0)
    assert out["cycle_ms_median"] == pytest.approx({"simulator": 60.0, "gradient": 200.0, "cycle, CPU time": 200.0})
    assert out["evaluations"] == {"count": 2, "mean_s": 15.0, "running_share_of_wall": 0.25}


def test_the_tests_share_of_the_compute_counts_cpu_seconds_not_overlap():
    applied = [{"perf/cycle_cpu_s": 2.0}] * 40  # 80 s of worker CPU
    tests = [{"perf/eval_s": 60.0, "perf/eval_cpu_s": 15.0},  # ran 60 s beside training, used 15 s of CPU
             {"perf/eval_s": 30.0, "perf/eval_cpu_s": 5.0, "eval/large": 1}]
    out = compute_share(applied, tests)
    assert out["share"] == pytest.approx(20 / 100) and out["large_cpu_s"] == 5.0 and out["tests"] == 2
    assert out["per_episode_worker_cpu_s"] == pytest.approx(2.0)
    assert compute_share(applied, [{"perf/eval_s": 60.0}]) is None  # a log from before eval CPU was recorded


def test_the_default_schedule_costs_fourteen_periodic_tests():
    # 9 periodic tests (1 000 ... 9 000) and the final large one (100 / 20 = 5 periodic tests' worth)
    assert schedule_share(104.0, 0.834, Config()) == pytest.approx(14 * 104 / (14 * 104 + 10_000 * 0.834))
    every_500 = Config(eval_every=500, eval_large_every=2500)  # 19 + (3 + 1) x 5
    assert schedule_share(1.0, 1.0, every_500) == pytest.approx(39 / (39 + 10_000))
    assert schedule_share(1.0, 1.0, Config(eval_raw=True)) == pytest.approx(28 / (28 + 10_000))  # two weight sets


def test_bursts_are_runs_of_blocks_above_twice_their_running_median():
    from experiments.steady import BLOCK, bursts

    loss = [1.0] * (30 * BLOCK)
    loss[25 * BLOCK:27 * BLOCK] = [3.0] * (2 * BLOCK)  # two blocks at 3x: one burst
    loss[28 * BLOCK] = 1.0 + 1.5 * BLOCK  # one block at 2.5x, after one quiet block: a second burst
    applied = [{"step": i + 1, "losses/ae_magno": v, "episode/max_slip": 2.0} for i, v in enumerate(loss)]
    found = bursts(applied)
    assert [(b["start"], b["end"]) for b in found] == [(25 * BLOCK + 1, 27 * BLOCK), (28 * BLOCK + 1, 29 * BLOCK)]
    assert found[0]["max_ratio"] == pytest.approx(3.0) and found[1]["max_ratio"] == pytest.approx(2.5)


def test_the_noise_floor_of_a_many_stimulus_test():
    import numpy as np

    from aec_dist.learner.evaluation import PAPER_STARTS
    from experiments.noise_floor import floor

    rng = np.random.default_rng(0)
    final = {j: np.abs(rng.normal(size=(16, 100))) * rng.uniform(0.5, 1.5, size=100) for j in ("pan", "tilt", "vergence")}
    out = floor(final, PAPER_STARTS, subset=20)
    per_stimulus = final["pan"].mean(axis=0)
    # a 20-of-100 mean without replacement: sd = sd(stimuli) / sqrt(20) * sqrt((100 - 20) / (100 - 1))
    expected = per_stimulus.std(ddof=1) / np.sqrt(20) * np.sqrt(80 / 99)
    assert out["pan"]["sd_of_20_stimulus_mean"] == pytest.approx(expected, rel=0.1)
    assert out["pan"]["sd_of_mean"] == pytest.approx(per_stimulus.std(ddof=1) / 10, rel=0.15)
    assert out["pan"]["mean"] == pytest.approx(final["pan"].mean())


def test_test_to_test_sd_is_the_sd_of_consecutive_differences_in_the_window():
    import numpy as np

    from experiments.noise_floor import test_to_test_sd

    pan = [1.0, 0.8, 0.9, 0.5, 0.7, 0.6]
    records = [{"step": 500 * (i + 1), "errors/test_pan": v, "errors/test_tilt": v, "errors/test_vergence": 2 * v}
               for i, v in enumerate(pan)] + [{"step": 100, "losses/ae_magno": 1.0}]  # not a test: ignored
    sd = test_to_test_sd(records, (1500, 3000))
    assert sd["tests"] == 4 and sd["window"] == [1500, 3000]
    assert sd["pan"] == pytest.approx(np.diff(pan[2:]).std(ddof=1))
    assert sd["vergence"] == pytest.approx(2 * sd["pan"])
    assert test_to_test_sd(records, (2500, 3000))["pan"] is None  # two tests: no sd of differences


def test_per_stimulus_changes_separate_independent_flips_from_a_common_shift():
    import numpy as np

    from experiments.steady import per_stimulus_changes

    rng = np.random.default_rng(0)
    base = rng.uniform(2, 3, size=(16, 20))  # errors far from 0: the absolute value changes nothing
    flips = [base + rng.normal(0, 0.4, size=20) for _ in range(40)]  # each stimulus moves on its own
    shifted = [base + 0.3 * i for i in range(4)]  # every stimulus moves by the same amount
    tests = lambda errors: [{"final": {j: e.tolist() for j in ("pan", "tilt", "vergence")}} for e in errors]  # noqa: E731
    independent = per_stimulus_changes(tests(flips))["pan"]
    # a change of one stimulus: N(0, 0.4) - N(0, 0.4); its 20-stimulus mean: sd 0.4 * sqrt(2 / 20)
    assert independent["independent_sd"] == pytest.approx(0.4 * np.sqrt(2 / 20), rel=0.15)
    common = per_stimulus_changes(tests(shifted))["pan"]
    assert common["independent_sd"] == pytest.approx(0.0, abs=1e-9) and common["top3_share"] == pytest.approx(3 / 20)


def test_episodes_per_second_leave_out_the_time_a_trial_was_stopped():
    from experiments.steady import episodes_per_s

    times = [0.0, 2.0, 4.0, 6.0, 4000.0, 4002.0, 4004.0]  # stopped after the 4th episode, continued later
    assert episodes_per_s([{"time": t} for t in times]) == pytest.approx(0.5)


def test_seeds_curves_are_pooled_at_the_points_they_all_tested():
    from experiments.steady import pooled_curve

    def trial(episodes, pan):
        return {"config": {"eval_every": 500}, "curve": {"episode": episodes},
                "tested": {"curve": {"pan": pan, "tilt": pan, "vergence": pan}}}

    trials = [trial([501, 1001, 1500, 2000], [4.0, 3.0, 2.0, 1.0]),
              trial([500, 1000, 2001], [6.0, 5.0, 3.0])]  # its test at 1 500 was lost
    curve = pooled_curve(trials, "tested")
    assert curve["episode"] == [500, 1000, 2000]
    assert curve["pan"]["mean"] == [5.0, 4.0, 2.0] and curve["pan"]["std"] == [1.0, 1.0, 1.0]


def test_a_bursts_lead_up_is_compared_with_the_episodes_just_before_it_not_the_whole_run():
    from experiments.steady import BEFORE, REFERENCE, diagnose

    # early episodes slip far, late ones little and evenly: the lead-up to a late burst is
    # ordinary for its stage (against the whole run's mean it would look calm)
    applied = [{"step": s, "episode/max_slip": 10.0 if s <= 1000 else 3.0} for s in range(1, 4001)]
    d = diagnose(applied, {"start": 3901, "end": 3950})["episode/max_slip"]
    assert 3901 - BEFORE - REFERENCE > 1000
    assert d["reference"] == 3.0 and d["before_ratio"] == 1.0 and d["during_ratio"] == 1.0


def test_rises_are_windows_above_the_episodes_before_them():
    from experiments.steady import BEFORE, REFERENCE, rises

    applied = [{"step": s, "grads/ae_magno_norm": 2.0 if 3001 <= s < 3001 + BEFORE else 1.0} for s in range(1, 5001)]
    found = rises(applied, above=1.5)
    assert [start for start, _ in found] == [3001]  # the window on the raised stretch; no other one
    assert found[0][1] == 2.0 and REFERENCE < 3001


def test_an_arm_trained_on_other_stimuli_shows_its_test_on_the_built_in_set_beside():
    from experiments.steady import arm_summary, table

    def trial(seed, own, builtin):
        joints = lambda v: {j: v for j in ("pan", "tilt", "vergence")}  # noqa: E731
        return {"seed": seed, "episodes": 5000, "episodes_per_s": 3.0, "bursts": [], "magno_largest_block_ratio": 1.1,
                "config": {"eval_every": 500}, "curve": {"episode": [500]},
                "tested": {**{s: joints(own) for s in ("last", "last_4start", "last3", "last3_4start")},
                           "test_to_test_sd": joints(0.1), "curve": joints([own]),
                           "large": joints({"mean": own})},
                "cross_test": {"stimuli": "built-in", **joints({"mean": builtin})}}

    arm = arm_summary("E-mcgill", [trial(1, 0.4, 0.8), trial(2, 0.6, 1.0)])
    assert arm["cross_test"]["mean"]["pan"] == 0.9 and arm["tested"]["large_mean"]["tilt"] == 0.5
    row = table([arm]).splitlines()[2]
    assert "| 0.50 / 0.50 / 0.50 (0.90 / 0.90 / 0.90) |" in row
    mixed = arm_summary("D", [trial(1, 0.4, 0.8), {k: v for k, v in trial(2, 0.6, 1.0).items() if k != "cross_test"}])
    assert "cross_test" not in mixed and "(0.90" not in table([mixed])  # only where every seed has one


def test_the_figure_pools_seeds_and_checks_the_targets(tmp_path):
    """experiments.figure on made-up trials: the means over seeds, the claims' intervals and
    each target's verdict, the untrained heads' row, and the figures drawn."""
    from experiments.figure import claims_table, figures, is_trial_file, summarise, summarise_random, table

    def trial(reward, seed, level):
        tests = [1000 * k + 1 for k in range(1, 11)]
        curves = {"train_episode": list(range(50, 10001, 50)), "test_episode": tests}
        for j in ("pan", "tilt", "vergence"):
            curves[f"train_{j}"] = [level * 2] * 200
            curves[f"test_{j}"] = [level * (1 + 1 / k) for k in range(1, 11)]
        claims = {j: {"v_shape_trained": 1.6 + 0.1 * seed, "v_shape_random": 1.0, "mean_abs_after_1": 0.9,
                      "mean_abs_after_2": level, "test_mean_abs_after_1": 0.8, "test_mean_abs_after_2": level,
                      "test_from_4_within_1_after_2": 0.5}
                  for j in ("pan", "tilt", "vergence")}
        behaviour = {"starts": [-4.0, 0.0, 4.0], "iterations": 2, "n_stimuli": 1,
                     **{j: {"mean": [[4, 2, 1], [0, 0, 0], [4, 2, 1]], "sd": [[0] * 3] * 3} for j in ("pan", "tilt", "vergence")}}
        controlled = {"errors": [-4.0, 0.0, 4.0], "n_stimuli": 1,
                      **{j: {"trained": [2.0, 1.0, 2.0], "random": [1.0, 1.0, 1.0]} for j in ("pan", "tilt", "vergence")}}
        return {"reward": reward, "seed": seed, "config": {"eval_every": 1000}, "curves": curves,
                "final_test": {j: level + 0.01 * seed for j in ("pan", "tilt", "vergence")}, "cross_tests": [],
                "claims": claims, "sets": {"behaviour": behaviour, "controlled": controlled}}

    trials = [trial("new", s, 0.4) for s in (1, 2)] + [trial("old", s, 2.0) for s in (1, 2)]
    summary = summarise(trials)
    assert summary["new"]["final_large"]["pan"]["mean"] == pytest.approx(0.415)
    assert summary["new"]["test_points"] == list(range(1000, 10001, 1000))
    verdicts = {t["target"]: t["met"] for t in summary["targets"]}
    assert verdicts["every seed below 1 on every joint at the end (large test)"]
    assert verdicts["the seeds' mean <= 0.5 on every joint at the end"]
    assert verdicts["reward old's mean above new's at every test"] and verdicts["the 90 % intervals apart from 2 000 on"]
    assert verdicts["the V-ratio against random weights >= 1.3 on every joint in every seed"]
    assert verdicts["the seeds' mean below 1 at every test from 4 000 on"]  # 0.4 x 1.25 at 4 000: below
    # a 90 % interval over 2 seeds is Student's (t = 6.314 at 1 degree of freedom), not the normal's
    pan = summary["new"]["final_large"]["pan"]
    assert pan["hi"] - pan["mean"] == pytest.approx(6.314 * 0.01 / math.sqrt(2) / math.sqrt(2))
    heads = [{"seed": s, "final_test": {"n_stimuli": 20, **{j: 5.0 + s for j in ("pan", "tilt", "vergence")}},
              "cross_tests": [{"stimuli": "/x/mcgill", "n_stimuli": 20, **{j: 6.0 for j in ("pan", "tilt", "vergence")}}]}
             for s in (1, 2)]
    summary["random"] = summarise_random(heads)
    assert summary["random"]["final_large"]["tilt"]["mean"] == pytest.approx(6.5)
    assert "| new | 1, 2 |" in table(summary) and "| random | 1, 2 | 6.50 ± 0.71 / 6.50 ± 0.71 / 6.50 ± 0.71 |" in table(summary)
    claims = claims_table(summary)
    assert "| V-ratio at \\|e\\| = 4, trained / random weights | new | 1.75 [" in claims
    assert "| from +-4, share within 1 after 2 iterations | old | 0.50 [0.50, 0.50] |" in claims
    assert "| 10000 | 0.44 [" in claims and "| large test, episode 0 | random | 6.50 [" in claims
    assert is_trial_file(Path("new-s1.json")) and not is_trial_file(Path("random-s1.json"))
    figures(summary, trials, tmp_path)
    assert {p.name for p in tmp_path.iterdir()} == {"training.png", "behaviour.png", "behaviour-seeds.png", "vshape.png"}
