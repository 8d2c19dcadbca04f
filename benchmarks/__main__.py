"""Every benchmark, one table: each figure a ratio against a baseline measured in the same run.

    python -m benchmarks [--seconds S]

Writes benchmarks/results/{learner,sim,cycle,distributed,summary}.json (with the machine: CPU
model, cores, torch and ray versions). Takes ~10 minutes on 2 cores; run nothing else
meanwhile (the numbers would be meaningless).
"""

from __future__ import annotations

import argparse

from benchmarks import cycle, distributed, learner, sim
from benchmarks.common import machine, write_result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=60.0, help="steady window of each throughput run")
    args = parser.parse_args()
    m = machine()
    print(f"machine: {m['cpu']}, {m['cores']} cores, torch {m['torch']}, ray {m.get('ray')}", flush=True)
    rows: list[tuple[str, str, str, str]] = []

    print("(a) learner update ...", flush=True)
    a = learner.run()
    write_result("learner", a)
    for t, row in a["by_threads"].items():
        for p in a["precisions"]:
            r = row[p]
            rows.append((f"(a) update, {t} thread(s), {p}", f"{r['update_s_median'] * 1e3:.0f} ms, "
                         f"{r['achieved_gflop_s']:.0f} GFLOP/s", f"{p} GEMM peak {r['gemm_peak_gflop_s']:.0f} GFLOP/s",
                         f"{r['fraction_of_own_peak']:.2f}"))
        if "bf16" in row:
            rows.append((f"(a) bf16 vs fp32 update, {t} thread(s)", f"{row['bf16']['achieved_gflop_s']:.0f} GFLOP/s",
                         f"fp32 GEMM peak {row['fp32']['gemm_peak_gflop_s']:.0f}", f"{row['bf16_vs_fp32_peak']:.2f}"))
    if n := a.get("bf16_numerics"):
        rows.append(("(a) bf16 numerics", f"grad rel. L2 {n['ae_gradient_relative_l2']:.3f}, cos "
                     f"{n['ae_gradient_cosine']:.4f}", "fp32", f"loss {n['magno_loss_relative']:.2%}"))
    for line in a["skipped"]:
        rows.append(("(a) skipped", line, "-", "-"))

    print("(b) simulator ...", flush=True)
    b = sim.run()
    write_result("sim", b)
    rows.append(("(b) simulator step", f"{b['step_ms_incl_reset']:.2f} ms ({b['steps_per_s']:.0f} steps/s)",
                 f"bare two-eye render {b['bare_two_eye_render_ms']:.2f} ms", f"{b['ratio_step_vs_bare_render']:.2f}"))

    print("(f) worker cycle ...", flush=True)
    f = cycle.run()
    write_result("cycle", f)
    cycle_rows = cycle.rows(f)

    print("(c-e, g) distributed ...", flush=True)
    c = distributed.run(args.seconds)
    write_result("distributed", c)
    base = c["single_process_episodes_per_s"]
    for w, key in (("1", "speedup_1_worker"), ("2", "speedup_2_workers")):
        run = c["launch"][w]
        rows.append((f"(c) launch, {w} worker(s)", f"{run['episodes_per_s']:.2f} episodes/s, staleness "
                     f"{run['staleness_mean']:.1f}/{run['staleness_max']}", f"single process {base:.2f} episodes/s",
                     f"{c[key]:.2f}"))
    per_episode_limit = sum(v for k, v in f["per_episode"].items() if k.endswith("_limit_s"))
    limit = (m["cores"] or 1) / per_episode_limit
    run = c["launch"]["2"]
    rows.append(("(c) launch, 2 workers, against the limit", f"{run['episodes_per_s']:.2f} episodes/s",
                 f"{m['cores']} cores at the cycle's limits: {limit:.1f}/s", f"{run['episodes_per_s'] / limit:.2f}"))
    lm = c["learner_mode"]
    rows.append(("(h) learner mode, 1 worker + learner", f"{lm['episodes_per_s']:.2f} episodes/s",
                 f"gradients mode, 2 workers {c['launch']['2']['episodes_per_s']:.2f}/s",
                 f"{lm['vs_gradients_2_workers']:.2f}"))
    rows.append(("(h) learner alone (1 CPU)", f"{lm['learner_updates_per_s_alone']:.2f} updates/s",
                 f"one worker plays {lm['worker_episodes_per_s_alone']:.2f} episodes/s",
                 f"{lm['learner_updates_per_s_alone'] / lm['worker_episodes_per_s_alone']:.2f}"))
    s = c["server"]
    rows.append(("(d) parameter server",
                 f"{s['applied_per_s']:.0f} gradients/s, publish {s['publish_and_fetch_latency_ms_median']:.1f} ms",
                 f"2 workers produce {c['workers_push_per_s']:.2f}/s", f"{c['server_headroom']:.0f}"))
    e = c["launch"]["2+eval"]
    rows.append(("(g) evaluator, share of the machine", f"{e['eval_cpu_s_each']:.1f} CPU s per evaluation",
                 "2 cores, one evaluation per 500 episodes", f"{c['eval_share_of_machine_at_default_cadence']:.2f}"))
    rows.append(("(e) bytes per update", f"in {s['push_bytes'] / 1e6:.2f} MB, out {s['weights_bytes'] / 1e6:.2f} MB",
                 "gradient alone", f"{s['push_bytes'] / s['gradient_bytes']:.2f}"))

    rows.extend(cycle_rows)
    widths = [max(len(r[i]) for r in rows + [("figure", "value", "baseline", "ratio")]) for i in range(4)]
    line = "  ".join(f"{{:<{w}}}" for w in widths)
    print()
    print(line.format("figure", "value", "baseline (same run)", "ratio"))
    for r in rows:
        print(line.format(*r))
    print("wrote", write_result("summary", {"rows": [dict(zip(("figure", "value", "baseline", "ratio"), r))
                                                     for r in rows]}))


if __name__ == "__main__":
    main()
