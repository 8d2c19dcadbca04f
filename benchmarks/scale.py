"""Load test of the real parameter server at scale.

    python -m benchmarks.scale [--workers 4,8,16,32,64] [--cycle-s 0.16] [--seconds 20]
                               [--servers background,inline,sharded] [--shards 3] [--wire fp32,bf16]

The real ParameterServer actor (real settings: JSONL, TensorBoard, Ray metrics, a
checkpoint every 500 updates) against N simulated workers, several per process
(threads in up to 8 generator actors). Each simulated worker does what a real one does,
minus the simulator and the gradient: it asks for the newest weights and fetches them
when the version is new, waits out the rest of one worker cycle (`--cycle-s`, default a
measured worker's cycle on this machine, benchmarks/results/cycle.json), waits for the
reply of its push in flight (at most one, as a real worker) and pushes a fresh,
real-size, real-format Push (a new gradient array and the episode's 10 transitions).

Per N and server variant: pushes offered per second (N / cycle), gradients applied per
second, drops by reason, staleness mean and p99, push latency p50/p99 (send to reply),
server CPU (cores), generator CPU, bytes/s in and out; and the knee: the N after which
applied/s stops growing (< 10 % more for twice the workers).

The load generator runs on the same machine as the server: on a small machine the
generators' own copying and serialisation compete with the server for the cores, so
the knee measured there is a lower bound of the server's (the table says how much CPU
each side used).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import threading
import time
import uuid

import numpy as np

from aec_dist.config import Config
from benchmarks.common import RESULTS, proc_cpu_s, write_result

GENERATORS_MAX = 8
WARMUP_S = 5.0


def default_cycle_s() -> float:
    """One worker cycle (play + gradient) as measured by benchmarks.cycle, else 0.16 s."""
    try:
        stages = json.loads((RESULTS / "cycle.json").read_text())["per_episode"]
        return float(sum(v for k, v in stages.items() if not k.endswith("_limit_s")))
    except (OSError, KeyError, ValueError, TypeError, AttributeError):
        return 0.16


class Generator:
    """Simulated workers, one thread each, against the server named `server_name`."""

    def __init__(self, server_name: str, wire: str, shards: int = 1):
        import ray

        from aec_dist.learner.networks import AECNet
        from aec_dist.param_server.shard import shard_spans
        from aec_dist.param_server.wire import encode_gradient

        self.server = ray.get_actor(server_name)
        net = AECNet()
        n = net.n_params
        rng = np.random.default_rng(0)
        self.base = encode_gradient((rng.standard_normal(n) * 1e-6).astype(np.float32), wire)
        self.magno = rng.integers(0, 256, (10, 2, 12, 32, 32), dtype=np.uint8)
        self.spans = shard_spans(shards, net) if shards > 1 else []  # a slice for each shard, as a worker puts them
        self.stats: dict[int, dict] = {}

    def pid(self) -> int:
        return os.getpid()

    def run(self, workers: list[int], cycle_s: float, seconds: float) -> dict[int, dict]:
        threads = [threading.Thread(target=self._worker, args=(i, cycle_s, seconds)) for i in workers]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        return self.stats

    def _worker(self, index: int, cycle_s: float, seconds: float) -> None:
        import ray

        from aec_dist.interfaces import Push
        from aec_dist.param_server.wire import fetch_weights

        stats = self.stats[index] = {"pushes": [], "fetches": 0, "latencies": []}
        tag, pending = None, None
        rng = np.random.default_rng(index)
        end = time.time() + seconds
        while time.time() < end:
            t0 = time.perf_counter()
            latest, ref = ray.get(self.server.latest.remote())
            if tag is None or latest.incarnation != tag.incarnation or latest.version > tag.version:
                fetch_weights(ref)  # the 4.5 MB fetch a real worker makes (from each shard, sharded)
                stats["fetches"] += 1
                tag = latest
            time.sleep(max(0.0, cycle_s - (time.perf_counter() - t0)))  # playing and computing
            if pending is not None:
                ray.get(pending)
            gradient = self.base.copy()  # a fresh array each time: serialisation is paid
            gradient[rng.integers(gradient.size)] += 1
            sharded = ({"gradient_refs": [ray.put(gradient[lo:hi]) for lo, hi in self.spans], "gradient_max": 1.0}
                       if self.spans else {})
            push = Push(worker=index, base=tag, gradient=None if self.spans else gradient, magno=self.magno.copy(),
                        actions=rng.integers(0, 11, (10, 3)), rewards=rng.standard_normal((10, 3), np.float32),
                        summary={"losses/ae_magno_fine": 0.1, "errors/train_pan": 1.0}, **sharded)
            sent = time.perf_counter()
            pending = self.server.push.remote(push)
            pending.future().add_done_callback(
                lambda _, sent=sent: stats["latencies"].append((time.time(), time.perf_counter() - sent)))
            stats["pushes"].append(time.time())
        if pending is not None:
            ray.get(pending)


def measure(n: int, variant: str, wire: str, cycle_s: float, seconds: float, shards: int = 3) -> dict:
    import ray

    from aec_dist.learner.networks import AECNet
    from aec_dist.param_server import actor as ps_actor

    with tempfile.TemporaryDirectory() as tmp:
        run_id = uuid.uuid4().hex[:8]
        shards = shards if variant == "sharded" else 1
        # the defaults: logs, TB, checkpoints
        config = Config(run_dir=tmp, workers=n, episodes=0, wire=wire, shards=shards)
        today = variant in ("background", "sharded")
        server = ps_actor.create(config, run_id, "", ray.get_runtime_context().get_node_id(), background_writes=today,
                           publish_interval_s=None if today else 0.0)
        status = ray.get(server.status.remote())
        generator_class = ray.remote(num_cpus=0)(Generator)
        k = min(n, GENERATORS_MAX)
        generators = [generator_class.remote(ps_actor.actor_name(run_id), wire, shards) for _ in range(k)]
        pids = ray.get([g.pid.remote() for g in generators])
        server_pids = [status.server_pid, *(shard["pid"] for shard in status.shards)]  # the shards' CPU counts too
        runs = [g.run.remote(list(range(i, n, k)), cycle_s, WARMUP_S + seconds) for i, g in enumerate(generators)]
        time.sleep(WARMUP_S)
        t1, s1 = time.time(), ray.get(server.status.remote())
        c1 = sum(proc_cpu_s(p) for p in server_pids), sum(proc_cpu_s(p) for p in pids)
        time.sleep(seconds)
        t2, s2 = time.time(), ray.get(server.status.remote())
        c2 = sum(proc_cpu_s(p) for p in server_pids), sum(proc_cpu_s(p) for p in pids)
        stats = {i: v for part in ray.get(runs) for i, v in part.items()}
        ray.get(server.close.remote())
        ray.kill(server)
        for g in generators:
            ray.kill(g)
    dt = t2 - t1
    applied = s2.updates_applied - s1.updates_applied
    drops = {k: s2.updates_dropped[k] - s1.updates_dropped[k] for k in s2.updates_dropped
             if s2.updates_dropped[k] - s1.updates_dropped[k]}
    hist = {int(k): v - s1.staleness.histogram.get(k, 0) for k, v in s2.staleness.histogram.items()}
    values = np.repeat(list(hist), [max(0, v) for v in hist.values()]) if hist else np.zeros(1)
    latencies = [lat for v in stats.values() for when, lat in v["latencies"] if t1 <= when <= t2]
    pushes = sum(sum(t1 <= t <= t2 for t in v["pushes"]) for v in stats.values())
    fetches_total = sum(v["fetches"] for v in stats.values())
    weights_bytes = AECNet().n_params * 4
    push_bytes = weights_bytes // (2 if wire == "bf16" else 1) + 10 * 2 * 12 * 32 * 32 + 10 * 3 * (8 + 4)
    handled = applied + sum(drops.values())
    return {
        "workers": n, "server": variant, "shards": shards, "wire": wire, "cycle_s": cycle_s, "seconds": dt,
        "offered_per_s": n / cycle_s, "pushed_per_s": pushes / dt, "applied_per_s": applied / dt,
        "applied_fraction": applied / handled if handled else 0.0,
        "rate_fraction": applied / dt / (n / cycle_s),
        "dropped": drops, "staleness_mean": float(values.mean()), "staleness_p99": float(np.percentile(values, 99)),
        "staleness_bound": s2.staleness.bound,
        "push_latency_ms_p50": float(np.percentile(latencies, 50) * 1e3) if latencies else None,
        "push_latency_ms_p99": float(np.percentile(latencies, 99) * 1e3) if latencies else None,
        "server_cpu_cores": (c2[0] - c1[0]) / dt, "generator_cpu_cores": (c2[1] - c1[1]) / dt,
        "bytes_in_per_s": handled * push_bytes / dt,
        "bytes_out_per_s": fetches_total / (WARMUP_S + seconds) * weights_bytes,
        "writer_backlog_end": s2.get("writer_backlog", 0),
    }


def wire_numerics(repeat: int = 3) -> dict:
    """bf16 on the wire against fp32, as the bf16 compute was measured (benchmarks.learner):
    the gradient of a real update (default precision) rounded to bf16 and decoded, its
    relative L2 difference and cosine to the fp32 one, for the autoencoders and critics."""
    from aec_dist.learner.networks import AECNet
    from aec_dist.learner.update import compute_gradients
    from aec_dist.param_server.wire import decode_gradient, encode_gradient
    from benchmarks.learner import batch_of

    net, rng = AECNet(), np.random.default_rng(0)
    out: dict[str, list[float]] = {}
    for _ in range(repeat):
        g, _ = compute_gradients(net, batch_of(rng), "auto")
        d = decode_gradient(encode_gradient(g, "bf16"), "bf16", g.shape)
        for part, sl in (("ae", slice(0, net.n_ae_params)), ("critic", slice(net.n_ae_params, None))):
            a, b = g[sl], d[sl]
            out.setdefault(f"{part}_relative_l2", []).append(float(np.linalg.norm(b - a) / np.linalg.norm(a)))
            out.setdefault(f"{part}_cosine", []).append(float(a @ b / np.linalg.norm(a) / np.linalg.norm(b)))
    return {k: float(np.mean(v)) for k, v in out.items()}


def knee(rows: list[dict]) -> int | None:
    """The N after which applied/s grows < 10 % for the next step in N (None: it kept growing)."""
    rows = sorted(rows, key=lambda r: r["workers"])
    for a, b in zip(rows, rows[1:]):
        if b["applied_per_s"] < 1.1 * a["applied_per_s"]:
            return a["workers"]
    return None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", default="4,8,16,32,64", help="comma-separated worker counts")
    parser.add_argument("--cycle-s", type=float, default=None, help="one worker cycle (default: measured)")
    parser.add_argument("--seconds", type=float, default=20.0, help="measured seconds per point (after 5 s warm-up)")
    parser.add_argument("--servers", default="background,inline,sharded",
                        help="server variants: background (the default server: writes off the gradient path, "
                             "versions published at most as often as a put takes), inline (the server before issue "
                             "14: writes on the gradient path, every version published), sharded (the default "
                             "server with --shards shards)")
    parser.add_argument("--shards", type=int, default=3, help="shards of the sharded variant (default 3)")
    parser.add_argument("--wire", default="fp32,bf16", help="gradient encodings to measure (with the first server)")
    parser.add_argument("--out", default="scale", help="result name under benchmarks/results/")
    args = parser.parse_args()
    counts = [int(x) for x in args.workers.split(",")]
    if not counts or min(counts) < 1:
        parser.error("--workers must be positive integers")
    cycle_s = args.cycle_s or default_cycle_s()
    variants = [(s, "fp32") for s in args.servers.split(",")]
    variants += [(variants[0][0], w) for w in args.wire.split(",") if w != "fp32"]
    import ray

    ray.init(address="local", num_cpus=max(counts) + 2, include_dashboard=False, logging_level="ERROR",
             namespace="aec_dist")
    rows = []
    try:
        print(f"cycle {cycle_s * 1e3:.0f} ms per worker; {os.cpu_count()} cores for server and generators together")
        print(f"{'server':10} {'wire':4} {'N':>4} {'offered/s':>9} {'applied/s':>9} {'rate':>5} {'applied':>7} "
              f"{'stale mean/p99':>14} {'latency p50/p99 ms':>18} {'server':>6} {'gen':>5} {'MB/s in/out':>12}")
        for server_variant, wire in variants:
            for n in counts:
                r = measure(n, server_variant, wire, cycle_s, args.seconds, args.shards)
                rows.append(r)
                lat = (f"{r['push_latency_ms_p50']:.0f}/{r['push_latency_ms_p99']:.0f}"
                       if r["push_latency_ms_p50"] is not None else "-")
                print(f"{server_variant:10} {wire:4} {n:4d} {r['offered_per_s']:9.1f} {r['applied_per_s']:9.1f} "
                      f"{r['rate_fraction']:5.2f} {r['applied_fraction']:7.3f} "
                      f"{r['staleness_mean']:7.2f}/{r['staleness_p99']:<6.0f} {lat:>18} "
                      f"{r['server_cpu_cores']:6.2f} {r['generator_cpu_cores']:5.2f} "
                      f"{r['bytes_in_per_s'] / 1e6:5.0f}/{r['bytes_out_per_s'] / 1e6:<6.0f}"
                      + (f"  dropped {r['dropped']}" if r["dropped"] else ""), flush=True)
    finally:
        ray.shutdown()
    knees = {f"{s}/{w}": knee([r for r in rows if (r["server"], r["wire"]) == (s, w)]) for s, w in variants}
    peaks = {f"{s}/{w}": max(r["applied_per_s"] for r in rows if (r["server"], r["wire"]) == (s, w))
             for s, w in variants}
    base = peaks.get("inline/fp32")
    for name in knees:
        ratio = f" = {peaks[name] / base:.2f}x inline/fp32" if base and name != "inline/fp32" else ""
        print(f"{name}: peak {peaks[name]:.1f} applied/s{ratio}; knee at N = {knees[name] or '> ' + str(max(counts))}")
    numerics = wire_numerics()
    print("bf16 wire vs fp32 (one update's gradient): " + ", ".join(f"{k} {v:.2e}" if "l2" in k else f"{k} {v:.6f}"
                                                                   for k, v in numerics.items()))
    print("wrote", write_result(args.out, {"cycle_s": cycle_s, "seconds": args.seconds, "rows": rows,
                                           "knee_workers": knees, "peak_applied_per_s": peaks,
                                           "bf16_wire_numerics": numerics}))


if __name__ == "__main__":
    main()
