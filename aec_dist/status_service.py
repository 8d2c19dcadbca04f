"""The gRPC status service of a run (protos/aec_dist/v1/status.proto).

An asyncio gRPC server in a thread of the launcher: watchers are coroutines, not
threads, so any number of WatchStatus streams cannot starve unary calls. Reads come
from the launcher's latest snapshot (refreshed twice a second); control calls need
`authorization: Bearer <token>` and run Ray calls in an executor thread.

Also serves the standard health service (NOT_SERVING before shutdown) and reflection.
The port is bound exclusively (SO_REUSEPORT off): a port already taken is an error.
"""

from __future__ import annotations

import asyncio
import hmac
import math
import os
import secrets
import threading
from pathlib import Path
from typing import Any, Protocol

import grpc
from google.protobuf.message import DecodeError
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from aec_dist.interfaces import STAT_SUFFIXES
from aec_dist.sim.head import JOINTS
from aec_dist.v1 import status_pb2 as pb
from aec_dist.v1 import status_pb2_grpc as pb_grpc

SERVICE = pb.DESCRIPTOR.services_by_name["StatusService"].full_name
TOKEN_FILE = "grpc_token"
WATCH_POLL_S = 0.25


class GrpcError(RuntimeError):
    """The service cannot start (e.g. its port is taken)."""


class RunControl(Protocol):
    """What the service needs of a run (the Launcher provides it)."""

    def snapshot(self) -> dict[str, Any]: ...

    def curves(self, max_points: int) -> dict[str, list]: ...

    def request_checkpoint(self) -> dict: ...

    def request_stop(self, reason: str) -> None: ...

    def resize(self, count: int) -> dict: ...


TOKEN_ENV = "AEC_GRPC_TOKEN"


def resolve_token(run_dir: str, given: str = "", token_file: str = "") -> str:
    """The control token: from --grpc-token-file, else the AEC_GRPC_TOKEN environment
    variable, else --grpc-token, else a new one. Written to <run dir>/grpc_token with mode
    0600 (where a user or script reads it); never into run.json, checkpoints or logs."""
    token = (Path(token_file).read_text().strip() if token_file else "") or os.environ.get(TOKEN_ENV, "") \
        or given or secrets.token_urlsafe(32)
    path = Path(run_dir) / TOKEN_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(token + "\n")
    os.chmod(path, 0o600)  # also when the file existed with wider permissions
    return token


def to_proto(snap: dict[str, Any]) -> pb.Status:
    """The launcher's snapshot (the parameter server's status plus the run's state)."""
    msg = pb.Status(run_id=snap.get("run_id", ""), state=snap.get("run_state", "starting"),
                    updated_at=snap.get("status_time", 0.0), stop_reason=snap.get("stop_reason", ""),
                    error=snap.get("error", ""))
    # Reads are open: the control token never appears in them.
    msg.config.update({k: ("<set>" if k == "grpc_token" and v else str(v)) for k, v in snap.get("config", {}).items()})
    if "counters" not in snap:
        return msg
    c = snap["counters"]
    msg.weight_version = snap["version"]
    msg.updates_applied = c["updates_applied"]
    msg.updates_dropped.update({k[len("dropped_"):]: v for k, v in c.items() if k.startswith("dropped_")})
    msg.episodes, msg.episodes_target = c["episodes"], snap["episodes_target"]
    msg.server_incarnation, msg.server_restarts = snap["incarnation"], c.get("restarts", 0)
    msg.server_node_id, msg.server_pid = snap.get("node", ""), snap.get("pid", 0)
    msg.workers_target, msg.writer_backlog = snap.get("workers_target", 0), snap.get("writer_backlog", 0)
    msg.push_backlog, msg.mode = snap.get("push_backlog", 0.0), snap.get("mode", "")
    msg.learner_device = snap.get("learner_device", "")
    msg.shard_versions.extend(shard["version"] for shard in snap.get("shards", []))
    if "perturbation" in snap:
        msg.perturbation, msg.perturbation_since = snap["perturbation"]["text"], snap["perturbation"]["since"]
    for index, w in sorted(snap["workers"].items()):
        msg.workers.add(index=int(index), state=w["state"], node_id=w.get("node", ""), pid=w.get("pid", 0),
                        episodes=w.get("episodes", 0), last_staleness=w.get("last_staleness", 0),
                        last_heartbeat=w.get("last_heartbeat", 0.0), heartbeat_age_s=w.get("heartbeat_age_s", 0.0),
                        restarts=w.get("restarts", 0), last_loss=w.get("last_loss", ""))
    msg.throughput.episodes_per_s = snap["throughput"]["episodes_per_s"]
    msg.throughput.updates_per_s = snap["throughput"]["updates_per_s"]
    msg.latest.update({k: float(v) for k, v in snap["latest"].items() if isinstance(v, (int, float))})
    if snap.get("tests"):
        msg.latest_test.CopyFrom(_test(snap["tests"]))
    if snap.get("large_test"):
        msg.latest_large_test.CopyFrom(_test(snap["large_test"], "large_test"))
    s = snap["staleness"]
    msg.staleness.mean, msg.staleness.max, msg.staleness.bound = s["mean"], s["max"], s["bound"]
    msg.staleness.histogram.update({int(k): int(v) for k, v in s["histogram"].items()})  # deprecated field
    msg.staleness.buckets.extend(pb.StalenessBucket(staleness=int(k), count=int(v))
                                 for k, v in sorted(s["histogram"].items(), key=lambda kv: int(kv[0])))
    ck = snap["checkpoint"]
    msg.last_checkpoint.path, msg.last_checkpoint.version, msg.last_checkpoint.time = ck["path"], ck["version"], ck["time"]
    msg.last_checkpoint.error = ck.get("error", "")
    return msg


def _test(record: dict, prefix: str = "test") -> pb.TestErrors:
    """A test record of the log (a periodic one, or with prefix "large_test" a large one)."""
    msg = pb.TestErrors(available=True, episode=int(record["step"]), version=int(record.get("eval/version", 0)),
                        stimuli=int(record.get("eval/stimuli", 0)), weights=str(record.get("eval/weights", "raw")),
                        **{j: float(record[f"errors/{prefix}_{j}"]) for j in JOINTS})
    for field, name in (("joints", prefix), ("raw", f"{prefix}_raw")):
        for j in JOINTS:
            if f"errors/{name}_{j}_ci_lo" in record:  # (records written before issue 27 have the mean only)
                getattr(msg, field)[j].CopyFrom(pb.JointTest(**{
                    key: float(record[f"errors/{name}_{j}{suffix}"]) for key, suffix in STAT_SUFFIXES.items()}))
    return msg


def change_key(snap: dict[str, Any]) -> tuple:
    """What WatchStatus compares: everything but clocks and rolling means."""
    workers = tuple((i, w["state"], w.get("episodes"), w.get("restarts")) for i, w in
                    sorted(snap.get("workers", {}).items()))
    tests, large = snap.get("tests") or {}, snap.get("large_test") or {}
    return (snap.get("run_state"), snap.get("version"), str(snap.get("counters")), workers, tests.get("step"),
            large.get("step"), snap.get("stop_reason"))


class StatusServicer(pb_grpc.StatusServiceServicer):
    def __init__(self, run: RunControl, token: str):
        self.run = run
        self._token = f"Bearer {token}".encode()

    async def _authorise(self, context) -> None:
        given = dict(context.invocation_metadata()).get("authorization", "")
        if not hmac.compare_digest(given.encode(), self._token):
            await context.abort(grpc.StatusCode.UNAUTHENTICATED,
                                "control calls need 'authorization: Bearer <token>' (see <run dir>/grpc_token)")

    async def GetStatus(self, request, context):
        return to_proto(self.run.snapshot())

    async def WatchStatus(self, request, context):
        interval = request.interval_s
        if not math.isfinite(interval) or not 0 <= interval <= 3600:
            await context.abort(grpc.StatusCode.INVALID_ARGUMENT, f"interval_s must be in [0, 3600], got {interval}")
        last = None
        while True:
            snap = self.run.snapshot()
            key = change_key(snap)
            if interval > 0 or key != last:
                last = key
                yield to_proto(snap)
                if snap.get("run_state") in ("done", "stopped", "failed"):
                    return
            await asyncio.sleep(interval if interval > 0 else WATCH_POLL_S)

    async def GetHistory(self, request, context):
        if not 0 <= request.max_points <= 100_000:
            await context.abort(grpc.StatusCode.INVALID_ARGUMENT,
                                f"max_points must be in [0, 100000], got {request.max_points}")
        curves = await asyncio.get_running_loop().run_in_executor(None, self.run.curves, request.max_points or 500)
        history = pb.History(tests=[_test(t) for t in curves["tests"]])
        for point in curves["losses"]:
            history.losses.add(episode=int(point["episode"]),
                               values={k: float(v) for k, v in point.items() if k not in ("episode", "n")})
        return history

    async def RequestCheckpoint(self, request, context):
        await self._authorise(context)
        try:
            info = await asyncio.get_running_loop().run_in_executor(None, self.run.request_checkpoint)
        except Exception as e:  # noqa: BLE001 - reported to the caller, the run goes on
            await context.abort(grpc.StatusCode.UNAVAILABLE, f"checkpoint failed: {e}")
        if info.get("error"):
            await context.abort(grpc.StatusCode.UNAVAILABLE, f"checkpoint failed: {info['error']} (the last one "
                                f"written: {info['path'] or 'none'}, version {info['version']})")
        return pb.CheckpointInfo(path=info["path"], version=info["version"], time=info["time"])

    async def StopRun(self, request, context):
        await self._authorise(context)
        if len(request.reason) > 200:
            await context.abort(grpc.StatusCode.INVALID_ARGUMENT, "reason must be at most 200 characters")
        self.run.request_stop(f"StopRun: {request.reason}" if request.reason else "StopRun")
        return pb.StopRunResponse(accepted=True, state="stopping")

    async def ResizeWorkers(self, request, context):
        await self._authorise(context)
        if not 1 <= request.workers <= 10_000:
            await context.abort(grpc.StatusCode.INVALID_ARGUMENT, f"workers must be in [1, 10000], got {request.workers}")
        try:
            done = await asyncio.get_running_loop().run_in_executor(None, self.run.resize, request.workers)
        except ValueError as e:  # ResizeError: a bad count for the run, or no CPU for the new workers
            await context.abort(grpc.StatusCode.FAILED_PRECONDITION, str(e))
        except Exception as e:  # noqa: BLE001 - reported to the caller, the run goes on
            await context.abort(grpc.StatusCode.UNAVAILABLE, f"resize failed: {type(e).__name__}: {e}")
        return pb.ResizeWorkersResponse(workers=done["workers"], added=done["added"], removed=done["removed"],
                                        staleness_bound=done["staleness_bound"])


def _handlers(servicer: StatusServicer) -> grpc.GenericRpcHandler:
    """The service's handlers, as the generated code would register them, except that
    requests are parsed here: undecodable bytes are INVALID_ARGUMENT (grpc would say
    UNKNOWN), not a crash."""
    handlers = {}
    for method in pb.DESCRIPTOR.services_by_name["StatusService"].methods:
        request_type = getattr(pb, method.input_type.name)
        response_type = getattr(pb, method.output_type.name)
        impl = getattr(servicer, method.name)

        async def parse(raw: bytes, context, request_type=request_type):
            try:
                return request_type.FromString(raw)
            except DecodeError as e:
                await context.abort(grpc.StatusCode.INVALID_ARGUMENT, f"malformed {request_type.__name__}: {e}")

        if method.server_streaming:
            async def call(raw, context, impl=impl, parse=parse):
                async for reply in impl(await parse(raw, context), context):
                    yield reply

            handlers[method.name] = grpc.unary_stream_rpc_method_handler(
                call, response_serializer=response_type.SerializeToString)
        else:
            async def call(raw, context, impl=impl, parse=parse):
                return await impl(await parse(raw, context), context)

            handlers[method.name] = grpc.unary_unary_rpc_method_handler(
                call, response_serializer=response_type.SerializeToString)
    return grpc.method_handlers_generic_handler(SERVICE, handlers)


class StatusServer:
    """Runs the asyncio gRPC server in a daemon thread; start() raises GrpcError if the
    address cannot be bound."""

    def __init__(self, run: RunControl, address: str, token: str):
        self.run, self.address, self.token = run, address, token
        self.port = 0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._server: grpc.aio.Server | None = None
        self._health: health.aio.HealthServicer | None = None
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        started = threading.Event()
        errors: list[BaseException] = []

        def serve() -> None:
            loop = asyncio.new_event_loop()
            self._loop = loop
            try:
                loop.run_until_complete(self._start())
            except BaseException as e:  # noqa: BLE001 - handed to start()'s caller
                errors.append(e)
                started.set()
                return
            started.set()
            loop.run_forever()  # until stop()
            loop.close()

        self._thread = threading.Thread(target=serve, name="grpc-status", daemon=True)
        self._thread.start()
        started.wait()
        if errors:
            raise GrpcError(f"cannot serve gRPC on {self.address}: {errors[0]}")

    async def _start(self) -> None:
        server = grpc.aio.server(options=[("grpc.so_reuseport", 0)])
        server.add_generic_rpc_handlers((_handlers(StatusServicer(self.run, self.token)),))
        self._health = health.aio.HealthServicer()
        health_pb2_grpc.add_HealthServicer_to_server(self._health, server)
        for name in ("", SERVICE):
            await self._health.set(name, health_pb2.HealthCheckResponse.SERVING)
        reflection.enable_server_reflection([SERVICE, health.SERVICE_NAME, reflection.SERVICE_NAME], server)
        try:
            self.port = server.add_insecure_port(self.address)
        except RuntimeError as e:
            raise GrpcError(f"the address is taken or invalid ({e})") from e
        if self.port == 0:
            raise GrpcError("the address is taken or invalid")
        await server.start()
        self._server = server

    def stop(self, grace: float = 2.0) -> None:
        """Health NOT_SERVING first (so balancers drain), then a graceful stop."""
        if self._loop is None or self._server is None or self._loop.is_closed():
            return

        async def shutdown() -> None:
            await self._health.enter_graceful_shutdown()  # every service NOT_SERVING
            await asyncio.sleep(0.2)
            await self._server.stop(grace)

        try:
            asyncio.run_coroutine_threadsafe(shutdown(), self._loop).result(timeout=grace + 5)
        finally:
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(timeout=grace + 5)
