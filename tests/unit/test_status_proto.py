"""The status as the gRPC message (no server): what an open read sees of a run's paths and URIs,
and the token rules."""

import pytest

from aec_dist.interfaces import CheckpointInfo, Status
from aec_dist.status_proto import redact, to_proto
from aec_dist.tokens import TokenError, choose_token


def test_an_open_read_sees_no_path_or_uri_in_the_errors():
    status = Status(run_id="r", state="running", config={"run_dir": "/data/runs/exp1", "workers": 2},
                    storage_error="--storage s3://bucket/runs/x?endpoint_override=10.0.0.5:9000 now holds run ab",
                    writer_error="the run's log cannot be written ([Errno 28] No space left: '/data/runs/exp1/m.jsonl')",
                    stop_reason="the run's log cannot be written (/data/runs/exp1/metrics.jsonl)",
                    error="RayError: /home/me/secret/thing failed",
                    last_checkpoint=CheckpointInfo(path="/data/runs/exp1/checkpoint.pt", version=5, time=1.0,
                                                   error="version 5 not copied to gs://b/p: denied"))
    open_read, private = to_proto(status, private=False), to_proto(status, private=True)
    for field in ("storage_error", "writer_error", "stop_reason", "error"):
        text = getattr(open_read, field)
        assert "/data" not in text and "/home" not in text and "://" not in text and "10.0.0.5" not in text, text
        assert getattr(private, field) == getattr(status, field)
    assert open_read.storage_error == "--storage <uri> now holds run ab"
    assert open_read.writer_error == "the run's log cannot be written ([Errno 28] No space left: '<path>')"
    assert open_read.last_checkpoint.error == "version 5 not copied to <uri> denied"
    assert open_read.last_checkpoint.path == "<set>" and private.last_checkpoint.path == "/data/runs/exp1/checkpoint.pt"
    assert redact("ratio 1/2 and 3.5/4 stay, ./rel stays") == "ratio 1/2 and 3.5/4 stay, ./rel stays"


def test_a_given_token_shorter_than_16_bytes_is_refused(tmp_path, monkeypatch):
    monkeypatch.delenv("AEC_GRPC_TOKEN", raising=False)
    with pytest.raises(TokenError, match="has 5 bytes: give at least 16"):
        choose_token("short")
    (tmp_path / "t").write_text("x" * 15 + "\n")
    with pytest.raises(TokenError, match="--grpc-token-file has 15 bytes"):
        choose_token("", str(tmp_path / "t"))
    assert choose_token("y" * 16) == "y" * 16 and len(choose_token()) >= 32  # generated: 32 random bytes


def test_the_status_cli_refuses_to_send_a_token_in_plaintext_beyond_this_machine(tmp_path, capsys):
    from aec_dist import status
    from aec_dist.tokens import is_loopback

    token = tmp_path / "grpc_token"
    token.write_text("z" * 32 + "\n")
    for argv in (["--address", "10.1.2.3:50051", "--token-file", str(token)],
                 ["--address", "10.1.2.3:50051", "--token-file", str(token), "--resize", "3"]):
        with pytest.raises(SystemExit) as e:
            status.main(argv)
        assert e.value.code == 2
        assert "the token would cross the network to 10.1.2.3:50051 in plaintext" in capsys.readouterr().err
    assert is_loopback("127.0.0.1:50051") and is_loopback("[::1]:50051") and is_loopback("localhost:1")
    assert not is_loopback("0.0.0.0:50051") and not is_loopback("10.1.2.3:50051")
