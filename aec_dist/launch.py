"""Launch a distributed, asynchronous training run (SPEC §8).

    python -m aec_dist.launch --workers N [--episodes E] [--reward new|old]
                              [--run-dir DIR] [--resume CKPT] [--address ADDR] ...

Joins a running Ray cluster (`ray start --head` on this machine, or --address) and,
when none runs, starts an embedded local Ray. Creates the parameter server, N simulator
workers (1 CPU each, spread over the cluster's nodes) and an evaluator; prints progress;
stops after E episodes with a final evaluation and checkpoint (E = 0: until stopped).
SIGINT/SIGTERM: final checkpoint, then a clean exit. Every flag is a field of
aec_dist.config.Config (see --help).
"""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
import time
import uuid
from pathlib import Path

from aec_dist.config import Config, build_parser, config_from_args
from aec_dist.learner import checkpoint
from aec_dist.learner.update import resolve_precision
from aec_dist.sim.head import JOINTS
from aec_dist.sim.stimuli import StimulusError, StimulusSet
from aec_dist.status_service import TOKEN_FILE, GrpcError, StatusServer, resolve_token

NAMESPACE = "aec_dist"
"""Ray namespace of every run's named actors (so other drivers and tools can find them)."""
PLACEMENT_TIMEOUT_S = 60.0
STOP_TIMEOUT_S = 20.0
"""After a stop request, workers get this long to finish their episode before being killed."""


class LaunchError(RuntimeError):
    """The run cannot start: the message says why and what to do."""


def check_inputs(config: Config) -> None:
    """Everything that can be checked before touching Ray, so bad input fails fast."""
    StimulusSet(config.stimuli)  # raises StimulusError naming the bad file
    own = Path(config.run_dir) / checkpoint.FILE_NAME
    if config.resume:
        checkpoint.load(config.resume, expected_layout=_layout())  # raises CheckpointError
    elif own.exists():
        raise LaunchError(f"{config.run_dir} already holds a checkpoint of an earlier run: continue it with "
                          f"--resume {config.run_dir}, or choose another --run-dir")


def absolute_paths(config: Config) -> Config:
    """Actors do not run in the launcher's working directory: give them absolute paths."""
    return config.replace(**{name: os.path.abspath(value) for name in ("run_dir", "resume", "stimuli")
                             if (value := getattr(config, name))})


def _layout():
    from aec_dist.learner.networks import AECNet

    return AECNet().layout


def connect(address: str) -> tuple[str, str]:
    """Join the cluster at `address`, or a running local one, or start an embedded one.
    Returns (what happened, dashboard URL or "")."""
    import ray
    from ray.exceptions import AuthenticationError

    options = {"namespace": NAMESPACE, "logging_level": "WARNING"}
    try:
        if address:
            ctx, how = ray.init(address=address, **options), f"joined the Ray cluster at {address}"
        else:
            try:
                ctx, how = ray.init(address="auto", **options), "joined the running Ray cluster"
            except ConnectionError:
                ctx = ray.init(address="local", **options)
                how = "started an embedded local Ray (no cluster was running)"
    except AuthenticationError as e:
        raise LaunchError(f"Ray refused the connection: {e}") from e
    except ConnectionError as e:
        raise LaunchError(f"cannot reach a Ray cluster at {address!r}: {e}") from e
    return how, getattr(ctx, "dashboard_url", "") or ""


class Launcher:
    """The driver of one run: creates the actors, watches them, stops them."""

    def __init__(self, config: Config, run_id: str | None = None):
        self.config = config
        self.run_id = run_id or uuid.uuid4().hex[:12]
        self.stop_reason = ""
        self.run_state = "starting"
        self.status: dict = {}
        self.status_time = 0.0
        self.eval_pending = None
        self.final_test: dict | None = None
        self._lock = threading.Lock()
        self.server = self.evaluator = self.placement_group = None
        self.workers: list = []
        self.runs: list = []
        self.losses: dict[int, str] = {}
        """Why each worker was last lost (kept after Ray reschedules it)."""
        self.worker_nodes: dict[int, set[str]] = {}
        """Every node each worker has run on, and those of them seen dead."""
        self.dead_nodes: dict[int, set[str]] = {}

    # --- start ---
    def start(self) -> None:
        import ray
        from ray.util.placement_group import placement_group, remove_placement_group

        from aec_dist.actors import evaluator, worker
        from aec_dist.param_server import server

        cfg = self.config
        cpus = ray.cluster_resources().get("CPU", 0)
        if cpus < cfg.workers:
            raise LaunchError(f"cannot place {cfg.workers} workers: the cluster has {cpus:g} CPUs and each "
                              f"worker needs 1 (start more nodes, or use --workers {int(cpus)})")
        self.placement_group = placement_group([{"CPU": 1}] * cfg.workers, strategy="SPREAD")
        if not self.placement_group.wait(timeout_seconds=PLACEMENT_TIMEOUT_S):
            free = ray.available_resources().get("CPU", 0)
            remove_placement_group(self.placement_group)
            self.placement_group = None
            raise LaunchError(f"could not place {cfg.workers} workers within {PLACEMENT_TIMEOUT_S:.0f} s: "
                              f"{free:g} of {cpus:g} CPUs are free (other jobs hold the rest)")
        Path(cfg.run_dir).mkdir(parents=True, exist_ok=True)
        (Path(cfg.run_dir) / "run.json").write_text(json.dumps(
            {"run_id": self.run_id, "started": time.time(), "config": cfg.to_dict()}, indent=1) + "\n")
        node = ray.get_runtime_context().get_node_id()
        self.server = server.create(cfg, self.run_id, cfg.resume, node)
        self.status = ray.get(self.server.status.remote())
        name = server.actor_name(self.run_id)
        self.evaluator = evaluator.create(cfg, name, self.run_id, node)
        self.workers = [worker.create(cfg, i, name, self.placement_group, self.run_id)
                        for i in range(cfg.workers)]
        self.runs = [w.run.remote() for w in self.workers]
        self.next_eval = self._next_multiple(self.status["counters"]["episodes"])

    def _next_multiple(self, episodes: int) -> int | None:
        k = self.config.eval_every
        return (episodes // k + 1) * k if k else None

    # --- watch ---
    def poll(self) -> dict:
        """Refresh the status (and start an evaluation when one is due). Raises if a
        worker failed with an error of its own (a crash is restarted by Ray instead)."""
        import ray

        status = ray.get(self.server.status.remote(), timeout=60)
        alive = {n["NodeID"] for n in ray.nodes() if n["Alive"]}
        for i, w in status["workers"].items():
            # Every node a worker ran on is remembered, so a node death is reported even when
            # Ray has already restarted the worker elsewhere before this poll saw it.
            seen = self.worker_nodes.setdefault(i, set())
            if w.get("node"):
                seen.add(w["node"])
            if w.get("node") and w["node"] not in alive:  # reported at once, not after the heartbeat timeout
                w["state"] = "lost"
            for node in sorted(seen - alive - self.dead_nodes.get(i, set())):
                self.dead_nodes.setdefault(i, set()).add(node)  # reported once
                self.losses[i] = f"its node {node[:12]} died at {time.strftime('%H:%M:%S')}"
                print(f"worker {i} lost: {self.losses[i]}", flush=True)
            if w["state"] == "lost" and w.get("node") in alive and not self.losses.get(i, "").startswith("no heartbeat"):
                self.losses[i] = f"no heartbeat for {w['heartbeat_age_s']:.0f} s at {time.strftime('%H:%M:%S')}"
                print(f"worker {i} lost: {self.losses[i]}", flush=True)
            if i in self.losses:
                w["last_loss"] = self.losses[i]
        with self._lock:
            self.status, self.status_time = status, time.time()
        done, _ = ray.wait(self.runs, num_returns=len(self.runs), timeout=0)
        for ref in done:
            ray.get(ref)  # re-raises a worker's own exception
        if self.eval_pending is not None and ray.wait([self.eval_pending], timeout=0)[0]:
            ray.get(self.eval_pending)
            self.eval_pending = None
        episodes = status["counters"]["episodes"]
        if self.next_eval is not None and episodes >= self.next_eval and self.eval_pending is None \
                and status["state"] == "running":
            self.eval_pending = self.evaluator.evaluate.remote()
            self.next_eval = self._next_multiple(episodes)
        return status

    def finished(self) -> bool:
        return self.status.get("state") == "done"

    # --- control (also used by the gRPC service) ---
    def snapshot(self) -> dict:
        with self._lock:
            return {**self.status, "run_id": self.run_id, "run_state": self.run_state,
                    "config": self.config.to_dict(), "status_time": self.status_time,
                    "stop_reason": self.stop_reason, "final_test": self.final_test}

    def curves(self, max_points: int) -> dict:
        import ray

        if self.server is None:
            return {"tests": [], "losses": []}
        return ray.get(self.server.curves.remote(max_points), timeout=60)

    def request_checkpoint(self) -> dict:
        import ray

        if self.server is None:
            raise RuntimeError("the run has not started yet")
        return ray.get(self.server.save_checkpoint.remote(), timeout=120)

    def request_stop(self, reason: str) -> None:
        if not self.stop_reason:
            self.stop_reason = reason

    # --- stop ---
    def stop(self, evaluate: bool) -> dict:
        """Stop the workers, optionally evaluate, write the final checkpoint."""
        import ray

        ray.get(self.server.request_stop.remote())
        ray.wait(self.runs, num_returns=len(self.runs), timeout=STOP_TIMEOUT_S)
        if self.eval_pending is not None:
            ray.wait([self.eval_pending], timeout=STOP_TIMEOUT_S if not evaluate else None)
        if evaluate:
            self.final_test = ray.get(self.evaluator.evaluate.remote())
        ckpt = ray.get(self.server.save_checkpoint.remote(), timeout=120)
        self.poll_quietly()
        return ckpt

    def poll_quietly(self) -> None:
        import ray

        try:
            self.status = ray.get(self.server.status.remote(), timeout=10)
        except Exception:  # noqa: BLE001 - the run is ending; the last status stands
            pass

    def shutdown(self) -> None:
        import ray
        from ray.util.placement_group import remove_placement_group

        for actor in [*self.workers, self.evaluator]:
            if actor is not None:
                ray.kill(actor, no_restart=True)
        if self.server is not None:
            try:
                ray.get(self.server.close.remote(), timeout=10)
            except Exception:  # noqa: BLE001
                pass
            ray.kill(self.server, no_restart=True)
        if self.placement_group is not None:
            remove_placement_group(self.placement_group)


def progress_line(status: dict, elapsed: float) -> str:
    c, s, t = status["counters"], status["staleness"], status["throughput"]
    target = status["episodes_target"] or "inf"
    dropped = sum(v for k, v in c.items() if k.startswith("dropped_"))
    workers = status["workers"]
    running = sum(1 for w in workers.values() if w["state"] == "running")
    lost = [f"worker {i} lost ({w.get('last_loss', 'no heartbeat')})" for i, w in workers.items()
            if w["state"] == "lost"]
    test = status.get("tests")
    test_text = ("test@{} ".format(test["step"]) + " ".join(f"{j} {test[f'errors/test_{j}']:.2f}" for j in JOINTS)
                 if test else "test: pending")
    return (f"[{elapsed / 60:6.1f} min] episodes {c['episodes']}/{target} ({t['episodes_per_s']:.2f}/s)  "
            f"version {status['version']} ({t['updates_per_s']:.2f} updates/s, {dropped} dropped)  "
            f"staleness mean {s['mean']:.2f} max {s['max']}  {test_text}  workers {running}/{len(workers)} running"
            + (": " + ", ".join(lost) if lost else ""))


def main(argv: list[str] | None = None) -> int:
    parser = build_parser("python -m aec_dist.launch", __doc__.strip().splitlines()[0])
    config = config_from_args(parser.parse_args(argv), parser)
    try:
        check_inputs(config)  # before absolute_paths, so errors name the paths as the user typed them
    except (StimulusError, checkpoint.CheckpointError, LaunchError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    config = absolute_paths(config)
    launcher = Launcher(config)
    # The status service comes first: a taken port fails the launch before anything starts.
    token = resolve_token(config.run_dir, config.grpc_token)
    grpc_server = StatusServer(launcher, config.grpc_address, token)
    try:
        grpc_server.start()
    except GrpcError as e:
        print(f"error: {e} (choose another --grpc-address)", file=sys.stderr)
        return 2
    try:
        how, dashboard = connect(config.address)
    except LaunchError as e:
        print(f"error: {e}", file=sys.stderr)
        grpc_server.stop()
        return 1
    import ray

    grpc_address = f"{config.grpc_address.rpartition(':')[0]}:{grpc_server.port}"  # the bound port (if :0)
    print(f"aec_dist: {how}; {ray.cluster_resources().get('CPU', 0):g} CPUs; status on "
          f"grpc://{grpc_address} (python -m aec_dist.status --address {grpc_address}), "
          f"control token in {Path(config.run_dir) / TOKEN_FILE}", flush=True)
    print(f"Ray dashboard: http://{dashboard} (token auth: log in with the token `ray get-auth-token` prints)"
          if dashboard else "Ray dashboard: not running", flush=True)
    stop_signals: list[int] = []

    def on_signal(signum, frame):
        if stop_signals:  # a second signal: no more waiting
            os._exit(130)
        stop_signals.append(signum)
        launcher.request_stop(signal.Signals(signum).name)

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    code = 0
    start = time.time()
    try:
        launcher.start()
        launcher.run_state = "running"
        print(f"run {launcher.run_id}: {config.workers} workers, run dir {config.run_dir}, gradients in "
              f"{resolve_precision(config.precision)} (--precision {config.precision}, as resolved on this CPU)"
              + (f", resumed from {launcher.status['restored_from']} at version {launcher.status['version']}"
                 if launcher.status.get("restored_from") else ""), flush=True)
        last_print = 0.0
        while not launcher.stop_reason and not launcher.finished():
            status = launcher.poll()
            if time.time() - last_print >= config.log_every:
                last_print = time.time()
                print(progress_line(status, time.time() - start), flush=True)
            time.sleep(0.5)
        completed = launcher.finished()
        launcher.run_state = "stopping"
        ckpt = launcher.stop(evaluate=completed)
        launcher.run_state = "done" if completed else "stopped"
        print(progress_line(launcher.status, time.time() - start))
        if launcher.final_test:
            t = launcher.final_test
            print("final test error: " + "  ".join(f"{j} {t[j]:.3f}" for j in JOINTS)
                  + f"  (version {t['version']}, episode {t['episode']})")
        print(f"checkpoint: {ckpt['path']} (version {ckpt['version']})"
              + (f"; stopped by {launcher.stop_reason}" if launcher.stop_reason else ""), flush=True)
    except LaunchError as e:
        print(f"error: {e}", file=sys.stderr)
        launcher.run_state, code = "failed", 1
    except ray.exceptions.RayTaskError as e:
        print(f"error: an actor of the run failed:\n{e}", file=sys.stderr)
        launcher.run_state, code = "failed", 1
    finally:
        launcher.shutdown()
        grpc_server.stop()
        ray.shutdown()
    return code



if __name__ == "__main__":
    sys.exit(main())
