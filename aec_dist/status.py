"""Show the status of a running aec_dist launch over gRPC.

    python -m aec_dist.status [--address HOST:PORT] [--watch [--interval S]] [--json]
    python -m aec_dist.status --resize N [--token-file RUN_DIR/grpc_token]

A readable table (the run, its workers, errors, throughput), or with --json one JSON
object per status (for scripts; with --watch, one per line). --resize adds or removes
workers of the running launch (a control call: it needs the run's token, from
--token-file, else $AEC_GRPC_TOKEN).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import grpc
from google.protobuf.json_format import MessageToDict

from aec_dist.config import MAX_WORKERS
from aec_dist.sim.head import JOINTS
from aec_dist.status_service import MIN_INTERVAL_S
from aec_dist.tokens import TOKEN_ENV, is_loopback
from aec_dist.v1 import status_pb2 as pb
from aec_dist.v1 import status_pb2_grpc as pb_grpc


def table(s: pb.Status) -> str:
    lines = [f"run {s.run_id or '-'}  state {s.state}" + (f" ({s.stop_reason})" if s.stop_reason else "")
             + f"  as of {time.strftime('%H:%M:%S', time.localtime(s.updated_at)) if s.updated_at else '-'}"]
    target = s.episodes_target or "inf"
    dropped = ", ".join(f"{k} {v}" for k, v in sorted(s.updates_dropped.items()) if v) or "none"
    lines += [
        f"episodes {s.episodes}/{target}   weight version {s.weight_version}   updates applied "
        f"{s.updates_applied}, dropped: {dropped}",
        f"throughput {s.throughput.episodes_per_s:.2f} episodes/s, {s.throughput.updates_per_s:.2f} updates/s   "
        f"staleness mean {s.staleness.mean:.2f}, max {s.staleness.max} (bound {s.staleness.bound})   "
        f"server restarts {s.server_restarts} (node {s.server_node_id[:12] or '-'})   workers {s.workers_target}"
        + (f"   learner backlog {s.push_backlog:.1f} ({s.learner_device})" if s.mode == "learner" else "")
        + (f"   shard versions {', '.join(map(str, s.shard_versions))}" if s.shard_versions else "")
        + (f"   perturbation {s.perturbation} since episode {s.perturbation_since}"
           if s.perturbation not in ("", "none") else ""),
    ]
    for name, t in (("test error", s.latest_test), ("large test", s.latest_large_test)):
        if t.available or name == "test error":
            lines.append(f"{name} (px, px/iteration): " + (test_text(t) if t.available else "not measured yet"))
    train = [f"{j} {s.latest[f'errors/train_{j}']:.2f}" for j in JOINTS if f"errors/train_{j}" in s.latest]
    if train:
        lines.append("train error at episode end (eps-greedy, last 20): " + "  ".join(train))
    losses = [(k[len("losses/"):], v) for k, v in sorted(s.latest.items()) if k.startswith("losses/ae_")
              or k.startswith("losses/critic_")]
    if losses:
        lines.append("losses: " + "  ".join(f"{k} {v:.4f}" for k, v in losses)
                     + (f"   lr x{s.latest['grads/lr_factor']:.3f}" if "grads/lr_factor" in s.latest else ""))
    if s.last_checkpoint.path:
        lines.append(f"checkpoint {s.last_checkpoint.path} (version {s.last_checkpoint.version})")
    if s.workers:
        lines.append(f"{'worker':>6} {'state':8} {'episodes':>8} {'staleness':>9} {'heartbeat':>9} {'restarts':>8}  node")
        for w in s.workers:
            lines.append(f"{w.index:6d} {w.state:8} {w.episodes:8d} {w.last_staleness:9d} "
                         f"{w.heartbeat_age_s:8.1f}s {w.restarts:8d}  {w.node_id[:12]}")
    return "\n".join(lines)


def test_text(t: pb.TestErrors) -> str:
    """The means per joint with their 90 % interval, e.g. "pan 0.62 [0.48, 0.79]", and what was tested."""
    def joint(j: str) -> str:
        stats = t.joints.get(j)
        return f"{j} {getattr(t, j):.3f}" + (f" [{stats.ci_lo:.2f}, {stats.ci_hi:.2f}]" if stats else "")
    raw = "" if not t.raw else "  (raw weights: " + "  ".join(f"{j} {t.raw[j].mean:.3f}" for j in JOINTS if j in t.raw) + ")"
    return ("  ".join(joint(j) for j in JOINTS) + f"  at episode {t.episode} (version {t.version}; "
            f"{t.stimuli or '?'} stimuli x 16 starts, {t.weights or 'raw'} weights)" + raw)


def show(s: pb.Status, as_json: bool) -> None:
    if as_json:
        print(json.dumps(MessageToDict(s, preserving_proto_field_name=True, always_print_fields_with_no_presence=True)),
              flush=True)
    else:
        print(table(s) + "\n", flush=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m aec_dist.status", description=__doc__.splitlines()[0])
    parser.add_argument("--address", default="127.0.0.1:50051", help="the launch's --grpc-address")
    parser.add_argument("--watch", action="store_true", help="keep printing each change")
    parser.add_argument("--interval", type=float, default=0.0,
                        help="with --watch: print every this many seconds instead of on change")
    parser.add_argument("--json", action="store_true", help="JSON instead of a table")
    parser.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for the run to answer")
    parser.add_argument("--resize", type=int, metavar="N", default=None,
                        help="change the run's number of workers to N (needs the token)")
    parser.add_argument("--token-file", default="", help="the run's token (<run dir>/grpc_token), for control calls "
                        "and, given, for reads (their whole config; a --grpc-read-token run needs it); else "
                        f"${TOKEN_ENV}")
    parser.add_argument("--tls-ca", default="", metavar="PEM",
                        help="connect over TLS, trusting this certificate (a run with --grpc-tls-cert)")
    parser.add_argument("--insecure", action="store_true",
                        help="send the token to a non-loopback address without TLS (refused otherwise)")
    args = parser.parse_args(argv)
    if args.interval < 0 or 0 < args.interval < MIN_INTERVAL_S:
        parser.error(f"--interval must be 0 (on change) or >= {MIN_INTERVAL_S}")
    if args.resize is not None:
        return resize(args, parser)
    token = read_token(args, parser, required=False)
    metadata = [("authorization", f"Bearer {token}")] if token else None
    with channel_for(args, parser) as channel:
        stub = pb_grpc.StatusServiceStub(channel)
        try:
            if args.watch:
                watch(stub, args, metadata)
            else:
                show(stub.GetStatus(pb.GetStatusRequest(), timeout=args.timeout, metadata=metadata), args.json)
        except grpc.RpcError as e:
            if e.code() == grpc.StatusCode.UNAVAILABLE:
                print(f"error: no aec_dist run answers at {args.address} (is a launch running there?)",
                      file=sys.stderr)
            else:
                print(f"error: {e.code().name}: {e.details()}", file=sys.stderr)
            return 1
        except KeyboardInterrupt:
            return 0
    return 0


def watch(stub, args: argparse.Namespace, metadata) -> None:
    """Show each status the run sends until it ends; a stream the server closes (its connection's
    age, a restart of the service) is opened again, once the previous one had delivered."""
    while True:
        delivered = False
        try:
            for status in stub.WatchStatus(pb.WatchStatusRequest(interval_s=args.interval), metadata=metadata):
                delivered = True
                show(status, args.json)
                if status.state in ("done", "stopped", "failed"):
                    return
            return
        except grpc.RpcError as e:
            if not (delivered and e.code() == grpc.StatusCode.UNAVAILABLE):
                raise
            time.sleep(1.0)


def read_token(args: argparse.Namespace, parser: argparse.ArgumentParser, required: bool) -> str:
    try:
        token = (Path(args.token_file).read_text().strip() if args.token_file
                 else os.environ.get(TOKEN_ENV, ""))
    except OSError as e:
        parser.error(f"cannot read --token-file {args.token_file}: {e.strerror}")
    if required and not token:
        parser.error(f"--resize needs the run's token: --token-file <run dir>/grpc_token, or ${TOKEN_ENV}")
    if token and not args.tls_ca and not args.insecure and not is_loopback(args.address):
        parser.error(f"the token would cross the network to {args.address} in plaintext: connect over TLS with "
                     "--tls-ca (a run with --grpc-tls-cert), or give --insecure to send it anyway")
    return token


def channel_for(args: argparse.Namespace, parser: argparse.ArgumentParser) -> grpc.Channel:
    if not args.tls_ca:
        return grpc.insecure_channel(args.address)
    try:
        root = Path(args.tls_ca).read_bytes()
    except OSError as e:
        parser.error(f"cannot read --tls-ca {args.tls_ca}: {e.strerror}")
    return grpc.secure_channel(args.address, grpc.ssl_channel_credentials(root_certificates=root))


RESIZE_MARGIN_S = 90.0
"""Beyond the run's --placement-timeout-s: telling the server, starting the workers."""


def resize(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    if not 1 <= args.resize <= MAX_WORKERS:
        parser.error(f"--resize must be in [1, {MAX_WORKERS}], got {args.resize}")
    metadata = [("authorization", f"Bearer {read_token(args, parser, required=True)}")]
    with channel_for(args, parser) as channel:
        stub = pb_grpc.StatusServiceStub(channel)
        try:  # a new worker may wait for its CPU as long as the run's --placement-timeout-s: wait as long
            config = stub.GetStatus(pb.GetStatusRequest(), timeout=args.timeout, metadata=metadata).config
            wait_s = float(config.get("placement_timeout_s", 60.0)) + RESIZE_MARGIN_S
            reply = stub.ResizeWorkers(pb.ResizeWorkersRequest(workers=args.resize), timeout=max(args.timeout, wait_s),
                                       metadata=metadata)
        except grpc.RpcError as e:
            print(f"error: {e.code().name}: {e.details()}"
                  + (" (the resize may still finish: see python -m aec_dist.status)"
                     if e.code() == grpc.StatusCode.DEADLINE_EXCEEDED else ""), file=sys.stderr)
            return 1
    print(f"workers {reply.workers}" + (f", added {list(reply.added)}" if reply.added else "")
          + (f", removing {list(reply.removed)} after their push in flight" if reply.removed else "")
          + f"; staleness bound {reply.staleness_bound}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
