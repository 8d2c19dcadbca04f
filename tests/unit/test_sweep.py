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
