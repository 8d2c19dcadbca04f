"""The parameter server's writer alone: checkpoints never ahead of the log, only the newest
snapshot waiting when saves are slower than the cadence, a stuck writer said, no record lost
to a value JSON cannot encode."""

import json
import threading
import time
from dataclasses import dataclass

from aec_dist.interfaces import PushRecord
from aec_dist.logs import read_jsonl
from aec_dist.param_server.recorder import Recorder


@dataclass
class Snap:
    version: int


def test_saves_slower_than_the_cadence_keep_only_the_newest_snapshot_and_a_stuck_writer_is_said(tmp_path):
    gate, saved = threading.Event(), []

    def save(snapshot):
        saved.append(snapshot.version)
        if snapshot.version == 5:
            gate.wait(30)  # a hung disk while version 5 is saved

    recorder = Recorder(tmp_path, "run", 0, restored=False, tensorboard=False, save=save)
    try:
        for step in range(1, 16):
            recorder.emit(PushRecord(step=step, values={"applied": True}, version=step,
                                     checkpoint=Snap(step) if step % 5 == 0 else None))
            if step == 5:
                deadline = time.time() + 10
                while saved != [5] and time.time() < deadline:
                    time.sleep(0.01)
        time.sleep(0.3)
        assert saved == [5] and recorder.superseded == 1  # 10 was replaced by 15 while 5 was being saved
        assert recorder._snapshot == Snap(15)  # one snapshot waits, not two
        assert "the log writer has been stuck for" in recorder.stuck(0.1) and recorder.stuck(60) == ""
        gate.set()
        assert recorder.drain(10)
        assert saved == [5, 15] and recorder.stuck(0.1) == ""  # 15 after its own record, never 10
        assert max(r["step"] for r in read_jsonl(tmp_path / "metrics.jsonl")) == 15
    finally:
        gate.set()
        recorder.close()


def test_a_value_json_cannot_encode_is_written_as_text_and_its_record_kept(tmp_path):
    recorder = Recorder(tmp_path, "run", 0, restored=False, tensorboard=False, save=lambda s: None)
    try:
        recorder.emit(PushRecord(step=1, values={"applied": True, "odd": object(), "x": 1.5}, version=1))
        assert recorder.drain(10)
    finally:
        recorder.close()
    (record,) = read_jsonl(tmp_path / "metrics.jsonl")
    assert record["x"] == 1.5 and record["odd"].startswith("<object object") and json.dumps(record)
