"""The launcher's pure parts: worker health, the evaluation schedule, the run state."""

import pytest

from aec_dist.interfaces import Status, WorkerStatus
from aec_dist.run.state import HEARTBEAT_LOST_S, CrashLoop, EvalSchedule, RunState, ServerHealth, WorkerHealth


def table(workers):
    """A worker table as the parameter server's status gives it: index -> WorkerStatus."""
    return {i: WorkerStatus(**{"index": i, "state": "running", "node_id": "n1", "pid": 100 + i, "restarts": 0,
                               "heartbeat_age_s": 0.5, **w}) for i, w in workers.items()}


def test_a_dead_node_is_reported_once_even_after_its_worker_moved():
    health = WorkerHealth()
    assert health.update(table({0: {}, 1: {"node_id": "n2"}}), {"n1", "n2"}, now=0) == []
    # n2 died and Ray already restarted worker 1 on n1 before this poll
    workers = table({0: {}, 1: {"pid": 7, "restarts": 1, "restored_transitions": 90}})
    events = health.update(workers, {"n1"}, now=10)
    assert events[0].startswith("worker 1 lost: its node n2 died at")
    assert events[1].startswith("worker 1 back (restart 1, pid 7)") and "90 transitions" in events[1]
    assert workers[1].last_loss.startswith("its node n2 died")
    assert health.update(workers, {"n1"}, now=20) == []  # said once


def test_a_silent_worker_is_lost_then_back():
    health = WorkerHealth()
    health.update(table({0: {}}), {"n1"}, now=0)
    silent = table({0: {"heartbeat_age_s": HEARTBEAT_LOST_S + 1}})
    events = health.update(silent, {"n1"}, now=70)
    assert events == [f"worker 0 lost: no heartbeat for {HEARTBEAT_LOST_S + 1:.0f} s at " + events[0][-8:]]
    assert silent[0].state == "lost"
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
    slow = WorkerHealth(max_restarts=3)  # slow restarts: only the total budget catches them
    for k in range(3):
        slow.update(table({0: {"restarts": k}}), {"n1"}, now=1000 * k)
    with pytest.raises(CrashLoop, match="worker 0 restarted 3 times, its budget"):
        slow.update(table({0: {"restarts": 3}}), {"n1"}, now=3000)


def test_evaluations_fall_due_one_at_a_time():
    schedule = EvalSchedule(500, episodes=0)
    assert not schedule.due(499, running=False)
    assert not schedule.due(510, running=True)  # one at a time
    assert schedule.due(510, running=False) and schedule.next == 1000
    assert not schedule.due(999, running=False) and schedule.due(1700, running=False) and schedule.next == 2000
    resumed = EvalSchedule(500, episodes=1200)
    assert resumed.next == 1500
    assert EvalSchedule(0).next is None and not EvalSchedule(0).due(10**6, running=False)


def test_a_test_lost_with_a_stopped_run_is_taken_when_it_continues():
    # stopped at 2 055 with the test of 2 000 running; continued from the checkpoint at 2 000
    lost = EvalSchedule(500, episodes=2000, last_tested=1500)
    assert lost.next == 2000 and lost.due(2000, running=False) and lost.next == 2500
    assert EvalSchedule(500, episodes=2000, last_tested=2000).next == 2500  # it was recorded: nothing to redo
    assert EvalSchedule(500, episodes=2100, last_tested=2000).next == 2500
    assert EvalSchedule(500, episodes=581, last_tested=0).next == 581  # the first test (500) lost
    assert EvalSchedule(500, episodes=400, last_tested=0).next == 500  # none fell due yet
    assert EvalSchedule(500, episodes=2000).next == 2500  # another run's checkpoint: the schedule as it is
    assert EvalSchedule(0, episodes=2000, last_tested=0).next is None


def test_only_a_run_continuing_from_its_own_checkpoint_looks_for_lost_tests(tmp_path):
    from aec_dist.config import Config
    from aec_dist.interfaces import Status, TestErrors
    from aec_dist.run.evaluations import last_tested

    config = Config(run_dir=str(tmp_path / "run"))
    tested = TestErrors(available=True, episode=1500)
    own = Status(episodes=2000, restored_from=str(tmp_path / "run" / "checkpoint.pt"))
    assert last_tested(config, own, tested) == 1500
    assert last_tested(config, own, TestErrors()) == 0
    other = Status(episodes=2000, restored_from=str(tmp_path / "other" / "checkpoint.pt"))
    assert last_tested(config, other, tested) is None
    assert last_tested(config, Status(), TestErrors()) is None  # a fresh run


def test_run_state_keeps_the_first_stop_reason_and_checks_states():
    run = RunState()
    assert run.request_stop("SIGINT") and not run.request_stop("StopRun")
    run.set(state="running", status=Status(weight_version=3, state="running"))
    snap = run.snapshot()
    assert snap.state == "running" and snap.stop_reason == "SIGINT" and snap.weight_version == 3
    with pytest.raises(ValueError):
        run.set(state="sleeping")


def test_a_server_restart_is_one_line_and_a_restart_loop_fails_the_run():
    health = ServerHealth(crash_loop_restarts=3, crash_loop_window_s=60)
    first = Status(server_incarnation="a", weight_version=520, updates_dropped={"restart": 0})
    assert health.update(first, now=0) == []
    back = Status(server_incarnation="b", weight_version=500, server_restarts=1, server_pid=77,
                  restored_from="/runs/x/checkpoint.pt", updates_dropped={"restart": 2})
    assert health.update(back, now=10) == [
        "parameter server restarted (restart 1, pid 77) from the checkpoint at version 500: 20 updates lost since, "
        "2 pushes dropped (computed on the lost weights)"]
    assert health.update(back, now=11) == []  # said once
    health.update(Status(server_incarnation="c", weight_version=500, server_restarts=2), now=20)
    with pytest.raises(CrashLoop, match="the parameter server restarted 3 times in 60 s"):
        health.update(Status(server_incarnation="d", weight_version=500, server_restarts=3), now=30)


def test_slow_restarts_from_the_same_checkpoint_fail_the_run_and_so_does_the_restart_budget():
    """A server killed at every periodic save (an OOM on a full node) restarts from the same
    version every few minutes, never 5 in 300 s: 3 in a row from one version fail the run;
    restarts that make progress between them only count against the total budget."""
    health = ServerHealth(max_restarts=6)
    health.update(Status(server_incarnation="a", weight_version=700), now=0)
    for k, incarnation in enumerate("bc"):
        assert health.update(Status(server_incarnation=incarnation, weight_version=500, restored_version=500,
                                    server_restarts=k + 1), now=600 * (k + 1))
    with pytest.raises(CrashLoop, match="restarted 3 times in a row from the checkpoint at version 500, making no "
                                        "progress between"):
        health.update(Status(server_incarnation="d", weight_version=500, restored_version=500, server_restarts=3),
                      now=1800)
    health = ServerHealth(max_restarts=4)
    health.update(Status(server_incarnation="a", weight_version=0), now=0)
    for k, incarnation in enumerate("bcd"):  # each from a newer checkpoint: progress
        health.update(Status(server_incarnation=incarnation, weight_version=500 * (k + 1),
                             restored_version=500 * (k + 1)), now=600 * (k + 1))
    with pytest.raises(CrashLoop, match="restarted 4 times, its budget"):
        health.update(Status(server_incarnation="e", weight_version=2000, restored_version=2000), now=3000)


def test_a_size_the_servers_node_cannot_hold_is_refused_in_every_mode():
    from aec_dist.config import Config, ConfigError
    from aec_dist.run.placement import check_memory, free_memory

    check_memory(Config(mode="learner"), 2, available_bytes=8 * 2**30)  # ~0.2 GB of mirrors: fine
    with pytest.raises(ConfigError, match=r"keeps 11\.6 GiB of replay buffers .* more than half of its 8\.0 GiB free "
                                          r"memory: .*or --mode gradients"):
        check_memory(Config(mode="learner"), 100, available_bytes=8 * 2**30)
    check_memory(Config(), 100, available_bytes=16 * 2**30)  # gradients mode: 4.6 GiB of mirrors and copies
    with pytest.raises(ConfigError, match=r"--buffer-size 100000 keeps 9\.2 GiB"):  # the review's crash loop
        check_memory(Config(buffer_size=100_000), 2, available_bytes=8 * 2**30)
    assert 0 < free_memory() < 2**50


def test_a_resize_is_refused_until_the_run_trains():
    from aec_dist.config import Config
    from aec_dist.run.launcher import Launcher, ResizeError

    launcher = Launcher(Config())  # a resize while it starts could give two workers one index
    launcher.server = object()  # its server is up: only the run's state says no
    for state in ("starting", "stopping"):
        launcher.run.set(state=state)
        with pytest.raises(ResizeError, match=f"not training \\(it is {state}\\)"):
            launcher.resize(3)


def test_a_removed_worker_that_restarts_stays_removed():
    from aec_dist.param_server.workers import WorkerTable

    table = WorkerTable()
    table.register(1, "n1", 100, 0, 0)
    table.remove([1])
    table.register(1, "n1", 101, 0, 0)  # Ray restarted it before its removal finished
    assert table.view(0.0)[1].state == "removed" and table.view(0.0)[1].restarts == 1


def test_a_grow_whose_server_call_fails_releases_the_cpus_it_reserved():
    """A resize that reserved CPUs for new workers, then could not tell the server, gives the
    reservation back (all or nothing: no placement group leaks)."""
    from aec_dist.config import Config
    from aec_dist.run.launcher import Launcher

    class Pool:
        slots, removed, released = [0, 1], [], []

        def active(self):
            return [0, 1]

        def reserve(self, n):
            return [f"bundle-{k}" for k in range(n)]

        def release(self, reserved):
            self.released.append(reserved)

    class Server:
        class set_workers:  # noqa: N801 - as a Ray actor method reads
            @staticmethod
            def remote(*args):
                raise RuntimeError("the server is gone")

    launcher = Launcher(Config())
    launcher.pool, launcher.server = Pool(), Server()
    with pytest.raises(RuntimeError, match="the server is gone"):
        launcher._resize(3)
    assert launcher.pool.released == [["bundle-0"]]
