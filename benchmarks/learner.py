"""One update (gradients of a batch of 200) against the GEMM peak measured in the same run.

    python -m benchmarks.learner
    python -m benchmarks.learner --device cuda [--seconds 30]

The second form measures learner mode's update path on a device (the parameter
server's: gather the batch from a worker's mirror, weights to the device, the
gradient, Adam on the CPU) and a simulator worker's episode on one CPU core of the
same machine: updates/s, and how many workers one learner on that device can feed.
`--device cpu` runs the same path on the CPU (with --threads).

The update's GEMM work is counted from the network itself (torch's FlopCounterMode;
SPEC §6's network: ~21 GFLOP, forward and backward of the four patch autoencoders; the
critics add ~1 %, not counted). Peak: the best of large square and update-shaped GEMMs, at the same thread
count and precision.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from aec_dist.config import Config
from aec_dist.learner.agent import Agent, play_episode
from aec_dist.learner.networks import CHANNELS, GRID, PATCH, PATHWAYS, SCALES, init_weights, make_network
from aec_dist.learner.optimiser import Adam
from aec_dist.learner.precision import COMPUTE_DTYPE, native_bf16, resolve_precision
from aec_dist.learner.replay import ReplayBuffer
from aec_dist.learner.update import compute_gradients
from aec_dist.sim.env import BinocularHeadEnv
from benchmarks.common import write_result

BATCH = 200


def autoencoder_gflop(network: str = "spec", batch: int = BATCH, backward: bool = True) -> float:
    """The GEMM work of the network's four patch autoencoders on `batch` observations (49
    patches each), counted by torch's FlopCounterMode on meta tensors (nothing computed):
    the forward, and with backward the weight gradients and the input gradients past the
    first layer, as one update computes them. For SPEC §6's network at 200: ~21 GFLOP."""
    with torch.device("meta"):
        net = make_network(network)
    rows = batch * GRID * GRID
    with FlopCounterMode(display=False) as counter:
        for p in PATHWAYS:
            for s in SCALES:
                x = torch.zeros(rows, CHANNELS[p] * PATCH * PATCH, device="meta")
                _, reconstruction = net.ae[f"{p}_{s}"](x)
                if backward:
                    (reconstruction - x).square().sum().backward()
    return counter.get_total_flops() / 1e9


def update_gflop(batch: int = BATCH, network: str = "spec") -> float:
    """One update's autoencoder GEMMs: forward, weight gradients, input gradients of every
    layer but the first (the critics add ~1 %, not counted)."""
    return autoencoder_gflop(network, batch, backward=True)


def _time(fn, repeat: int) -> list[float]:
    fn()
    out = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return out


def gemm_peak(dtype: torch.dtype) -> float:
    """GFLOP/s: the best of a 2048^3 product and the update's largest GEMM shape."""
    best = 0.0
    for m, k, n in ((2048, 2048, 2048), (BATCH * 49, 768, 192), (192, BATCH * 49, 768)):
        a, b = torch.randn(m, k).to(dtype), torch.randn(k, n).to(dtype)
        t = min(_time(lambda: torch.mm(a, b), 5))
        best = max(best, 2 * m * k * n / t / 1e9)
    return best


def batch_of(rng: np.random.Generator) -> dict[str, np.ndarray]:
    return {"magno": rng.integers(0, 256, (BATCH, 2, 12, 32, 32), dtype=np.uint8),
            "actions": rng.integers(0, 9, (BATCH, 3)).astype(np.int64),
            "rewards": rng.normal(size=(BATCH, 3)).astype(np.float32)}


def measured_precisions(bf16: bool | None = None) -> tuple[str, ...]:
    """fp32 always; bf16 where the CPU has it natively, or when asked (bf16=True). Emulated
    bf16 runs ~70x slower than fp32 (a 512^3 GEMM at 1.3 GFLOP/s on an AVX2-only EPYC):
    its rows would take many minutes and measure nothing a run would use."""
    return ("fp32", "bf16") if (native_bf16() if bf16 is None else bf16) else ("fp32",)


def run(threads: tuple[int, ...] = (1, 2), repeat: int = 8, bf16: bool | None = None) -> dict:
    """The update at each thread count and precision against that precision's GEMM peak;
    a bf16 row only where measured_precisions has it (the result says which were skipped)."""
    net, _ = init_weights(0)
    rng = np.random.default_rng(0)
    batch = batch_of(rng)
    gflop = update_gflop()
    precisions = measured_precisions(bf16)
    result: dict = {"update_gflop": gflop, "batch": BATCH, "by_threads": {}, "precisions": list(precisions),
                    "skipped": [] if "bf16" in precisions else ["bf16: this CPU has no native bf16 (--bf16 runs it)"]}
    before = torch.get_num_threads()
    try:
        for t in threads:
            torch.set_num_threads(t)
            row: dict = {}
            for precision in precisions:
                print(f"  update, {t} thread(s), {precision} ...", flush=True)
                peak = gemm_peak(COMPUTE_DTYPE[precision])
                times = _time(lambda: compute_gradients(net, batch, precision), repeat)
                median = statistics.median(times)
                row[precision] = {"update_s_median": median, "update_s_min": min(times),
                                  "achieved_gflop_s": gflop / median, "gemm_peak_gflop_s": peak,
                                  "fraction_of_own_peak": gflop / median / peak}
            row["fp32_fraction_of_fp32_peak"] = row["fp32"]["fraction_of_own_peak"]
            if "bf16" in row:
                row["bf16_speedup_over_fp32"] = row["fp32"]["update_s_median"] / row["bf16"]["update_s_median"]
                row["bf16_vs_fp32_peak"] = gflop / row["bf16"]["update_s_median"] / row["fp32"]["gemm_peak_gflop_s"]
            result["by_threads"][str(t)] = row
    finally:
        torch.set_num_threads(before)
    if "bf16" in precisions:
        print("  bf16 against fp32 numerics ...", flush=True)
        result["bf16_numerics"] = bf16_difference(net, rng)
    return result


def bf16_difference(net, rng: np.random.Generator) -> dict:
    """bf16 against fp32 on the same batches: relative L2 difference of the autoencoder
    gradient, its cosine, and the reported loss's relative difference."""
    rel, cos, loss = [], [], []
    n_ae = net.n_ae_params
    for _ in range(3):
        batch = batch_of(rng)
        g32, m32 = compute_gradients(net, batch, "fp32")
        g16, m16 = compute_gradients(net, batch, "bf16")
        a, b = g32[:n_ae], g16[:n_ae]
        rel.append(float(np.linalg.norm(b - a) / np.linalg.norm(a)))
        cos.append(float(a @ b / np.linalg.norm(a) / np.linalg.norm(b)))
        loss.append(abs(m16["losses/ae_magno"] - m32["losses/ae_magno"]) / m32["losses/ae_magno"])
    return {"ae_gradient_relative_l2": float(np.mean(rel)), "ae_gradient_cosine": float(np.mean(cos)),
            "magno_loss_relative": float(np.mean(loss))}


def learner_path(device: str, seconds: float = 30.0, threads: int = 1) -> dict:
    """Learner mode's update path on `device` for `seconds`, and a simulator worker's
    episodes/s on one CPU core: a worker's buffer of real transitions first (its episodes
    timed, with the acting weights on the CPU as a worker has them)."""
    if device == "cuda" and not torch.cuda.is_available():
        raise SystemExit(f"--device cuda: torch {torch.__version__} sees no CUDA device")
    config = Config(seed=0, mode="learner", learner_device=device)
    precision = resolve_precision(config.precision, device)
    torch.set_num_threads(1)
    env = BinocularHeadEnv(config)
    net, weights = init_weights(0)
    agent, rng = Agent(net), np.random.default_rng(0)
    mirror = ReplayBuffer(config.buffer_size, patches=True)
    episode_s = []
    while len(mirror) < config.buffer_size:
        start = time.perf_counter()
        ep = play_episode(env, agent, rng, epsilon=config.epsilon, reward_kind=config.reward,
                          reward_scale=config.reward_scale)
        episode_s.append(time.perf_counter() - start)
        mirror.add(ep.magno, ep.actions, ep.rewards)
    env.close()
    torch.set_num_threads(threads)
    learner = init_weights(0)[0].to(device)
    flat = weights.flat.copy()
    adam = Adam(learner.sizes, learner.n_ae_params, config.ae_lr, config.critic_lr)
    parts: dict[str, list[float]] = {"gather_s": [], "update_s": [], "adam_s": []}

    def step() -> None:
        t0 = time.perf_counter()
        batch = mirror.gather(*mirror.draw(rng, config.batch_size))
        t1 = time.perf_counter()
        learner.set_flat(flat)
        gradient, _ = compute_gradients(learner, batch, precision)  # back on the CPU: synchronised
        t2 = time.perf_counter()
        adam.step(flat, gradient)
        t3 = time.perf_counter()
        for key, t in zip(parts, (t1 - t0, t2 - t1, t3 - t2)):
            parts[key].append(t)

    for _ in range(3):  # warm-up (CUDA context, kernels, allocator)
        step()
    for values in parts.values():
        values.clear()
    start = time.perf_counter()
    while time.perf_counter() - start < seconds:
        step()
    elapsed = time.perf_counter() - start
    updates_per_s = len(parts["update_s"]) / elapsed
    worker_rate = 1.0 / statistics.mean(episode_s[5:])
    name = torch.cuda.get_device_name() if device == "cuda" else "cpu"
    return {"device": device, "device_name": name, "precision": precision, "threads": threads,
            "updates": len(parts["update_s"]), "seconds": elapsed, "updates_per_s": updates_per_s,
            **{f"{k}_median": statistics.median(v) for k, v in parts.items()},
            "worker_episodes_per_s": worker_rate, "workers_fed": updates_per_s / worker_rate}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", choices=["cpu", "cuda"], default="",
                        help="measure learner mode's update path on this device (default: the CPU update table)")
    parser.add_argument("--seconds", type=float, default=30.0, help="with --device: how long to run the learner")
    parser.add_argument("--threads", type=int, default=1, help="with --device: torch threads of the learner")
    parser.add_argument("--bf16", action="store_true",
                        help="also time bf16 on a CPU without native bf16 (emulated: many minutes)")
    args = parser.parse_args()
    if args.device:
        r = learner_path(args.device, args.seconds, args.threads)
        print(f"learner on {r['device_name']} ({r['precision']}, {r['threads']} thread(s)): {r['updates_per_s']:.1f} "
              f"updates/s over {r['updates']} updates (median gather {r['gather_s_median'] * 1e3:.1f} ms, update "
              f"{r['update_s_median'] * 1e3:.1f} ms, Adam {r['adam_s_median'] * 1e3:.2f} ms); a simulator worker on "
              f"one CPU core {r['worker_episodes_per_s']:.2f} episodes/s: one learner feeds {r['workers_fed']:.1f} "
              "workers")
        print("wrote", write_result(f"learner-path-{args.device}", r))
        return
    result = run(bf16=True if args.bf16 else None)
    print(f"update on a batch of {BATCH}: {result['update_gflop']:.1f} GFLOP of autoencoder GEMMs")
    for t, row in result["by_threads"].items():
        for p in result["precisions"]:
            r = row[p]
            print(f"  {t} thread(s) {p}: {r['update_s_median'] * 1e3:6.1f} ms, {r['achieved_gflop_s']:6.1f} GFLOP/s "
                  f"= {r['fraction_of_own_peak']:.0%} of the {p} GEMM peak ({r['gemm_peak_gflop_s']:.0f} GFLOP/s)")
        if "bf16" in row:
            print(f"  {t} thread(s): bf16 {row['bf16_speedup_over_fp32']:.2f}x faster than fp32")
    if n := result.get("bf16_numerics"):
        print(f"bf16 vs fp32: gradient relative L2 {n['ae_gradient_relative_l2']:.4f}, cosine "
              f"{n['ae_gradient_cosine']:.5f}, loss {n['magno_loss_relative']:.2%}")
    for line in result["skipped"]:
        print(f"skipped {line}")
    print("wrote", write_result("learner", result))


if __name__ == "__main__":
    main()
