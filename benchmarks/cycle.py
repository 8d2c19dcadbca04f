"""One worker cycle, stage by stage, each against its own physical limit measured in the same run.

    python -m benchmarks.cycle

Stages (one process, one torch thread, as a worker runs):
- play: the simulator step (joints, screen, render, retina) against the bare two-eye
  render, and one look of the networks (acting and the reward's losses) against its GEMM
  work at the fp32 GEMM peak (acting is fp32);
- gradient: the whole update (batch 200 from a full replay buffer), its GEMMs (profiled
  inside the real update) against their work at the GEMM peak on the update's own shapes,
  the rest against the bytes its elementwise passes move at the measured memory bandwidth;
- push: pickling a real Push (out-of-band buffers, as Ray does) and ray.put of it, against
  a memcpy of the same bytes;
- weight fetch: ray.get of a published Weights plus loading it into the net, against a
  memcpy of 4.5 MB.

The evaluator's share of the machine over a run is measured by `benchmarks.distributed`
(process CPU times of a real launch).
"""

from __future__ import annotations

import pickle
import statistics
import time

import numpy as np
import torch

from aec_dist.config import Config
from aec_dist.interfaces import Push
from aec_dist.learner.agent import Agent
from aec_dist.learner.networks import GRID, init_weights, make_network
from aec_dist.learner.precision import resolve_precision
from aec_dist.learner.replay import ReplayBuffer
from aec_dist.learner.update import compute_gradients
from aec_dist.sim import BinocularHeadEnv
from benchmarks.common import timed, write_result
from benchmarks.learner import BATCH, autoencoder_gflop, gemm_peak, update_gflop

GEMM_OPS = ("aten::mm", "aten::addmm", "aten::mkldnn_convolution", "aten::convolution_backward", "aten::bmm")


def memory_bandwidth(mib: int = 64) -> float:
    """GB/s of a large copy (bytes read + written), the bound of a pass over memory."""
    src = torch.empty(mib * 2**18)
    dst = torch.empty_like(src)
    dst.copy_(src)
    t = min(timed(lambda: dst.copy_(src), 3) for _ in range(3))
    return 2 * src.numel() * 4 / t / 1e9


def look_gflop(batch: int = 1) -> float:
    """The autoencoders' forward GEMMs of one look (49 patches per observation, counted on
    the network; the critics add ~10 %, not counted)."""
    return autoencoder_gflop(batch=batch, backward=False)


def elementwise_bytes(batch: int, dtype_bytes: int, network: str = "spec") -> float:
    """Bytes the fused update's non-GEMM passes move (read + written), per autoencoder (its
    layer sizes read off the network) and chunk of n rows: x from uint8 (1 + d per element,
    magno's), err initialised from x (2d), the norm of err (d), LeakyReLU on a1 and the
    codes in place (2d each), their backward (3d each), the bias broadcasts (d)."""
    with torch.device("meta"):
        net = make_network(network)
    n = batch * GRID * GRID
    total = 0.0
    for name, ae in net.ae.items():
        k, h, c = ae.enc1.in_features, ae.enc1.out_features, ae.enc2.out_features + 1
        total += n * (k * (1 + dtype_bytes) * name.startswith("magno") + k * 3 * dtype_bytes
                      + (h + c) * 6 * dtype_bytes)
    return total


def update_profile(net, batch: dict, precision: str, repeat: int = 5) -> dict:
    """The update's wall time, and its GEMM time profiled inside it."""
    times = [timed(lambda: compute_gradients(net, batch, precision), 1) for _ in range(repeat)]
    from torch.profiler import profile

    with profile() as prof:
        for _ in range(3):
            compute_gradients(net, batch, precision)
    events = prof.key_averages()
    gemm = sum(e.self_cpu_time_total for e in events if e.key in GEMM_OPS) / 3 / 1e6
    total_profiled = sum(e.self_cpu_time_total for e in events) / 3 / 1e6
    median = statistics.median(times)
    # the profiler's own overhead inflates every op a little: share the wall time out
    gemm_share = gemm / total_profiled
    return {"update_s": median, "gemm_s": median * gemm_share, "rest_s": median * (1 - gemm_share)}


def run() -> dict:
    torch.set_num_threads(1)
    precision = resolve_precision("auto")
    dtype = torch.bfloat16 if precision == "bf16" else torch.float32
    print(f"  memory bandwidth and GEMM peaks ({precision}) ...", flush=True)
    bandwidth = memory_bandwidth()
    peak = gemm_peak(dtype)
    peak32 = gemm_peak(torch.float32)
    config = Config(seed=0)
    env = BinocularHeadEnv(config)
    env.reset(seed=0)
    print("  simulator and looks ...", flush=True)
    bare = timed(lambda: env.scene.render(env.head.state, env.distance), 200)
    rng = np.random.default_rng(0)
    steps = 500
    t = time.perf_counter()
    for i in range(steps):
        if i % config.episode_length == 0:
            env.reset()
        env.step(rng.integers(0, 9, size=3))
    step_s = (time.perf_counter() - t) / steps
    net, _ = init_weights(0)
    agent = Agent(net)
    magno = env.magno()
    look_s = timed(lambda: agent.look(magno), 200)
    print("  a full replay buffer, then the update ...", flush=True)
    # a full replay buffer of real transitions
    buffer = ReplayBuffer(config.buffer_size, patches=True)
    while len(buffer) < config.buffer_size:
        env.reset()
        states = []
        for _ in range(config.episode_length):
            states.append(env.magno().copy())
            env.step(rng.integers(0, 9, size=3))
        buffer.add(np.stack(states), np.zeros((10, 3), np.int64), rng.normal(size=(10, 3)).astype(np.float32))
    env.close()
    batch = buffer.sample(rng, BATCH)
    sample_s = timed(lambda: buffer.sample(rng, BATCH), 20)
    update = update_profile(net, batch, precision)
    gflop = update_gflop() * len(batch["counts"]) / BATCH  # repeated draws are computed once
    rest_bytes = elementwise_bytes(len(batch["counts"]), 2 if precision == "bf16" else 4)
    grad, _ = compute_gradients(net, batch, precision)
    print("  push and weight fetch ...", flush=True)
    push = Push(worker=0, base=None, gradient=grad, magno=batch["magno"][:10], actions=batch["actions"][:10],
                rewards=batch["rewards"][:10], summary={"losses/x": 0.0})
    pickle_s = timed(lambda: pickle.dumps(push, protocol=5, buffer_callback=lambda b: None), 50)
    push_bytes = grad.nbytes + push.magno.nbytes
    push_memcpy_s = _memcpy_s(np.concatenate([grad.view(np.uint8), push.magno.reshape(-1)]))
    weights_memcpy_s = _memcpy_s(grad)
    ray_part = _ray_transfer(push, net)
    episode = config.episode_length
    frames = episode + 2  # a reset renders the two frames of the first magno input
    looks = episode + 1
    return {
        "precision": precision, "memory_bandwidth_gb_s": bandwidth,
        "gemm_peak_gflop_s": peak, "fp32_gemm_peak_gflop_s": peak32,
        "bare_two_eye_render_s": bare, "sim_step_s": step_s,
        "look_s": look_s, "look_gemm_limit_s": look_gflop() / peak32,
        "sample_s": sample_s, **update,
        "update_gemm_limit_s": gflop / peak, "update_rest_limit_s": rest_bytes / bandwidth / 1e9,
        "pickle_push_s": pickle_s, "push_bytes": push_bytes, "push_memcpy_s": push_memcpy_s,
        **ray_part, "weights_memcpy_s": weights_memcpy_s,
        "per_episode": {
            "sim_s": step_s * episode, "sim_limit_s": bare * frames,
            "act_s": look_s * looks, "act_limit_s": look_gflop() / peak32 * looks,
            "gradient_s": update["update_s"] + sample_s,
            "gradient_limit_s": gflop / peak + rest_bytes / bandwidth / 1e9,
            "push_s": pickle_s + ray_part["ray_put_push_s"], "push_limit_s": push_memcpy_s,
            "fetch_s": ray_part["fetch_weights_s"], "fetch_limit_s": weights_memcpy_s,
        },
    }


def _memcpy_s(a: np.ndarray) -> float:
    """A copy of `a` into a fresh array: what moving its bytes costs at the least."""
    return timed(lambda: np.copyto(np.empty_like(a), a), 50)


def _ray_transfer(push: Push, net) -> dict:
    """ray.put of a Push, and a weights fetch as a worker makes it (get + load into the net)."""
    import ray

    from aec_dist.learner.networks import Weights

    ray.init(address="local", num_cpus=1, include_dashboard=False, logging_level="ERROR")
    try:
        put_s = timed(lambda: ray.put(push), 30)
        weights = Weights(version=1, flat=net.get_flat())
        refs = [ray.put(weights) for _ in range(31)]
        it = iter(refs)
        fetch_s = timed(lambda: net.set_flat(ray.get(next(it)).flat), 30)
    finally:
        ray.shutdown()
    return {"ray_put_push_s": put_s, "fetch_weights_s": fetch_s}


def rows(r: dict) -> list[tuple[str, str, str, str]]:
    """(figure, value, baseline, ratio) rows for the benchmark table."""
    e = r["per_episode"]
    ms = lambda s: f"{s * 1e3:.1f} ms"  # noqa: E731
    out = [
        ("(f) cycle: simulator, per episode", ms(e["sim_s"]), f"{12} bare renders {ms(e['sim_limit_s'])}",
         f"{e['sim_s'] / e['sim_limit_s']:.2f}"),
        ("(f) cycle: acting, per episode (11 looks)", ms(e["act_s"]),
         f"fp32 GEMM peak {ms(e['act_limit_s'])}", f"{e['act_s'] / e['act_limit_s']:.2f}"),
        (f"(f) cycle: gradient ({r['precision']}), GEMMs", ms(r["gemm_s"]),
         f"GEMM peak {r['gemm_peak_gflop_s']:.0f} GFLOP/s {ms(r['update_gemm_limit_s'])}",
         f"{r['gemm_s'] / r['update_gemm_limit_s']:.2f}"),
        ("(f) cycle: gradient, the rest", ms(r["rest_s"] + r["sample_s"]),
         f"{r['memory_bandwidth_gb_s']:.0f} GB/s {ms(r['update_rest_limit_s'])}",
         f"{(r['rest_s'] + r['sample_s']) / r['update_rest_limit_s']:.2f}"),
        ("(f) cycle: push (pickle + ray.put)", ms(e["push_s"]), f"memcpy {ms(e['push_limit_s'])}",
         f"{e['push_s'] / e['push_limit_s']:.1f}"),
        ("(f) cycle: weight fetch (get + load)", ms(e["fetch_s"]), f"memcpy {ms(e['fetch_limit_s'])}",
         f"{e['fetch_s'] / e['fetch_limit_s']:.1f}"),
    ]
    total = sum(e[k] for k in ("sim_s", "act_s", "gradient_s", "push_s", "fetch_s"))
    limit = sum(e[k] for k in ("sim_limit_s", "act_limit_s", "gradient_limit_s", "push_limit_s", "fetch_limit_s"))
    out.append(("(f) cycle: one episode, one core", ms(total), f"sum of the limits {ms(limit)}",
                f"{total / limit:.2f}"))
    return out


def main() -> None:
    result = run()
    for row in rows(result):
        print("  ".join(row))
    print("wrote", write_result("cycle", result))


if __name__ == "__main__":
    main()
