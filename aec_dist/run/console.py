"""Every line a run prints: the banner, progress, the launcher's events, the closing summary,
errors. One place, so the output's wording lives in one file and tests read one format."""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import TextIO

from aec_dist.config import Config, worker_cpus
from aec_dist.interfaces import Status
from aec_dist.param_server.modes import mode_of
from aec_dist.sim.head import JOINTS

RAY_NOISE = ("A worker died or was killed while executing a task", "The actor died unexpectedly",
             "The actor is dead because", "Worker exit type", "This worker was asked to be killed")
"""Ray's own paragraphs about a process of the run dying, which the run reports better itself
("worker 0 back (restart 1, ...)", "parameter server restarted ..."): kept out of the output."""


class Console:
    def __init__(self, out: TextIO | None = None, err: TextIO | None = None):
        self.out, self.err = out or sys.stdout, err or sys.stderr
        self._last_progress = 0.0

    def line(self, text: str) -> None:
        print(text, file=self.out, flush=True)

    def error(self, text: str) -> None:
        print(f"error: {text}", file=self.err, flush=True)

    def warn(self, text: str) -> None:
        print(text, file=self.err, flush=True)

    # --- start ---
    def started(self, how: str, cpus: float, grpc_address: str, token_path: Path, dashboard: str) -> None:
        self.line(f"aec_dist: {how}; {cpus:g} CPUs; status on grpc://{grpc_address} (python -m aec_dist.status "
                  f"--address {grpc_address}), control token in {token_path}")
        self.line(f"Ray dashboard: http://{dashboard} (token auth: log in with the token `ray get-auth-token` prints)"
                  if dashboard else "Ray dashboard: not running")

    def run_line(self, run_id: str, config: Config, status: Status, precision: str, impl: str, cpus: float) -> None:
        workers = f"{config.workers} worker{'s' if config.workers != 1 else ''}"
        mode = mode_of(config)
        where = mode.words(config)
        if not mode.learner:
            arithmetic = (f"gradients in {precision} (--precision {config.precision}, as resolved on this CPU) by the "
                          f"{impl} update (--update-impl {config.update_impl})")
            bound = f", staleness bound {status.staleness.bound}"
        else:
            arithmetic = (f"updates on {status.learner_device} (--precision {config.precision}, --learner-device "
                          f"{config.learner_device}) by the {impl} update (--update-impl {config.update_impl})")
            bound = ""  # learner mode is never stale
        if config.cpus_per_worker < 1:
            self.line(f"note: each worker reserves {worker_cpus(config.cpus_per_worker):g} CPU (--cpus-per-worker): "
                      f"the {workers} share {cpus:g} CPUs' cores, each playing at a fraction of one core's speed "
                      "(more replay, not more episodes/s)")
        self.line(f"run {run_id}: {workers} ({where}), run dir {config.run_dir}, {arithmetic}"
                  + (f", resumed from {status.restored_from} at version {status.weight_version}"
                     if status.restored_from else "") + bound
                  + (f"\nwarning: the log is behind its checkpoint: its last {status.log_gap} episodes were lost "
                     "(the curves have a gap there)" if status.log_gap else ""))

    # --- while it trains ---
    def progress(self, status: Status, every_s: float, elapsed: float, first_episodes: int) -> None:
        if time.time() - self._last_progress >= every_s:
            self._last_progress = time.time()
            self.line(progress_line(status, elapsed, first_episodes))

    def events(self, events) -> None:
        while events:
            self.line(events.popleft())

    # --- the end ---
    def summary(self, config: Config, status: Status, final_test: dict | None, ckpt: dict, completed: bool,
                stop_reason: str, elapsed: float, first_episodes: int) -> None:
        self.line(progress_line(status, elapsed, first_episodes))
        if final_test:
            t = final_test
            self.line(f"final test error (large test: {t['n_stimuli']} stimuli x {len(t['starts'])} starts, "
                      f"{t['weights']} weights; 90 % interval): " + "  ".join(
                          f"{j} {t[j]:.3f} [{t['stats'][j]['ci_lo']:.2f}, {t['stats'][j]['ci_hi']:.2f}]" for j in JOINTS)
                      + f"  (version {t['version']}, episode {t['episode']})"
                      + ("; raw weights " + "  ".join(f"{j} {t['raw'][j]:.3f}" for j in JOINTS) if "raw" in t else ""))
        self.line(f"checkpoint: {ckpt['path']} (version {ckpt['version']})"
                  + (f"; stopped by {stop_reason}" if stop_reason else ""))
        played = status.episodes - first_episodes
        # a continuation takes the run's definition and settings from its checkpoint: the folder is enough
        more = f" --episodes N (N > {status.episodes})" if completed else ""
        self.line(f"{'done' if completed else 'stopped'}: {played} episodes in {elapsed / 60:.1f} min "
                  f"({played / max(elapsed, 1e-9):.2f} episodes/s, evaluations included). Next: python -m "
                  f"aec_dist.evaluate {config.run_dir} --out {config.run_dir}/report;  tensorboard --logdir "
                  f"{config.run_dir};  continue: python -m aec_dist.launch --resume {config.run_dir}{more}")

    def failed(self, what: str, ckpt: dict | None, run_dir: str) -> None:
        self.error(what)
        self.warn(f"checkpoint: {ckpt['path']} (version {ckpt['version']}): continue with --resume {run_dir}"
                  if ckpt and ckpt.get("path") else "checkpoint: none written now (the parameter server did not "
                  "answer); the last periodic one, if any, is in the run directory")

    # --- Ray's own output ---
    def quiet_ray_about_the_run(self) -> None:
        """Keep Ray's paragraphs about the run's own processes dying (which the run reports
        in its own lines) out of the output; everything else Ray prints passes."""
        try:
            from ray._private import worker as ray_worker
        except ImportError:  # pragma: no cover - Ray moved it: its paragraphs stay
            return
        original = ray_worker.print_to_stdstream

        def filtered(data, ignore_prefix):
            lines = [line for line in data.get("lines", []) if not any(noise in line for noise in RAY_NOISE)]
            if lines or not data.get("lines"):
                original({**data, "lines": lines}, ignore_prefix)

        ray_worker.print_to_stdstream = filtered


def eta_text(episodes: int, target: int, start_episodes: int, elapsed: float) -> str:
    """Time left at this launch's mean rate so far (evaluations included)."""
    done = episodes - start_episodes
    if not target or done <= 0 or elapsed <= 0:
        return "ETA -"
    return f"ETA {max(0, target - episodes) / (done / elapsed) / 60:.1f} min"


def progress_line(status: Status, elapsed: float, start_episodes: int = 0) -> str:
    s, t = status.staleness, status.throughput
    target = status.episodes_target or "inf"
    eta = eta_text(status.episodes, status.episodes_target, start_episodes, elapsed)
    dropped = sum(status.updates_dropped.values())
    workers = {i: w for i, w in status.workers.items() if w.state not in ("removed", "stopped")}
    running = sum(1 for w in workers.values() if w.state == "running")
    lost = [f"worker {i} lost ({w.last_loss or 'no heartbeat'})" for i, w in workers.items() if w.state == "lost"]
    test = status.latest_test
    test_text = (f"test@{test.episode} " + " ".join(
        f"{j} {getattr(test, j):.2f}" + (f"±{(test.joints[j].ci_hi - test.joints[j].ci_lo) / 2:.2f}"
                                         if j in test.joints else "") for j in JOINTS)
                 if test.available else "test: pending")
    trouble = [f"LOG NOT WRITTEN: {status.writer_error}" if status.writer_error else "",
               f"storage: {status.storage_error}" if status.storage_error else "",
               f"view: {status.view_error}" if status.view_error else ""]
    return (f"[{elapsed / 60:6.1f} min, {eta}] episodes {status.episodes}/{target} ({t.episodes_per_s:.2f}/s)  "
            f"version {status.weight_version} ({t.updates_per_s:.2f} updates/s, {dropped} dropped)  "
            + (f"learner backlog {status.push_backlog:.1f}  " if status.mode == "learner"
               else f"staleness mean {s.mean:.2f} max {s.max}  ")
            + f"{test_text}  workers {running}/{len(workers)} running"
            + (": " + ", ".join(lost) if lost else "") + "".join(f"  {x}" for x in trouble if x))
