"""`python -m aec_dist.evaluate` on a small real checkpoint made here, and the aec_dist.report functions behind it."""

import json

import numpy as np
import pytest
from PIL import Image

from aec_dist import evaluate
from aec_dist.interfaces import CURVE_BLOCK
from aec_dist.learner import evaluation
from aec_dist.learner.agent import Agent
from aec_dist.learner.networks import AECNet
from aec_dist.logs import JsonlLogger
from aec_dist.report import animations, curves, protocol
from aec_dist.sim.env import BinocularHeadEnv
from aec_dist.sim.head import JOINTS

FIGURES = ["reconstruction_vs_error.png", "reconstruction_by_scale.png", "policy.png", "behaviour.png",
           "training_curves.png"]


@pytest.fixture(scope="module")
def run_dir(tiny_run):
    return tiny_run.dir


@pytest.fixture(scope="module")
def report(run_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    assert evaluate.main([str(run_dir), "--out", str(out), "--n-stimuli", "1"]) == 0
    return out


def test_every_figure_is_a_sensible_png(report):
    for name in FIGURES:
        path = report / name
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
        with Image.open(path) as image:
            width, height = image.size
            assert width >= 600 and height >= 250, (name, image.size)
            assert np.asarray(image.convert("L")).std() > 5  # not blank
    index = (report / "index.html").read_text()
    assert all(name in index for name in FIGURES) and "Test error" in index and "sub-pixel" in index
    assert "averaged weights" in index  # the tested weights by default, and the report says so


def test_json_equals_the_protocol_functions(run_dir, report, tiny_run):
    from aec_dist.learner import checkpoint

    ckpt = checkpoint.load(run_dir)
    config = ckpt.config.replace(eval_stimuli=1, eval_large_stimuli=1)
    assert ckpt.averaged is not None  # the default run tests its averaged weights: the report does too
    agent, env = Agent.from_weights(ckpt.averaged), BinocularHeadEnv(config)  # uncached: the report caches frames
    try:
        assert json.loads((report / "controlled_error_set.json").read_text()) == \
            json.loads(json.dumps(evaluation.controlled_error_set(env, agent, n_stimuli=1)))
    finally:
        env.close()
    assert json.loads((report / "test_error.json").read_text()) == tiny_run.own_test("averaged")
    policy = json.loads((report / "policy.json").read_text())
    assert np.allclose(np.array(policy["vergence"]).sum(axis=0), 1.0)  # a distribution per error
    curves = json.loads((report / "training_curves.json").read_text())
    assert curves["new"]["test_episode"] == [0, 2, 4]
    behaviour = json.loads((report / "behaviour_set.json").read_text())
    assert np.array(behaviour["trajectories"]["pan"]).shape == (17, 1, 21)
    claims = json.loads((report / "claims.json").read_text())  # from the JSON beside it
    assert claims == protocol.claims({"controlled": json.loads((report / "controlled_error_set.json").read_text()),
                                      "random_controlled": json.loads(
                                          (report / "random_weights_controlled_error_set.json").read_text()),
                                      "behaviour": behaviour,
                                      "test_error": json.loads((report / "test_error.json").read_text())})
    assert claims["tilt"]["test_error"] == pytest.approx(json.loads((report / "test_error.json").read_text())["tilt"])
    # 20 iterations of pursuit at 4 px/iteration reach the +-20 deg range: the caption says so.
    assert "range (71 px) after about 18 iterations" in (report / "index.html").read_text()


def test_weights_raw_tests_the_raw_weights_not_the_averaged_ones(run_dir, tiny_run, tmp_path, capsys):
    from aec_dist.learner import checkpoint

    ckpt = checkpoint.load(run_dir)
    assert not np.array_equal(ckpt.weights, ckpt.averaged)
    out = tmp_path / "raw"
    assert evaluate.main([str(run_dir), "--out", str(out), "--n-stimuli", "1", "--weights", "raw", "--test-only"]) == 0
    printed = capsys.readouterr().out
    assert "raw weights): the test on 1 stimuli from" in printed and "the sets" not in printed
    assert [p.name for p in out.iterdir()] == ["test_error.json"]  # --test-only: the test alone
    raw = json.loads((out / "test_error.json").read_text())
    assert raw == tiny_run.own_test("raw") and raw["final"] != tiny_run.own_test("averaged")["final"]


def test_bad_inputs_are_clear_errors(run_dir, tmp_path, capsys):
    assert evaluate.main([str(tmp_path / "missing.pt"), "--out", str(tmp_path / "o")]) == 2
    assert "no checkpoint at" in capsys.readouterr().err
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes((run_dir / "checkpoint.pt").read_bytes()[:1000])
    assert evaluate.main([str(corrupt), "--out", str(tmp_path / "o")]) == 2
    assert "corrupt or truncated" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert evaluate.main([str(run_dir), "--out", str(tmp_path / "o"), "--stimuli", str(tmp_path / "empty")]) == 2
    assert "holds no images" in capsys.readouterr().err


def test_animations_show_both_eyes_untrained_beside_trained(report):
    for joint in ("vergence", "pan", "tilt"):
        path = report / f"behaviour_{joint}.gif"
        with Image.open(path) as gif:
            assert gif.format == "GIF" and gif.n_frames == animations.ANIMATION_ITERATIONS + 1
            first = np.asarray(gif.convert("RGB"))
            gif.seek(gif.n_frames - 1)
            last = np.asarray(gif.convert("RGB"))
            assert first.std() > 5 and not np.array_equal(first, last)  # pictures that move
    index = (report / "index.html").read_text()
    assert all(f'src="behaviour_{j}.gif"' in index for j in ("vergence", "pan", "tilt"))


def test_a_recorded_episode_is_the_simulator_s_views_and_errors(env):
    episode = animations.record_episode(env, Agent(AECNet()), "vergence", 4.0, iterations=3, distance=2.0)
    assert episode["frames"].shape == (4, 32, 64, 3) and episode["errors"].shape == (4, 3)
    assert episode["errors"][0, 2] == pytest.approx(4.0) and episode["errors"][0, :2].tolist() == [0.0, 0.0]


def test_the_report_measures_the_recovery_after_each_perturbation(tmp_path):
    """The training curves pick the --perturb marks out of a run's log, and say for each
    change the test error before it, how long until it stays below 1, and the last one."""
    run = tmp_path / "perturbed"
    run.mkdir()
    (run / "run.json").write_text(json.dumps({"config": {"seed": 4, "reward": "new"}}))
    logger = JsonlLogger(run / "metrics.jsonl")
    tests = {100: 0.5, 200: 3.0, 300: 0.9, 400: 1.2, 500: 0.8, 600: 0.7, 700: 2.0, 800: 1.5}
    for step in range(1, 801):
        logger.write({"applied": True, **{f"errors/train_{j}": 1.0 for j in ("pan", "tilt", "vergence")}}, step)
        if step in (150, 650):
            logger.write({"perturbation/index": 0 if step == 150 else 1,
                          "perturbation/text": "vergence_gain=1.5" if step == 150 else "right_blur=1"}, step)
        if step in tests:
            logger.write({"errors/test_pan": 0.1, "errors/test_tilt": 0.1, "errors/test_vergence": tests[step]}, step)
    logger.close()
    run_curves = curves.training_curves([run])["new"]["runs"][0]
    assert run_curves["train_episode"] == list(range(CURVE_BLOCK, 801, CURVE_BLOCK))  # one point per block of episodes
    first, second = run_curves["recovery"]
    assert (first["step"], first["perturbation"], first["before"]["vergence"]) == (150, "vergence_gain=1.5", 0.5)
    assert first["episodes_to_stay_below_1"] == 500 - 150 and first["last"]["vergence"] == 0.7  # up to the next change
    assert second["episodes_to_stay_below_1"] is None and second["before"]["vergence"] == 0.7


def test_claims_are_the_paper_s_four_numbers_per_joint():
    errors = [-4.0, -0.5, 0.0, 0.5, 4.0]
    action = {a: i for i, a in enumerate(evaluation.ACTIONS.tolist())}
    # per stimulus: greedy actions for each error; one stimulus is diagonal, the other wrong-signed
    greedy = [[action[4.0], action[0.5], action[0.0], action[-0.5], action[-4.0]],
              [action[-1.0], action[-0.5], action[1.0], action[0.5], action[1.0]]]
    trained = [[4.0, 2.0, 1.0, 2.0, 4.0], [8.0, 4.0, 2.0, 4.0, 8.0]]  # V-shaped: 4x at |4| over 0
    flat = [[1.0] * 5, [1.0] * 5]
    starts = [-4.0, 0.0, 4.0]
    # (starts, stimuli, iterations + 1): from -4 one stimulus is within 1 after 1 iteration, the other after 2
    trajectories = [[[-4.0, -0.5, 0.0], [-4.0, -2.0, 0.9]], [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]],
                    [[4.0, 3.0, 2.0], [4.0, 3.0, 1.5]]]
    results = {"controlled": {"errors": errors, **{j: {"recon": trained, "greedy_action_index": greedy} for j in JOINTS}},
               "random_controlled": {"errors": errors, **{j: {"recon": flat} for j in JOINTS}},
               "behaviour": {"starts": starts, "trajectories": {j: trajectories for j in JOINTS}}}
    claims = protocol.claims(results)
    for j in JOINTS:
        c = claims[j]
        assert c["v_shape_trained"] == pytest.approx(4.0) and c["v_shape_random"] == pytest.approx(1.0)
        assert c["diagonal"] == pytest.approx(4 / 8)  # the non-zero errors: all of stimulus 0, none of 1
        assert c["within_1_after_1"] == pytest.approx(3 / 6) and c["within_1_after_2"] == pytest.approx(4 / 6)
        assert c["from_4_within_1_after_1"] == pytest.approx(1 / 4)
        assert c["from_4_within_1_after_2"] == pytest.approx(2 / 4)
        # the paper's behaviour statistic: mean |error| over the non-zero starts (and stimuli) per iteration
        assert c["mean_abs_after_1"] == pytest.approx((0.5 + 2.0 + 3.0 + 3.0) / 4)
        assert c["mean_abs_after_2"] == pytest.approx((0.0 + 0.9 + 2.0 + 1.5) / 4)
    results["behaviour"].update(iterations=2, n_stimuli=2)
    results["controlled"]["n_stimuli"] = 2
    sets = protocol.summaries(results)  # what the figures draw, per joint: means (and sds) over stimuli
    assert sets["behaviour"]["pan"]["mean"][0] == [4.0, 1.25, 0.45] and sets["behaviour"]["pan"]["sd"][1] == [0.0] * 3
    assert sets["controlled"]["vergence"]["trained"] == [6.0, 3.0, 1.5, 3.0, 6.0]
    assert sets["controlled"]["vergence"]["random"] == [1.0] * 5
