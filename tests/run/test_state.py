"""The launcher's pure parts: worker health, the evaluation schedule, the run state."""

import pytest

from aec_dist.run_state import HEARTBEAT_LOST_S, CrashLoop, EvalSchedule, RunState, WorkerHealth


def table(workers):
    """A worker table as the parameter server's status gives it: index -> fields."""
    return {i: {"state": "running", "node": "n1", "pid": 100 + i, "restarts": 0, "heartbeat_age_s": 0.5,
                "restored_transitions": 0, **w} for i, w in workers.items()}


def test_a_dead_node_is_reported_once_even_after_its_worker_moved():
    health = WorkerHealth()
    assert health.update(table({0: {}}) | {1: {"node": "n2", "state": "running", "restarts": 0}},
                         {"n1", "n2"}, now=0) == []
    # n2 died and Ray already restarted worker 1 on n1 before this poll
    workers = table({0: {}}) | {1: {"node": "n1", "pid": 7, "restarts": 1, "state": "running",
                                       "restored_transitions": 90}}
    events = health.update(workers, {"n1"}, now=10)
    assert events[0].startswith("worker 1 lost: its node n2 died at")
    assert events[1].startswith("worker 1 back (restart 1, pid 7)") and "90 transitions" in events[1]
    assert workers[1]["last_loss"].startswith("its node n2 died")
    assert health.update(workers, {"n1"}, now=20) == []  # said once


def test_a_silent_worker_is_lost_then_back():
    health = WorkerHealth()
    health.update(table({0: {}}), {"n1"}, now=0)
    silent = table({0: {"heartbeat_age_s": HEARTBEAT_LOST_S + 1}})
    events = health.update(silent, {"n1"}, now=70)
    assert events == [f"worker 0 lost: no heartbeat for {HEARTBEAT_LOST_S + 1:.0f} s at " + events[0][-8:]]
    assert silent[0]["state"] == "lost"
    assert health.update(silent, {"n1"}, now=80) == []
    assert health.update(table({0: {}}), {"n1"}, now=90) == ["worker 0 back on node n1"]


def test_restarts_in_a_loop_fail_the_run():
    health = WorkerHealth(crash_loop_restarts=3, crash_loop_window_s=60)
    health.update(table({0: {}}), {"n1"}, now=0)
    health.update(table({0: {"restarts": 1}}), {"n1"}, now=10)
    health.update(table({0: {"restarts": 2}}), {"n1"}, now=100)  # the first one is out of the window
    health.update(table({0: {"restarts": 3}}), {"n1"}, now=120)
    with pytest.raises(CrashLoop, match="worker 0 restarted 3 times in 60 s"):
        health.update(table({0: {"restarts": 4}}), {"n1"}, now=130)


def test_evaluations_fall_due_one_at_a_time():
    schedule = EvalSchedule(500, episodes=0)
    assert not schedule.due(499, running=False)
    assert not schedule.due(510, running=True)  # one at a time
    assert schedule.due(510, running=False) and schedule.next == 1000
    assert not schedule.due(999, running=False) and schedule.due(1700, running=False) and schedule.next == 2000
    resumed = EvalSchedule(500, episodes=1200)
    assert resumed.next == 1500
    assert EvalSchedule(0).next is None and not EvalSchedule(0).due(10**6, running=False)


def test_run_state_keeps_the_first_stop_reason_and_checks_states():
    run = RunState()
    assert run.request_stop("SIGINT") and not run.request_stop("StopRun")
    run.set(state="running", status={"version": 3})
    snap = run.snapshot()
    assert snap["run_state"] == "running" and snap["stop_reason"] == "SIGINT" and snap["version"] == 3
    with pytest.raises(ValueError):
        run.set(state="sleeping")
