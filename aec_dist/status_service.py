"""The gRPC status service of a run (protos/aec_dist/v1/status.proto).

An asyncio gRPC server in a thread of the launcher: watchers are coroutines, not
threads. Reads come from the launcher's latest snapshot (refreshed every second);
control calls need `authorization: Bearer <token>` and run Ray calls in a thread pool
of their own, so no read (GetHistory's) can queue them.

Reads are open unless --grpc-read-token (then they need the token too); open reads show
the config without its paths, URIs and cluster address. Bounded: at most MAX_STREAMS
WatchStatus streams at once (RESOURCE_EXHAUSTED beyond), an interval of 0 (on change)
or at least MIN_INTERVAL_S, at most MAX_HISTORY_POINTS loss points. TLS with
--grpc-tls-cert/--grpc-tls-key (a non-loopback bind without it is said at start).

Also serves the standard health service (NOT_SERVING before shutdown) and reflection.
The port is bound exclusively (SO_REUSEPORT off): a port already taken is an error.
"""

from __future__ import annotations

import asyncio
import hmac
import math
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Protocol

import grpc
from google.protobuf.message import DecodeError
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from aec_dist.interfaces import Status, TestErrors
from aec_dist.status_proto import _test, change_key, to_proto
from aec_dist.v1 import status_pb2 as pb
from aec_dist.v1 import status_pb2_grpc as pb_grpc

SERVICE = pb.DESCRIPTOR.services_by_name["StatusService"].full_name
WATCH_POLL_S = 0.25
MIN_INTERVAL_S = 0.1
MAX_STREAMS = 16
ANONYMOUS_STREAMS = 8
"""Of the MAX_STREAMS WatchStatus streams, those a caller without the token may hold: the rest
stay for token holders (a dashboard, the status CLI), whatever anonymous clients open."""
MAX_CONCURRENT_RPCS = 64
SERVER_OPTIONS = [("grpc.so_reuseport", 0),
                  ("grpc.keepalive_time_ms", 60_000), ("grpc.keepalive_timeout_ms", 20_000),
                  ("grpc.http2.min_ping_interval_without_data_ms", 30_000),
                  ("grpc.max_connection_idle_ms", 600_000),
                  # a connection lives an hour (streams get 5 min more to end); `status --watch` reconnects
                  ("grpc.max_connection_age_ms", 3_600_000), ("grpc.max_connection_age_grace_ms", 300_000)]
"""Dead peers found by keepalive, idle and old connections closed: no client holds a slot for ever."""
MAX_HISTORY_POINTS = 5000


class GrpcError(RuntimeError):
    """The service cannot start (e.g. its port is taken)."""


class RunControl(Protocol):
    """What the service needs of a run (the Launcher provides it)."""

    def snapshot(self) -> Status: ...

    def curves(self, max_points: int) -> dict[str, list]: ...

    def request_checkpoint(self) -> dict: ...

    def request_stop(self, reason: str) -> None: ...

    def resize(self, count: int) -> dict: ...


class StatusServicer(pb_grpc.StatusServiceServicer):
    def __init__(self, run: RunControl, token: str, read_token: bool = False):
        self.run = run
        self._token = f"Bearer {token}".encode()
        self.read_token = read_token
        self.streams = 0
        self.anonymous_streams = 0
        # control calls and reads each in a pool of their own: a slow GetHistory never delays a StopRun
        self._control = ThreadPoolExecutor(2, thread_name_prefix="grpc-control")
        self._reads = ThreadPoolExecutor(2, thread_name_prefix="grpc-reads")

    def close(self) -> None:
        """End the call pools' threads (once the server has stopped, no call is left for them)."""
        for pool in (self._control, self._reads):
            pool.shutdown(wait=False, cancel_futures=True)

    def _authorised(self, context) -> bool:
        given = dict(context.invocation_metadata()).get("authorization", "")
        return hmac.compare_digest(given.encode(), self._token)

    async def _authorise(self, context) -> None:
        if not self._authorised(context):
            await context.abort(grpc.StatusCode.UNAUTHENTICATED,
                                "control calls need 'authorization: Bearer <token>' (see <run dir>/grpc_token)")

    async def _read(self, context) -> bool:
        """Whether this read may see the private config; refused without the token where reads need it."""
        if self.read_token:
            if not self._authorised(context):
                await context.abort(grpc.StatusCode.UNAUTHENTICATED,
                                    "this run's reads need 'authorization: Bearer <token>' too (--grpc-read-token)")
            return True
        return self._authorised(context)

    async def GetStatus(self, request, context):
        return to_proto(self.run.snapshot(), private=await self._read(context))

    async def WatchStatus(self, request, context):
        private = await self._read(context)
        interval = request.interval_s
        if not math.isfinite(interval) or not (interval == 0 or MIN_INTERVAL_S <= interval <= 3600):
            await context.abort(grpc.StatusCode.INVALID_ARGUMENT, f"interval_s must be 0 (on change) or in "
                                f"[{MIN_INTERVAL_S}, 3600], got {interval}")
        if self.streams >= MAX_STREAMS:
            await context.abort(grpc.StatusCode.RESOURCE_EXHAUSTED, f"{MAX_STREAMS} WatchStatus streams are open "
                                "already: close one, or poll with GetStatus")
        if not private and self.anonymous_streams >= ANONYMOUS_STREAMS:
            await context.abort(grpc.StatusCode.RESOURCE_EXHAUSTED, f"{ANONYMOUS_STREAMS} WatchStatus streams without "
                                "the token are open already (the others are kept for token holders): poll with "
                                "GetStatus, or watch with the token")
        self.streams += 1
        self.anonymous_streams += not private
        try:
            last = None
            while True:
                status = self.run.snapshot()
                key = change_key(status)
                if interval > 0 or key != last:
                    last = key
                    yield to_proto(status, private)
                    if status.state in ("done", "stopped", "failed"):
                        return
                await asyncio.sleep(interval if interval > 0 else WATCH_POLL_S)
        finally:
            self.streams -= 1
            self.anonymous_streams -= not private

    async def GetHistory(self, request, context):
        await self._read(context)
        if not 0 <= request.max_points <= MAX_HISTORY_POINTS:
            await context.abort(grpc.StatusCode.INVALID_ARGUMENT,
                                f"max_points must be in [0, {MAX_HISTORY_POINTS}], got {request.max_points}")
        curves = await asyncio.get_running_loop().run_in_executor(self._reads, self.run.curves,
                                                                  request.max_points or 500)
        history = pb.History(tests=[_test(TestErrors.from_record(t)) for t in curves["tests"]])
        for point in curves["losses"]:
            history.losses.add(episode=int(point["episode"]),
                               values={k: float(v) for k, v in point.items() if k not in ("episode", "n")})
        return history

    async def RequestCheckpoint(self, request, context):
        await self._authorise(context)
        try:
            info = await asyncio.get_running_loop().run_in_executor(self._control, self.run.request_checkpoint)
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
            done = await asyncio.get_running_loop().run_in_executor(self._control, self.run.resize, request.workers)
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

    def __init__(self, run: RunControl, address: str, token: str, read_token: bool = False,
                 tls: tuple[bytes, bytes] | None = None):
        """tls: (certificate chain, private key), PEM."""
        self.run, self.address, self.token, self.read_token, self.tls = run, address, token, read_token, tls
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
        server = grpc.aio.server(options=SERVER_OPTIONS, maximum_concurrent_rpcs=MAX_CONCURRENT_RPCS)
        self._servicer = StatusServicer(self.run, self.token, self.read_token)
        server.add_generic_rpc_handlers((_handlers(self._servicer),))
        self._health = health.aio.HealthServicer()
        health_pb2_grpc.add_HealthServicer_to_server(self._health, server)
        for name in ("", SERVICE):
            await self._health.set(name, health_pb2.HealthCheckResponse.SERVING)
        reflection.enable_server_reflection([SERVICE, health.SERVICE_NAME, reflection.SERVICE_NAME], server)
        try:
            if self.tls is not None:
                key_pair = ((self.tls[1], self.tls[0]),)
                self.port = server.add_secure_port(self.address, grpc.ssl_server_credentials(key_pair))
            else:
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
            self._servicer.close()
