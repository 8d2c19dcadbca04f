"""Bad input to `python -m aec_dist.launch`, found before Ray starts: through the real entry
point (in this process), one line on stderr, exit 2, nothing of a run written."""

import subprocess
import sys

import pytest

from aec_dist import launch
from aec_dist.run import inputs


@pytest.fixture
def cwd(tmp_path, monkeypatch):
    (tmp_path / "empty").mkdir()
    (tmp_path / "truncated.pt").write_bytes(b"PK\x03\x04" + bytes(100))  # the start of a zip, cut short
    (tmp_path / "afile").write_text("not a folder\n")
    (tmp_path / "garbage.pem").write_text("-----BEGIN CERTIFICATE-----\nnot base64\n-----END CERTIFICATE-----\n")
    monkeypatch.chdir(tmp_path)
    return tmp_path


@pytest.mark.parametrize("flags,message", [
    (["--workers", "12", "--max-staleness", "8"], "would drop most gradients"),
    (["--resume", "nowhere/checkpoint.pt"], "no checkpoint at nowhere/checkpoint.pt"),
    (["--resume", "truncated.pt"], "truncated.pt is not a readable checkpoint (corrupt or truncated)"),
    (["--stimuli", "empty"], "holds no images"),
    (["--stimuli", "procedural:0+builtin"], "the shares > 0"),
    (["--workers", "0"], "workers must be > 0"),
    (["--seed", "-1"], "seed must be >= 0"),
    (["--shards", "9"], "shards must be in 1..7"),
    (["--grpc-token-file", "no-such-token"], "cannot read --grpc-token-file no-such-token: No such file or directory"),
    (["--grpc-token", "short"], "the control token of --grpc-token has 5 bytes: give at least 16"),
    (["--run-dir", "afile"], "--run-dir afile is not a folder (a file is in the way)"),
    (["--grpc-tls-cert", "nowhere.pem", "--grpc-tls-key", "garbage.pem"], "--grpc-tls-cert nowhere.pem: No such file"),
    (["--grpc-tls-cert", "garbage.pem", "--grpc-tls-key", "garbage.pem"], "not a PEM certificate chain and its "
                                                                           "private key"),
    (["--address", "127.0.0.1:1"], "cannot reach a Ray cluster at 127.0.0.1:1: Connection refused"),
])
def test_bad_input_is_one_line_and_exit_2_with_nothing_written(cwd, capsys, flags, message):
    code = launch.main([*flags, "--episodes", "4", *([] if "--run-dir" in flags else ["--run-dir", "run"]),
                        "--grpc-address", "127.0.0.1:0"])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and message in err, err
    assert not (cwd / "run" / "grpc_token").exists() and not (cwd / "run" / "run.json").exists()


@pytest.mark.parametrize("flags,message", [
    (["--reward", "newest"], "argument --reward: invalid choice: 'newest'"),
    (["--workers", "two"], "argument --workers: invalid int value: 'two'"),
    (["--no-such-flag"], "unrecognized arguments: --no-such-flag"),
])
def test_a_bad_flag_is_one_line_not_the_usage_block(flags, message, capsys):
    with pytest.raises(SystemExit) as exit:  # argparse's own exit, with its one line
        launch.main(flags)
    out = capsys.readouterr()
    assert exit.value.code == 2
    assert out.err.count("\n") == 1 and message in out.err and "(see --help)" in out.err and not out.out, out.err


def test_a_bad_flag_exits_2_from_the_command_line():
    """The same through `python -m` (main's code becomes the process's exit status)."""
    out = subprocess.run([sys.executable, "-m", "aec_dist.launch", "--workers", "two"], capture_output=True, text=True)
    assert out.returncode == 2 and out.stderr.count("\n") == 1 and "invalid int value: 'two'" in out.stderr, out.stderr


def test_reads_need_the_token_beyond_loopback_unless_opened():
    from aec_dist.config import Config

    wide = Config(grpc_address="0.0.0.0:50051")
    assert inputs.reads_need_the_token_beyond_loopback(wide, {}).grpc_read_token
    assert not inputs.reads_need_the_token_beyond_loopback(wide, {"grpc_read_token": False}).grpc_read_token
    assert not inputs.reads_need_the_token_beyond_loopback(Config(), {}).grpc_read_token  # the README's commands


def test_a_fresh_launch_into_a_folder_holding_a_checkpoint_is_refused(cwd, capsys):
    import gzip
    import shutil
    from pathlib import Path

    (cwd / "a").mkdir()
    with gzip.open(Path(__file__).parents[1] / "fixtures" / "checkpoint-9229e20.pt.gz") as src, \
            open(cwd / "a" / "checkpoint.pt", "wb") as out:
        shutil.copyfileobj(src, out)
    assert launch.main(["--run-dir", "a", "--grpc-address", "127.0.0.1:0"]) == 2
    assert "a already holds a checkpoint of an earlier run: continue it with --resume a" in capsys.readouterr().err
