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

import os

# gRPC's C core logs an INFO line whenever Ray forks while a gRPC thread runs ("Other
# threads are currently calling into gRPC, skipping fork() handlers"): errors only, and
# no fork handlers (the launcher never uses gRPC in a child). Set before grpc is imported.
os.environ.setdefault("GRPC_VERBOSITY", "ERROR")
os.environ.setdefault("GRPC_ENABLE_FORK_SUPPORT", "false")

import fcntl
import json
import signal
import socket
import sys
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from aec_dist.config import (
    Config,
    ConfigError,
    build_parser,
    check_staleness_bound,
    config_from_args,
    staleness_bound,
    staleness_warning,
    worker_cpus,
)
from aec_dist.learner import checkpoint
from aec_dist.learner.update import NATIVE_BF16_ENV, PrecisionError, resolve_precision
from aec_dist.run_state import CrashLoop, EvalSchedule, RunState, WorkerHealth
from aec_dist.sim.head import JOINTS
from aec_dist.sim.stimuli import StimulusError, StimulusSet
from aec_dist.status_service import TOKEN_FILE, GrpcError, StatusServer, resolve_token
from aec_dist.storage import RunStorage, StorageError, is_uri

NAMESPACE = "aec_dist"
"""Ray namespace of every run's named actors (so other drivers and tools can find them)."""
STOP_TIMEOUT_S = 20.0
"""After a stop request, workers get this long to finish their episode before being killed."""
REMOVE_TIMEOUT_S = 60.0
"""A worker removed by a resize gets this long to finish its push before being killed."""
STATUS_TIMEOUT_S = 60.0
CHECKPOINT_TIMEOUT_S = 120.0


def final_eval_timeout(config: Config) -> float:
    """How long the final tests may take before the run gives up on them (the checkpoint is
    written first): generous, ~30 s per stimulus and weight set tested (a large test of 100
    stimuli takes ~11 min on a slow 2-core machine, ~4 with native bf16 and faster renders)."""
    weight_sets = 2 if config.ema_decay and config.eval_raw else 1
    return 600.0 + 30.0 * config.eval_large_stimuli * weight_sets
POLL_S = 1.0
"""How often the launcher refreshes the status (and the gRPC service's view of it)."""


class LaunchError(RuntimeError):
    """The run cannot start: the message says why and what to do."""


class ResizeError(ValueError):
    """A resize that cannot be done (bad count, no free CPU): the run goes on unchanged."""


MAX_WORKERS = 10_000


@dataclass
class WorkerSlot:
    """One worker actor of the run and the CPU reserved for it: a bundle of the start-up
    placement group (kept for the run: a removed start-up worker's CPU is reused first by
    a later resize), or a placement group of its own (added by a resize, removed with it)."""

    index: int
    actor: Any
    run_ref: Any
    placement_group: Any
    bundle: int
    own_group: bool
    removing_since: float | None = None


def check_inputs(config: Config) -> None:
    """Everything that can be checked before touching Ray, so bad input fails fast."""
    StimulusSet(config.stimuli)  # raises StimulusError naming the bad file
    resolve_precision(config.precision)  # raises PrecisionError for a bad AEC_NATIVE_BF16
    # (at launch, not in Config: an old checkpoint's config stays readable)
    check_staleness_bound(config.max_staleness, config.workers, config.mode)
    if config.storage:
        RunStorage(config.storage).check()  # raises StorageError
    own = Path(config.run_dir) / checkpoint.FILE_NAME
    if is_uri(config.resume):
        if own.exists():
            raise LaunchError(f"{config.run_dir} already holds a checkpoint: resuming from {config.resume} would "
                              f"replace it; choose another --run-dir")
        RunStorage(config.resume)  # a usable URI (its files are fetched once the run directory is ours)
    elif config.resume:
        checkpoint.load(config.resume, expected_layout=_layout())  # raises CheckpointError
    elif own.exists():
        raise LaunchError(f"{config.run_dir} already holds a checkpoint of an earlier run: continue it with "
                          f"--resume {config.run_dir}, or choose another --run-dir")


def absolute_paths(config: Config) -> Config:
    """Actors do not run in the launcher's working directory: give them absolute paths."""
    return config.replace(**{name: os.path.abspath(value) for name in ("run_dir", "resume", "stimuli", "storage",
                                                                       "grpc_token_file")
                             if (value := getattr(config, name)) and not is_uri(value)})


def _layout():
    from aec_dist.learner.networks import AECNet

    return AECNet().layout


def connect(address: str) -> tuple[str, str]:
    """Join the cluster at `address`, or a running local one, or start an embedded one.
    Returns (what happened, dashboard URL or "")."""
    import ray
    from ray.exceptions import AuthenticationError

    options: dict[str, Any] = {"namespace": NAMESPACE, "logging_level": "WARNING"}
    if (forced := os.environ.get(NATIVE_BF16_ENV)) is not None:  # the run's every process, on every node
        options["runtime_env"] = {"env_vars": {NATIVE_BF16_ENV: forced}}
    try:
        if address == "local":
            ctx = ray.init(address="local", **options)
            how = "started an embedded local Ray (--address local)"
        elif address:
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
    except Exception as e:  # noqa: BLE001 - ray.init raises plain Exceptions (e.g. a node start-up timeout)
        raise LaunchError(f"Ray did not start: {e}") from e
    return how, getattr(ctx, "dashboard_url", "") or ""


def with_learner_device(config: Config, node_gpus: float | None = None) -> Config:
    """Learner mode's device, resolved: the learner runs on the launcher's node (where the
    run directory is), so "auto" is cuda where this node has a GPU and this torch sees
    CUDA, else cpu; "cuda" on a node without either is refused. node_gpus: this node's
    GPUs (default: Ray's count for it)."""
    if config.mode != "learner" or config.learner_device == "cpu":
        return config
    import torch

    if node_gpus is None:
        import ray

        node = ray.get_runtime_context().get_node_id()
        node_gpus = next((n["Resources"].get("GPU", 0) for n in ray.nodes() if n["NodeID"] == node), 0)
    cuda = torch.cuda.is_available()
    if config.learner_device == "cuda" and not (node_gpus >= 1 and cuda):
        raise LaunchError("--learner-device cuda: " + (
            "this node has no GPU in Ray (the learner runs on the launcher's node: launch from a GPU node)"
            if node_gpus < 1 else f"torch {torch.__version__} sees no CUDA device (a CPU-only build?)"))
    return config.replace(learner_device="cuda" if node_gpus >= 1 and cuda else "cpu")


class Launcher:
    """The driver of one run: places and creates the actors, polls them (health, the
    evaluation schedule), answers the control calls, and stops them. Its state is a
    RunState (one lock, read by the gRPC service's threads)."""

    def __init__(self, config: Config, run_id: str | None = None, reserved: Any = None):
        self.config = config
        self.reserved = reserved
        """A placement group reserved for the run by its caller (a sweep's trial): bundle i is
        worker i's CPU, and in learner mode bundle `workers` is the server's; fixed size."""
        self.run_id = run_id or uuid.uuid4().hex[:12]
        self.run = RunState()
        self.health = WorkerHealth()
        self.evals: dict[str, EvalSchedule] = {}
        self.eval_pending: dict[str, Any] = {}
        self.evaluators: dict[str, Any] = {}
        """"periodic" (the curve, every eval_every) and "large" (every eval_large_every and at the end)."""
        self.server = self.placement_group = None
        self.slots: dict[int, WorkerSlot] = {}
        self.free_bundles: list[int] = []  # of the start-up placement group, from removed workers
        self.removed: list[int] = []
        self._slots_lock = threading.RLock()  # the gRPC thread resizes while the main thread polls
        self._resize_lock = threading.Lock()
        self._perturbation_seen = -1
        self._told = ""  # the server incarnation last told the worker count

    # --- start ---
    def start(self) -> None:
        import ray

        from aec_dist.actors import evaluator
        from aec_dist.param_server import server

        if self.reserved is None:  # (a sweep resolves its trials' device when it reserves their resources)
            self.config = with_learner_device(self.config)
        cfg = self.config
        cpus = ray.cluster_resources().get("CPU", 0)
        learner = server.learner_cpus(cfg)
        each = worker_cpus(cfg.cpus_per_worker)
        if self.reserved is None and cpus < cfg.workers * each + learner - 1e-9 and not cfg.wait_for_nodes:
            raise LaunchError(f"cannot place {cfg.workers} workers" + (f" and a {learner}-CPU learner" if learner
                                                                         else "")
                              + f": the cluster has {cpus:g} CPUs and each worker needs {each:g} (start more nodes, "
                              f"use --workers {max(1, int((cpus - learner) / each))}, share cores with "
                              f"--cpus-per-worker, or on an autoscaling cluster --wait-for-nodes)")
        node = ray.get_runtime_context().get_node_id()
        if not learner and self.reserved is None:
            self._place_workers()
        (Path(cfg.run_dir) / "run.json").write_text(json.dumps(
            {"run_id": self.run_id, "started": time.time(), "config": cfg.persistable()}, indent=1) + "\n")
        # in learner mode the server takes its CPUs on this node (the run directory's) first
        self.server = server.create(cfg, self.run_id, cfg.resume, node,
                                    bundle=(self.reserved, cfg.workers) if learner and self.reserved else None)
        try:
            status = ray.get(self.server.status.remote(), timeout=STATUS_TIMEOUT_S if not learner
                             else max(STATUS_TIMEOUT_S, cfg.placement_timeout_s))
        except ray.exceptions.GetTimeoutError:
            raise LaunchError(f"the learner could not start: it needs {learner} free CPU(s)"
                              + (" and a free GPU" if server.learner_gpus(cfg) else "")
                              + " on the launcher's node, where the run directory is") from None
        if learner and self.reserved is None:
            self._place_workers()
        self.run.set(status=status, status_time=time.time())
        name = server.actor_name(self.run_id)
        self.evaluators = {kind: evaluator.create(cfg, name, self.run_id, node, kind) for kind in ("periodic", "large")}
        for i in range(cfg.workers):
            self._add_worker(i, self.reserved or self.placement_group, i, own_group=False)
        episodes = status["counters"]["episodes"]
        self.evals = {"periodic": EvalSchedule(cfg.eval_every, episodes),
                      "large": EvalSchedule(cfg.eval_large_every, episodes)}

    def _place_workers(self) -> None:
        """Reserve a CPU per worker (spread over the nodes), or raise LaunchError."""
        import ray
        from ray.util.placement_group import placement_group, remove_placement_group

        cfg = self.config
        self.placement_group = placement_group([{"CPU": worker_cpus(cfg.cpus_per_worker)}] * cfg.workers,
                                               strategy="SPREAD")
        if not self.placement_group.wait(timeout_seconds=cfg.placement_timeout_s):
            free = ray.available_resources().get("CPU", 0)
            remove_placement_group(self.placement_group)
            self.placement_group = None
            raise LaunchError(f"could not place {cfg.workers} workers within {cfg.placement_timeout_s:.0f} s: "
                              f"{free:g} of {ray.cluster_resources().get('CPU', 0):g} CPUs are free (other jobs "
                              f"hold the rest)")

    def _add_worker(self, index: int, group, bundle: int, own_group: bool) -> None:
        from aec_dist.actors import worker
        from aec_dist.param_server import server

        actor = worker.create(self.config, index, server.actor_name(self.run_id), group, bundle, self.run_id)
        self.slots[index] = WorkerSlot(index, actor, actor.run.remote(), group, bundle, own_group)

    # --- resize (a control call: the gRPC service's thread) ---
    def resize(self, count: int) -> dict:
        """Add or remove workers while the run trains. New workers take new indices (so
        their own seed streams); removed ones are the newest, each stopping after its
        push in flight is handled (its next reply says stop). Raises ResizeError."""
        if not 1 <= count <= MAX_WORKERS:
            raise ResizeError(f"workers must be in [1, {MAX_WORKERS}], got {count}")
        if self.server is None or self.run.status.get("state") not in ("running", None):
            raise ResizeError("the run is not training (starting, or stopping)")
        if self.reserved is not None:
            raise ResizeError("this run's CPUs are a sweep trial's reservation: its worker count is fixed")
        try:
            check_staleness_bound(self.config.max_staleness, count, self.config.mode)
        except ConfigError as e:
            raise ResizeError(str(e)) from None
        with self._resize_lock:  # one resize at a time; polls go on while it waits for CPUs
            return self._resize(count)

    def _resize(self, count: int) -> dict:
        import ray

        with self._slots_lock:
            active = sorted(i for i, s in self.slots.items() if s.removing_since is None)
        before, added, removed = len(active), [], []
        reserved = self._reserve(count - before) if count > before else []  # all or nothing, before any starts
        with self._slots_lock:
            if count < before:
                removed = active[count - before:][::-1]
                for i in removed:
                    self.slots[i].removing_since = time.time()
                self.removed += removed
                # the removed ones push once more: the bound comes down when they are gone
                ray.get(self.server.set_workers.remote(len(self.slots), self.removed), timeout=STATUS_TIMEOUT_S)
            elif count > before:
                # the bound grows first, so the new workers' first pushes are not dropped as stale
                ray.get(self.server.set_workers.remote(len(self.slots) + len(reserved), self.removed),
                        timeout=STATUS_TIMEOUT_S)
                next_index = max([*self.slots, *self.removed, -1]) + 1
                for index, (group, bundle, own) in zip(range(next_index, next_index + len(reserved)), reserved):
                    self._add_worker(index, group, bundle, own_group=own)
                    added.append(index)
        text = f"resize: {before} -> {count} workers" + (f", added {added}" if added else "") + (
            f", removing {removed} after their push in flight" if removed else "")
        bound = staleness_bound(self.config.max_staleness, count)
        print(f"{text}; staleness bound {bound}" + (f"  {w}" if (w := staleness_warning(
            self.config.max_staleness, count)) else ""), flush=True)
        return {"workers": count, "added": added, "removed": removed, "staleness_bound": bound}

    def _reserve(self, needed: int) -> list[tuple[Any, int, bool]]:
        """A CPU for each of `needed` new workers: freed bundles of the start-up group first,
        then a placement group each. Raises ResizeError (reserving nothing) if they cannot
        all be had within placement_timeout_s (at once, without --wait-for-nodes, when the
        cluster's free CPUs are too few)."""
        import ray
        from ray.util.placement_group import placement_group, remove_placement_group

        with self._slots_lock:  # (only retirements add to them while this resize runs)
            reusable = min(needed, len(self.free_bundles))
        fresh = needed - reusable
        free = ray.available_resources().get("CPU", 0)
        total = ray.cluster_resources().get("CPU", 0)
        each = worker_cpus(self.config.cpus_per_worker)
        if fresh * each > free + 1e-9 and not self.config.wait_for_nodes:
            raise ResizeError(f"no CPU for {fresh} more workers: {free:g} of {total:g} CPUs are free (each worker "
                              f"needs {each:g}; on an autoscaling cluster launch with --wait-for-nodes)")
        groups = [placement_group([{"CPU": each}]) for _ in range(fresh)]
        deadline = time.time() + self.config.placement_timeout_s
        if not all(g.wait(timeout_seconds=max(0.0, deadline - time.time())) for g in groups):
            for g in groups:
                remove_placement_group(g)
            raise ResizeError(f"no CPU for {fresh} more workers within {self.config.placement_timeout_s:.0f} s "
                              f"({ray.available_resources().get('CPU', 0):g} of "
                              f"{ray.cluster_resources().get('CPU', 0):g} CPUs free)")
        with self._slots_lock:
            reused = self.free_bundles[:reusable]
            del self.free_bundles[:reusable]
        return [(self.placement_group, b, False) for b in reused] + [(g, 0, True) for g in groups]

    def _retire_finished(self) -> None:
        """Free the removed workers whose run ended (or that ignored the stop for too long)."""
        import ray
        from ray.util.placement_group import remove_placement_group

        with self._slots_lock:
            for i, slot in sorted(self.slots.items()):
                if slot.removing_since is None:
                    continue
                done = bool(ray.wait([slot.run_ref], timeout=0)[0])
                if not done and time.time() - slot.removing_since < REMOVE_TIMEOUT_S:
                    continue
                try:
                    played = ray.get(slot.run_ref) if done else None
                except ray.exceptions.RayError as e:  # it failed on its way out: it is removed all the same
                    played = f"failed: {type(e).__name__}"
                ray.kill(slot.actor, no_restart=True)
                if slot.own_group:
                    remove_placement_group(slot.placement_group)
                else:
                    self.free_bundles.append(slot.bundle)
                del self.slots[i]
                self.server.set_workers.remote(len(self.slots), self.removed)
                print(f"worker {i} removed: " + (f"stopped after its last push ({played} episodes in this process)"
                                                  if done else f"killed after {REMOVE_TIMEOUT_S:.0f} s without "
                                                  f"finishing its push"), flush=True)

    # --- watch ---
    def poll(self) -> dict:
        """Refresh the status, report worker losses and recoveries, start an evaluation
        when one is due. Raises a worker's own error, and CrashLoop."""
        import ray

        status = ray.get(self.server.status.remote(), timeout=STATUS_TIMEOUT_S)
        self._report_health(status)
        self.run.set(status=status, status_time=time.time())
        p = status["perturbation"]
        if p["index"] != self._perturbation_seen:
            if p["index"] >= 0:
                print(f"perturbation from episode {p['since']}: {p['text']}", flush=True)
            self._perturbation_seen = p["index"]
        self._retire_finished()
        with self._slots_lock:
            target = len(self.slots)  # the ones being removed still push
            runs = [s.run_ref for s in self.slots.values() if s.removing_since is None]
            if (status["workers_target"], status["incarnation"]) != (target, self._told):  # a restarted server
                self.server.set_workers.remote(target, self.removed)
                self._told = status["incarnation"]
        done, _ = ray.wait(runs, num_returns=len(runs), timeout=0)
        for ref in done:
            ray.get(ref)  # re-raises a worker's own exception
        for kind, schedule in self.evals.items():  # each kind on its own evaluator: a large test never delays
            pending = self.eval_pending.get(kind)  # the periodic curve
            if pending is not None and ray.wait([pending], timeout=0)[0]:
                ray.get(pending)
                pending = self.eval_pending[kind] = None
            if status["state"] == "running" and schedule.due(status["counters"]["episodes"], running=pending is not None):
                self.eval_pending[kind] = self.evaluators[kind].evaluate.remote(large=kind == "large")
        return status

    def finished(self) -> bool:
        return self.run.status.get("state") == "done"

    # --- control (also used by the gRPC service) ---
    def snapshot(self) -> dict:
        return {**self.run.snapshot(), "run_id": self.run_id, "config": self.config.persistable()}

    def curves(self, max_points: int) -> dict:
        import ray

        if self.server is None:
            return {"tests": [], "losses": []}
        return ray.get(self.server.curves.remote(max_points), timeout=STATUS_TIMEOUT_S)

    def request_checkpoint(self) -> dict:
        import ray

        if self.server is None:
            raise RuntimeError("the run has not started yet")
        return ray.get(self.server.save_checkpoint.remote(), timeout=CHECKPOINT_TIMEOUT_S)

    def request_stop(self, reason: str) -> None:
        self.run.request_stop(reason)

    # --- stop ---
    def stop(self, evaluate: bool) -> dict:
        """Stop the workers, write the final checkpoint, then (optionally) the final
        evaluation, bounded in time: a failed or hung evaluation loses nothing."""
        import ray

        ray.get(self.server.request_stop.remote(), timeout=STATUS_TIMEOUT_S)
        with self._slots_lock:
            runs = [s.run_ref for s in self.slots.values()]
        ray.wait(runs, num_returns=len(runs), timeout=STOP_TIMEOUT_S)
        ckpt = ray.get(self.server.save_checkpoint.remote(), timeout=CHECKPOINT_TIMEOUT_S)
        timeout = final_eval_timeout(self.config)
        pending = [ref for ref in self.eval_pending.values() if ref is not None]
        if pending:
            ray.wait(pending, num_returns=len(pending), timeout=STOP_TIMEOUT_S if not evaluate else timeout)
        if evaluate:  # the last periodic test (the curve's end) and the large one, side by side
            finals = {kind: e.evaluate.remote(large=kind == "large") for kind, e in self.evaluators.items()}
            try:
                tests = {kind: ray.get(ref, timeout=timeout) for kind, ref in finals.items()}
                self.run.set(final_test=tests["large"], final_periodic_test=tests["periodic"])
            except (ray.exceptions.RayError, TimeoutError) as e:
                print(f"final evaluation failed ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}); "
                      f"the checkpoint at version {ckpt['version']} is written", file=sys.stderr, flush=True)
        self.poll_quietly()
        return ckpt

    def emergency_checkpoint(self) -> dict | None:
        """After a failure: the server's checkpoint if it still answers, else None."""
        import ray

        if self.server is None:
            return None
        try:
            return ray.get(self.server.save_checkpoint.remote(), timeout=CHECKPOINT_TIMEOUT_S)
        except Exception:  # noqa: BLE001 - the run is failing already; say what is left
            return None

    def _report_health(self, status: dict) -> None:
        import ray

        alive = {n["NodeID"] for n in ray.nodes() if n["Alive"]}
        for line in self.health.update(status["workers"], alive):
            print(line, flush=True)

    def poll_quietly(self) -> None:
        """The last status of a run that is ending, with the worker events no poll saw yet
        (a worker that re-registered after the last poll)."""
        import ray

        try:
            status = ray.get(self.server.status.remote(), timeout=10)
            self.run.set(status=status, status_time=time.time())
            self._report_health(status)
        except Exception:  # noqa: BLE001 - the run is ending (a crash loop included); the last status stands
            pass

    def shutdown(self) -> None:
        import ray
        from ray.util.placement_group import remove_placement_group

        with self._slots_lock:
            slots = list(self.slots.values())
        for actor in [*(s.actor for s in slots), *self.evaluators.values()]:
            if actor is not None:
                ray.kill(actor, no_restart=True)
        for slot in slots:
            if slot.own_group:
                remove_placement_group(slot.placement_group)
        if self.server is not None:
            try:
                ray.get(self.server.close.remote(), timeout=10)
            except Exception:  # noqa: BLE001
                pass
            ray.kill(self.server, no_restart=True)
        if self.placement_group is not None:
            remove_placement_group(self.placement_group)


def drive(launcher: Launcher, on_status=None) -> tuple[bool, dict]:
    """Poll a started run until it is done or asked to stop (on_status sees each status),
    then stop it, with the final evaluation if it is done. Returns (done, checkpoint)."""
    run = launcher.run
    while not run.stop_reason and not launcher.finished():
        status = launcher.poll()
        if on_status is not None:
            on_status(status)
        time.sleep(POLL_S)
    completed = launcher.finished()
    run.set(state="stopping")
    ckpt = launcher.stop(evaluate=completed)
    run.set(state="done" if completed else "stopped")
    return completed, ckpt


def eta_text(episodes: int, target: int, start_episodes: int, elapsed: float) -> str:
    """Time left at this launch's mean rate so far (evaluations included)."""
    done = episodes - start_episodes
    if not target or done <= 0 or elapsed <= 0:
        return "ETA -"
    return f"ETA {max(0, target - episodes) / (done / elapsed) / 60:.1f} min"


def progress_printer(every_s: float, start: float, first: int):
    """An on_status for drive(): a progress line every every_s seconds."""
    last = [0.0]

    def on_status(status: dict) -> None:
        if time.time() - last[0] >= every_s:
            last[0] = time.time()
            print(progress_line(status, time.time() - start, first), flush=True)
    return on_status


def progress_line(status: dict, elapsed: float, start_episodes: int = 0) -> str:
    c, s, t = status["counters"], status["staleness"], status["throughput"]
    target = status["episodes_target"] or "inf"
    eta = eta_text(c["episodes"], status["episodes_target"], start_episodes, elapsed)
    dropped = sum(v for k, v in c.items() if k.startswith("dropped_"))
    workers = {i: w for i, w in status["workers"].items() if w["state"] != "removed"}
    running = sum(1 for w in workers.values() if w["state"] == "running")
    lost = [f"worker {i} lost ({w.get('last_loss', 'no heartbeat')})" for i, w in workers.items()
            if w["state"] == "lost"]
    test = status.get("tests")
    test_text = ("test@{} ".format(test["step"]) + " ".join(f"{j} {test[f'errors/test_{j}']:.2f}" for j in JOINTS)
                 if test else "test: pending")
    return (f"[{elapsed / 60:6.1f} min, {eta}] episodes {c['episodes']}/{target} ({t['episodes_per_s']:.2f}/s)  "
            f"version {status['version']} ({t['updates_per_s']:.2f} updates/s, {dropped} dropped)  "
            + (f"learner backlog {status.get('push_backlog', 0.0):.1f}  " if status.get("mode") == "learner"
               else f"staleness mean {s['mean']:.2f} max {s['max']}  ")
            + f"{test_text}  workers {running}/{len(workers)} running"
            + (": " + ", ".join(lost) if lost else ""))


class RunDirLock:
    """An exclusive lock on <run dir>/.launch.lock for the life of a launch, so that a
    second launch into a directory in use stops before it touches anything there (its
    token, logs, checkpoint). The OS drops the lock when the launcher dies, however."""

    def __init__(self, run_dir: str):
        Path(run_dir).mkdir(parents=True, exist_ok=True)
        self.path = Path(run_dir) / ".launch.lock"
        self._file = open(self.path, "a+")  # noqa: SIM115 - held until release()
        try:
            fcntl.flock(self._file, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self._file.seek(0)
            holder = self._file.read().strip() or "another process"
            self._file.close()
            raise LaunchError(f"{run_dir} is in use by a running launch ({holder}): stop it first, or choose "
                              f"another --run-dir") from None
        self._file.truncate(0)
        self._file.write(f"pid {os.getpid()} on {socket.gethostname()}\n")
        self._file.flush()

    def release(self) -> None:
        self._file.close()


def main(argv: list[str] | None = None) -> int:
    parser = build_parser("python -m aec_dist.launch", __doc__.strip().splitlines()[0])
    config = config_from_args(parser.parse_args(argv), parser)
    try:
        check_inputs(config)  # before absolute_paths, so errors name the paths as the user typed them
        lock = RunDirLock(config.run_dir)
    except (StimulusError, checkpoint.CheckpointError, LaunchError, StorageError, ConfigError, PrecisionError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if is_uri(config.resume):  # the run directory is ours now: fetch the run into it
        try:
            fetched = RunStorage(config.resume).download_run(Path(config.run_dir))
            checkpoint.load(config.run_dir, expected_layout=_layout())
        except Exception as e:  # noqa: BLE001 - a bad checkpoint, or any of pyarrow's errors
            print(f"error: cannot resume from {config.resume}: {e}", file=sys.stderr)
            lock.release()
            return 2
        print(f"fetched {', '.join(fetched)} from {config.resume}", flush=True)
        config = config.replace(resume=config.run_dir)
    try:
        return _run(absolute_paths(config))
    finally:
        lock.release()


def _run(config: Config) -> int:
    launcher = Launcher(config)
    stop_signals: list[int] = []

    def on_signal(signum, frame):
        if stop_signals:  # a second signal: no more waiting
            os._exit(130)
        stop_signals.append(signum)
        launcher.request_stop(signal.Signals(signum).name)

    # From the start: a Ctrl-C while Ray starts (seconds) stops the run once it is up.
    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    # The status service comes first: a taken port fails the launch before anything starts.
    try:
        token = resolve_token(config.run_dir, config.grpc_token, config.grpc_token_file)
    except OSError as e:
        print(f"error: cannot read --grpc-token-file {config.grpc_token_file}: {e.strerror}", file=sys.stderr)
        return 2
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
    code = 0
    start = time.time()
    run = launcher.run
    try:
        launcher.start()
        run.set(state="running")
        status = run.status
        where = ("workers compute gradients" + (f"; weights and Adam in {config.shards} shards" if config.shards > 1
                                                 else "") if config.mode == "gradients" else
                 f"learner mode: the parameter server computes every update on {config.torch_threads} CPU(s)"
                 + (" and a GPU" if launcher.config.learner_device == "cuda" else ""))
        arithmetic = (f"gradients in {resolve_precision(config.precision)} (--precision {config.precision}, as "
                      "resolved on this CPU)" if config.mode == "gradients" else
                      f"updates on {status['learner_device']} (--precision {config.precision}, --learner-device "
                      f"{config.learner_device})")
        if config.cpus_per_worker < 1:
            print(f"note: each worker reserves {worker_cpus(config.cpus_per_worker):g} CPU (--cpus-per-worker): the "
                  f"{config.workers} workers share {ray.cluster_resources().get('CPU', 0):g} CPUs' cores, each playing at "
                  "a fraction of one core's speed (more replay, not more episodes/s)", flush=True)
        print(f"run {launcher.run_id}: {config.workers} workers ({where}), run dir {config.run_dir}, {arithmetic}"
              + (f", resumed from {status['restored_from']} at version {status['version']}"
                 if status.get("restored_from") else "")
              + f", staleness bound {status['staleness']['bound']}"
              + (f"\n{w}" if (w := staleness_warning(config.max_staleness, config.workers)) else ""), flush=True)
        first = status["counters"]["episodes"]
        completed, ckpt = drive(launcher, progress_printer(config.log_every, start, first))
        elapsed = time.time() - start
        print(progress_line(run.status, elapsed, first))
        if run.final_test:
            t = run.final_test
            print(f"final test error (large test: {t['n_stimuli']} stimuli x {len(t['starts'])} starts, {t['weights']} "
                  "weights; 90 % interval): " + "  ".join(
                      f"{j} {t[j]:.3f} [{t['stats'][j]['ci_lo']:.2f}, {t['stats'][j]['ci_hi']:.2f}]" for j in JOINTS)
                  + f"  (version {t['version']}, episode {t['episode']})"
                  + ("; raw weights " + "  ".join(f"{j} {t['raw'][j]:.3f}" for j in JOINTS) if "raw" in t else ""))
        print(f"checkpoint: {ckpt['path']} (version {ckpt['version']})"
              + (f"; stopped by {run.stop_reason}" if run.stop_reason else ""), flush=True)
        played = run.status["counters"]["episodes"] - first
        print(f"{'done' if completed else 'stopped'}: {played} episodes in {elapsed / 60:.1f} min "
              f"({played / max(elapsed, 1e-9):.2f} episodes/s, evaluations included). Next: python -m "
              f"aec_dist.evaluate {config.run_dir} --out {config.run_dir}/report;  tensorboard --logdir "
              f"{config.run_dir};  continue: python -m aec_dist.launch --resume {config.run_dir} --run-dir "
              f"{config.run_dir} --episodes N", flush=True)
        if ckpt.get("error"):
            print(f"error: the final checkpoint failed ({ckpt['error']}); the one above is the last saved",
                  file=sys.stderr, flush=True)
            code = 1
    except (LaunchError, CrashLoop, ray.exceptions.RayError, TimeoutError) as e:
        # One path for every way a run can fail: say what happened, keep what can be kept.
        what = {LaunchError: "", CrashLoop: "the run is failing: "}.get(type(e), "an actor of the run failed: ")
        print(f"error: {what}{e}", file=sys.stderr, flush=True)
        run.set(state="failed", error=f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}")
        ckpt = launcher.emergency_checkpoint()
        print(f"checkpoint: {ckpt['path']} (version {ckpt['version']}): continue with --resume {config.run_dir}"
              if ckpt and ckpt.get("path") else "checkpoint: none written now (the parameter server did not answer); the last "
              "periodic one, if any, is in the run directory", file=sys.stderr, flush=True)
        code = 1
    finally:
        launcher.shutdown()
        grpc_server.stop()
        ray.shutdown()
    return code


if __name__ == "__main__":
    sys.exit(main())
