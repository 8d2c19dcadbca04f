"""The committed gRPC code is exactly what protos/generate.py makes from the .proto."""

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_generated_code_is_up_to_date(tmp_path):
    spec = importlib.util.spec_from_file_location("generate", ROOT / "protos" / "generate.py")
    generate = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(generate)
    fresh = generate.generate(tmp_path)
    assert fresh, "no .proto found"
    for path in fresh:
        committed = ROOT / path.relative_to(tmp_path)
        assert committed.is_file(), f"{committed} is missing: run python protos/generate.py"
        assert committed.read_bytes() == path.read_bytes(), \
            f"{committed} differs from the .proto's output: run python protos/generate.py (never edit it)"


def test_a_full_status_maps_to_the_message_field_by_field():
    """to_proto without Ray or a server: every kind of field (scalars, maps, nested and
    repeated messages) arrives, and an open read hides the private parts."""
    from aec_dist.interfaces import CheckpointInfo, JointTest, Staleness, Status, TestErrors, Throughput, WorkerStatus
    from aec_dist.status_proto import to_proto

    joint = JointTest(mean=0.6, mean_4start=0.5, median=0.4, within_1=0.9, ci_lo=0.5, ci_hi=0.7)
    status = Status(run_id="r1", state="running", config={"run_dir": "/secret/run", "seed": 3, "grpc_token": "t"},
                    weight_version=7, updates_dropped={"stale": 2}, episodes=7, workers={
                        1: WorkerStatus(index=1, episodes=3), 0: WorkerStatus(index=0, state="stopped", episodes=4)},
                    throughput=Throughput(episodes_per_s=2.0), latest={"losses/ae_magno": 0.1},
                    latest_test=TestErrors(available=True, pan=0.6, episode=5, joints={"pan": joint}, stimuli=20),
                    staleness=Staleness(mean=1.5, max=3, bound=12, histogram={1: 4, 3: 1}),
                    last_checkpoint=CheckpointInfo(path="/secret/run/checkpoint.pt", version=5),
                    shard_versions=[7, 7], writer_error="disk full")
    msg = to_proto(status)
    assert (msg.run_id, msg.weight_version, msg.updates_dropped["stale"], msg.writer_error) == ("r1", 7, 2, "disk full")
    assert [(w.index, w.state, w.episodes) for w in msg.workers] == [(0, "stopped", 4), (1, "running", 3)]
    assert msg.latest_test.joints["pan"].ci_hi == 0.7 and msg.latest_test.stimuli == 20
    assert dict(msg.staleness.histogram) == {1: 4, 3: 1} and [b.staleness for b in msg.staleness.buckets] == [1, 3]
    assert list(msg.shard_versions) == [7, 7] and msg.latest["losses/ae_magno"] == 0.1
    assert msg.config["grpc_token"] == "<set>" and msg.config["run_dir"] == "/secret/run"
    assert msg.last_checkpoint.path.endswith("checkpoint.pt")
    open_read = to_proto(status, private=False)
    assert "secret" not in str(open_read) and open_read.last_checkpoint.version == 5
