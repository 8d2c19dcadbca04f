"""Training throughput and the parameter server's headroom.

    python -m benchmarks.distributed [--seconds S]

(c) episodes/s of `python -m aec_dist.launch` with 1 and 2 workers (embedded Ray, real
    batches of 200, no evaluation) against the single-process trainer, each measured
    over the same steady window after a warm-up;
(d) parameter-server gradients applied/s and weight-publish latency, against the rate
    the workers of (c) produce gradients;
(e) bytes moved per update: gradient and transitions in, weights out;
(h) --mode learner with 1 worker (its learner takes the other core) against --mode
    gradients with 1 and 2 workers, and the learner's updates/s alone: how many
    simulator workers one learner can feed;
(i) with --paper-replay only: the paper's 12 workers sharing the cores (--cpus-per-worker
    cores/12) against 2 workers.
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from aec_dist.config import Config
from benchmarks.common import proc_cpu_s, write_result

WARMUP_S = 25.0
EVAL_EVERY = 200
"""Evaluations in the measuring launch: often enough for a few in the window."""


def single_process_rate(seconds: float, threads: int = 2) -> float:
    from aec_dist.learner.trainer import Trainer

    trainer = Trainer(Config(torch_threads=threads, eval_every=0))
    try:
        end_warmup = time.perf_counter() + WARMUP_S
        while time.perf_counter() < end_warmup:
            trainer.train_episode()
        start, n = time.perf_counter(), 0
        while time.perf_counter() - start < seconds:
            trainer.train_episode()
            n += 1
        return n / (time.perf_counter() - start)
    finally:
        trainer.close()


def process_cpu_s() -> dict[str, float]:
    """CPU seconds so far of this machine's processes, summed by Ray actor class (from
    /proc: ray::SimulatorWorker, ray::Evaluator, ray::ParameterServer, ...) or command."""
    out: dict[str, float] = {}
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            cmd = (Path("/proc") / pid / "cmdline").read_bytes().split(b"\0")[0].decode(errors="replace")
            cpu = proc_cpu_s(pid)
        except OSError:
            continue
        name = cmd.split(".")[0] if cmd.startswith("ray::") else Path(cmd).name or "?"
        out[name] = out.get(name, 0.0) + cpu
    return out


def launch_rate(workers: int, seconds: float, eval_every: int = 0, mode: str = "gradients",
                cpus_per_worker: float = 1.0) -> dict:
    """Run a real launch, stop it with SIGINT, read the rate off its log's steady window;
    with eval_every, also the CPU seconds of each of its evaluations (/proc)."""
    with tempfile.TemporaryDirectory() as tmp:
        run = Path(tmp) / "run"
        proc = subprocess.Popen(
            [sys.executable, "-m", "aec_dist.launch", "--address", "local", "--workers", str(workers), "--episodes", "0",
             "--eval-every", str(eval_every), "--no-tensorboard", "--log-every", "1000", "--run-dir", str(run),
             "--grpc-address", "127.0.0.1:0", "--mode", mode, "--cpus-per-worker", str(cpus_per_worker)],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        log = run / "metrics.jsonl"
        deadline = time.time() + 180
        while not log.is_file() and time.time() < deadline and proc.poll() is None:
            time.sleep(0.5)
        time.sleep(WARMUP_S)
        cpu_start = process_cpu_s()
        time.sleep(seconds)
        cpu_end = process_cpu_s()
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=120)
        if proc.returncode != 0:
            raise RuntimeError(f"launch failed:\n{out}")
        lines = [json.loads(line) for line in log.open()]
    records = [r for r in lines if r.get("applied")]
    t0 = records[0]["time"] + WARMUP_S
    window = [r for r in records if t0 <= r["time"] <= t0 + seconds]
    span = window[-1]["time"] - window[0]["time"]
    per_worker = {w: sum(1 for r in window if r["worker"] == w) / span for w in range(workers)}
    staleness = [r["perf/staleness"] for r in window]
    cpu = {k: v - cpu_start.get(k, 0.0) for k, v in cpu_end.items() if v - cpu_start.get(k, 0.0) > 0.05}
    out = {"episodes_per_s": (len(window) - 1) / span, "per_worker_pushes_per_s": per_worker,
           "staleness_mean": float(np.mean(staleness)), "staleness_max": int(max(staleness)),
           "cpu_s_by_process": cpu, "window_s": seconds,
           **{f"{k}_mean": float(np.mean([r[f"perf/{k}"] for r in window if f"perf/{k}" in r]))
              for k in ("gradient_s", "episode_s", "sim_s", "act_s", "fetch_s", "reply_wait_s", "cycle_cpu_s",
                        "learner_update_s", "queue_s") if any(f"perf/{k}" in r for r in window)}}
    if eval_every:
        evals = [r for r in lines if "errors/test_pan" in r and t0 <= r["time"] <= t0 + seconds]
        out["evaluations_in_window"] = len(evals)
        out["eval_cpu_s_each"] = cpu.get("ray::Evaluator", 0.0) / max(1, len(evals))
        out["eval_wall_s_each"] = float(np.mean([r["perf/eval_s"] for r in evals])) if evals else 0.0
    return out


def server_capacity(pushes: int = 200) -> dict:
    """(d) A parameter server alone: how many gradients it applies per second, and how
    long publishing a new version takes (one ray.put of the weights)."""
    import ray

    from aec_dist.interfaces import Push
    from aec_dist.learner.networks import AECNet
    from aec_dist.param_server import actor as ps_actor

    ray.init(address="local", num_cpus=2, include_dashboard=False, logging_level="ERROR")
    try:
        with tempfile.TemporaryDirectory() as tmp:
            config = Config(run_dir=tmp, max_staleness=10**9, tensorboard=False, checkpoint_every=10**9)
            actor = ps_actor.create(config, "bench", "", ray.get_runtime_context().get_node_id())
            tag, _ = ray.get(actor.latest.remote())
            n = AECNet().n_params
            push = Push(worker=0, base=tag, gradient=np.full(n, 1e-6, np.float32),
                        magno=np.zeros((10, 2, 12, 32, 32), np.uint8), actions=np.zeros((10, 3), np.int64),
                        rewards=np.zeros((10, 3), np.float32), summary={"losses/ae_magno": 0.1})
            ref = ray.put(push)
            ray.get([actor.push.remote(ref) for _ in range(10)])  # warm-up
            start = time.perf_counter()
            ray.get([actor.push.remote(ref) for _ in range(pushes)])
            applied_per_s = pushes / (time.perf_counter() - start)
            latencies = []
            for _ in range(30):
                ray.get(actor.push.remote(ref))
                t = time.perf_counter()
                _, wref = ray.get(actor.latest.remote())  # a new version: one ray.put
                ray.get(wref[0])
                latencies.append(time.perf_counter() - t)
            ray.kill(actor)
            push_bytes = len(pickle.dumps(push, protocol=5))
            weights_bytes = n * 4
    finally:
        ray.shutdown()
    return {"applied_per_s": applied_per_s, "publish_and_fetch_latency_ms_median": float(np.median(latencies) * 1e3),
            "push_bytes": push_bytes, "gradient_bytes": n * 4, "weights_bytes": weights_bytes}


def run(seconds: float = 60.0) -> dict:
    stage = lambda what: print(f"  {what} (~{WARMUP_S + seconds:.0f} s) ...", flush=True)  # noqa: E731
    stage("single-process trainer")
    single = single_process_rate(seconds)
    launches = {}
    for w in (1, 2):
        stage(f"launch, {w} worker(s)")
        launches[w] = launch_rate(w, seconds)
    stage("launch, 2 workers with evaluations")
    launches["2+eval"] = launch_rate(2, seconds, eval_every=EVAL_EVERY)
    with_eval = launches["2+eval"]
    # at the default cadence: one evaluation per Config().eval_every episodes
    evals_per_s = with_eval["episodes_per_s"] / Config().eval_every
    eval_share = with_eval["eval_cpu_s_each"] * evals_per_s / (os.cpu_count() or 1)
    stage("learner mode, 1 worker")
    launches["learner-1"] = launch_rate(1, seconds, mode="learner")
    learner = launches["learner-1"]
    print("  parameter server alone ...", flush=True)
    server = server_capacity()
    produced = sum(launches[2]["per_worker_pushes_per_s"].values())
    per_worker = produced / 2
    return {
        "seconds": seconds, "single_process_episodes_per_s": single,
        "launch": {str(w): v for w, v in launches.items()},
        "speedup_1_worker": launches[1]["episodes_per_s"] / single,
        "speedup_2_workers": launches[2]["episodes_per_s"] / single,
        "eval_share_of_machine_at_default_cadence": eval_share,
        "learner_mode": {
            "episodes_per_s": learner["episodes_per_s"],
            "vs_gradients_1_worker": learner["episodes_per_s"] / launches[1]["episodes_per_s"],
            "vs_gradients_2_workers": learner["episodes_per_s"] / launches[2]["episodes_per_s"],
            "learner_updates_per_s_alone": 1.0 / learner["learner_update_s_mean"],
            # a worker with no gradient to compute plays one episode per (sim + act + fetch)
            "worker_episodes_per_s_alone": 1.0 / (learner["episode_s_mean"] + learner["fetch_s_mean"]),
        },
        "server": server, "workers_push_per_s": produced,
        "server_headroom": server["applied_per_s"] / produced,
        "workers_one_server_can_feed": server["applied_per_s"] / per_worker,
        "bytes_per_update": {"in": server["push_bytes"], "out": server["weights_bytes"],
                             "note": "in: one Push (gradient + the episode's transitions + summary); out: one "
                                     "weights fetch (in steady state each update is fetched once, by the next "
                                     "worker to start an episode)"},
    }


def paper_replay(seconds: float) -> dict:
    """(i) The paper's 12 workers (12 replay buffers) on this machine's cores, each reserving
    cores/12 CPUs, against 2 workers of 1 CPU: episodes/s, staleness, and each worker's rate."""
    cores = os.cpu_count() or 1
    share = int(cores / 12 * 10_000) / 10_000  # rounded down: 12 shares must fit the cores
    out = {}
    for workers, cpus in ((2, 1.0), (12, share)):
        print(f"  launch, {workers} workers of {cpus:g} CPU (~{WARMUP_S + seconds:.0f} s) ...", flush=True)
        out[str(workers)] = launch_rate(workers, seconds, cpus_per_worker=cpus)
    return {"seconds": seconds, "cores": cores, "launch": out,
            "ratio_12_vs_2": out["12"]["episodes_per_s"] / out["2"]["episodes_per_s"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--paper-replay", action="store_true",
                        help="only (i): 12 workers sharing the cores against 2 (writes distributed-12.json)")
    args = parser.parse_args()
    if args.paper_replay:
        r = paper_replay(args.seconds)
        for w in ("2", "12"):
            one = r["launch"][w]
            print(f"launch, {w} workers on {r['cores']} cores: {one['episodes_per_s']:.2f} episodes/s; staleness mean "
                  f"{one['staleness_mean']:.2f} max {one['staleness_max']}; per worker "
                  f"{np.mean(list(one['per_worker_pushes_per_s'].values())):.3f} episodes/s")
        print(f"12 workers vs 2: {r['ratio_12_vs_2']:.2f}x the episodes/s (baseline: 2 workers, same run)")
        print("wrote", write_result("distributed-12", r))
        return
    r = run(args.seconds)
    print(f"single-process trainer (2 threads): {r['single_process_episodes_per_s']:.2f} episodes/s (baseline)")
    for w in ("1", "2"):
        one = r["launch"][w]
        print(f"launch, {w} worker(s): {one['episodes_per_s']:.2f} episodes/s = "
              f"{r[f'speedup_{w}_worker' + ('s' if w == '2' else '')]:.2f}x; staleness mean {one['staleness_mean']:.2f} "
              f"max {one['staleness_max']}")
    lm = r["learner_mode"]
    print(f"learner mode, 1 worker + learner: {lm['episodes_per_s']:.2f} episodes/s = "
          f"{lm['vs_gradients_1_worker']:.2f}x gradients mode with 1 worker, {lm['vs_gradients_2_workers']:.2f}x with "
          f"2; the learner alone {lm['learner_updates_per_s_alone']:.2f} updates/s, a worker alone "
          f"{lm['worker_episodes_per_s_alone']:.2f} episodes/s: one CPU learner feeds "
          f"{lm['learner_updates_per_s_alone'] / lm['worker_episodes_per_s_alone']:.2f} workers")
    s = r["server"]
    print(f"parameter server: {s['applied_per_s']:.0f} gradients/s against {r['workers_push_per_s']:.2f}/s produced "
          f"by 2 workers = {r['server_headroom']:.0f}x headroom (~{r['workers_one_server_can_feed']:.0f} workers); "
          f"publish+fetch {s['publish_and_fetch_latency_ms_median']:.1f} ms")
    print(f"bytes per update: in {s['push_bytes'] / 1e6:.2f} MB, out {s['weights_bytes'] / 1e6:.2f} MB")
    print("wrote", write_result("distributed", r))


if __name__ == "__main__":
    os.environ.setdefault("RAY_DEDUP_LOGS", "0")
    main()
