"""The sweep's stop: the first signal asks the trials to stop, the second interrupts."""

import os
import signal

import pytest

from aec_dist import sweep
from aec_dist.config import Config
from aec_dist.run import trial


def test_the_first_signal_writes_the_stop_file_the_second_interrupts(tmp_path, monkeypatch):
    monkeypatch.setenv("TUNE_DISABLE_SIGINT_HANDLER", "0")  # (restored after the test)
    (tmp_path / sweep.STOP_FILE).write_text("a resumed sweep's\n")
    before = signal.getsignal(signal.SIGINT)
    with sweep.stopping_trials_gracefully(tmp_path):
        assert not (tmp_path / sweep.STOP_FILE).exists()  # a resumed sweep's trials run
        assert os.environ["TUNE_DISABLE_SIGINT_HANDLER"] == "1"
        os.kill(os.getpid(), signal.SIGTERM)  # (handled before os.kill returns, in this main thread)
        assert (tmp_path / sweep.STOP_FILE).read_text().startswith("SIGTERM")
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
    assert signal.getsignal(signal.SIGINT) is before
    assert os.environ["TUNE_DISABLE_SIGINT_HANDLER"] == "0"  # as it was


def test_a_trial_finds_the_stop_file_of_its_sweep(tmp_path):
    cfg = Config(run_dir=str(tmp_path / "trials" / "reward-new_seed-1"))
    assert trial.stop_file(cfg) == tmp_path / trial.STOP_FILE


def test_cross_stimuli_names_several_sets_each_checked_and_absolute(tmp_path, monkeypatch, capsys):
    (tmp_path / "images").mkdir()
    assert trial.cross_sets(" builtin, images ,procedural+skimage:2,") == ["builtin", "images", "procedural+skimage:2"]
    monkeypatch.chdir(tmp_path)
    code = sweep.main(["--sweep-dir", "s", "--cross-stimuli", "builtin,procedural,nowhere", "--episodes", "1"])
    assert code == 2 and "--cross-stimuli: stimulus folder 'nowhere' does not exist" in capsys.readouterr().err
    assert not (tmp_path / "s").exists()


def test_a_trials_cross_test_on_its_own_set_is_its_own_test(tiny_run):
    """The trial's test on another stimulus set (here the built-in one the tiny run was tested
    on, 1 stimulus) is aec_dist.evaluate's test: the run's final test of the same weights."""
    import json

    from aec_dist.learner import checkpoint

    ckpt = checkpoint.load(tiny_run.dir)
    out = trial.protocol(ckpt.config.replace(run_dir=str(tiny_run.dir)), 0, "builtin", 1)
    (cross,) = out["cross_tests"]
    assert cross.pop("stimuli") == "built-in" and out["cross_test"] is cross and "claims" not in out
    assert json.loads(json.dumps(cross)) == json.loads(json.dumps(trial.slim_test(tiny_run.own_test())))
