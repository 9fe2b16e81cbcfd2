"""The openpi websocket policy server in front of a ``Policy``: metadata frame, msgpack requests, ``GET /healthz``.

Why this shape: evaluation clients (LIBERO, SimplerEnv, a real robot) already speak openpi's protocol through the
published ``openpi-client``, so speaking it exactly lets them drive a MotionVLA checkpoint unchanged. Unlike openpi's
server, a bad request never ends the connection: it gets one text frame naming what was wrong (the client raises it)
and the loop continues. Model calls run on one worker thread (JAX work is serialized; connections stay responsive on
the event loop) and requests that wait at the same time are batched up to ``max_batch``.

The metadata frame adds what a client needs to reproduce the training observation (``policy.observation``); a
request naming another dataset (``unnorm_key``) or sending another robot's state width is refused. No keepalive
pings by default: a client blocked in its simulator for minutes (creating a LIBERO environment) is normal and
must not be dropped (``keepalive_s`` turns pings on). An address that cannot be bound (a host name that does not
resolve, a port in use) is one ``ServerAddressError`` naming it, at once (``check_address`` runs before the
checkpoint loads).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import dataclasses
import errno
import http
import logging
import os
import socket
import threading
import time

import numpy as np

from motionvla_jax.policy import wire
from motionvla_jax.policy.observation import RequestMismatchError, check_request
from motionvla_jax.policy.inputs import Fields
from motionvla_jax.policy.policy import Policy, PolicyInputError

logger = logging.getLogger(__name__)
ERROR_PREFIX = "motionvla server: bad request: "


@dataclasses.dataclass(frozen=True)
class ServerConfig:
    host: str = "127.0.0.1"
    port: int = 8000  # 0 = any free port (tests)
    max_message_mb: float = 32.0  # larger requests are answered with an error; 4x this is not read at all
    max_batch: int = 1  # requests waiting together are run as one batch of up to this many
    # None: no keepalive pings (a client busy in its simulator is never dropped); S: ping every S seconds and drop a
    # peer that has not answered within S more (dead network peers are then closed)
    keepalive_s: float | None = None

    def __post_init__(self):
        if not 0 <= self.port < 65536:
            raise ValueError(f"ServerConfig.port must be in [0, 65536), got {self.port}")
        if not self.max_message_mb > 0:
            raise ValueError(f"ServerConfig.max_message_mb must be > 0, got {self.max_message_mb}")
        if self.max_batch < 1:
            raise ValueError(f"ServerConfig.max_batch must be >= 1, got {self.max_batch}")
        if self.keepalive_s is not None and not self.keepalive_s > 0:
            raise ValueError(f"ServerConfig.keepalive_s must be > 0 or None (no pings), got {self.keepalive_s}")

    @property
    def soft_limit(self) -> int:
        return int(self.max_message_mb * 2**20)


class ServerAddressError(ValueError):
    """The server cannot listen on its address; the message names host, port and the reason."""


_HINTS = {errno.EADDRINUSE: "another process listens on that port: stop it or pass another --port (0 = any free port)",
          errno.EACCES: "ports below 1024 need privileges: pass a --port of 1024 or more",
          errno.EADDRNOTAVAIL: "that address is not one of this machine's: use 127.0.0.1, 0.0.0.0 or an interface's "
                               "address"}


def address_error(host: str, port: int, err: OSError) -> ServerAddressError:
    if isinstance(err, socket.gaierror):
        return ServerAddressError(f"cannot listen on ws://{host}:{port}: host {host!r} does not resolve "
                                  f"({err.strerror or err}); pass --host 127.0.0.1, 0.0.0.0 or a name of this machine")
    hint = _HINTS.get(err.errno, "")
    reason = os.strerror(err.errno) if err.errno else str(err)  # asyncio wraps the reason in a longer sentence
    return ServerAddressError(f"cannot listen on ws://{host}:{port}: {reason}" + (f"; {hint}" if hint else ""))


def check_address(host: str, port: int) -> None:
    """Binds (and releases) every address ``host`` resolves to at ``port``, as the server will, so a bad address
    is one ``ServerAddressError`` before a checkpoint is loaded."""
    try:
        infos = socket.getaddrinfo(host or None, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except socket.gaierror as err:
        raise address_error(host, port, err) from None
    for family, kind, proto, _, address in infos:
        with socket.socket(family, kind, proto) as probe:
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as asyncio's create_server does
            if family == socket.AF_INET6:
                probe.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_V6ONLY, 1)
            try:
                probe.bind(address)
            except OSError as err:
                raise address_error(host, port, err) from None


@dataclasses.dataclass
class _Job:
    request: wire.Request
    future: asyncio.Future
    queued: float

# A request's parts by their wire keys in error lines (the wire checked the images' dtype and shape already)
_FIELDS = Fields(image=repr(wire.IMAGE_KEY), instruction="prompt", motion="motion", wrist_image=repr(wire.WRIST_KEY),
                 state=repr(wire.STATE_KEY))


class PolicyServer:
    """``start()`` in a background thread (tests, load tests) or ``serve_forever()`` in the foreground (CLI)."""

    def __init__(self, policy: Policy, config: ServerConfig = ServerConfig()):
        if not policy.generates_actions:
            raise PolicyInputError(f"checkpoint of stage {policy.stage!r} predicts no actions; serve a finetune or "
                                   "action_only checkpoint")
        self.policy, self.config = policy, config
        self._metadata = wire.packb(policy.metadata)  # with its "observation" entry (policy/observation.py)
        self._error: ServerAddressError | None = None
        self._executor = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="motionvla-policy")
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._stop: asyncio.Event | None = None
        self.port: int | None = None
        self.counts = {"connections": 0, "requests": 0, "replies": 0, "errors": 0}

    # ---- lifecycle ------------------------------------------------------------------------------------------------
    def start(self, timeout: float = 60.0) -> PolicyServer:
        self._thread = threading.Thread(target=lambda: asyncio.run(self._main()), name="motionvla-server",
                                        daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout):
            raise RuntimeError(f"server did not start within {timeout} s")
        if self._error is not None:
            self._executor.shutdown(wait=False)
            raise self._error
        return self

    def stop(self) -> None:
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        if self._thread is not None:
            self._thread.join(30)
        self._executor.shutdown(wait=False)

    def serve_forever(self) -> None:
        asyncio.run(self._main())
        if self._error is not None:
            raise self._error

    def wait(self) -> None:
        """Blocks until a started server stops."""
        while self._thread is not None and self._thread.is_alive():
            self._thread.join(0.5)

    def __enter__(self) -> PolicyServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    async def _main(self) -> None:
        from websockets.asyncio.server import serve

        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        self._queue: asyncio.Queue[_Job] = asyncio.Queue()
        try:
            server = await serve(self._handle, self.config.host, self.config.port, compression=None,
                                 max_size=4 * self.config.soft_limit, process_request=self._http,
                                 ping_interval=self.config.keepalive_s, ping_timeout=self.config.keepalive_s)
        except OSError as err:  # the address: a name that does not resolve, a port in use, no privilege
            self._error = address_error(self.config.host, self.config.port, err)
            self._ready.set()
            return
        worker = asyncio.create_task(self._worker())
        async with server:
            self.port = server.sockets[0].getsockname()[1]
            logger.info("serving %s on ws://%s:%d", self.policy.checkpoint or "policy", self.config.host, self.port)
            self._ready.set()
            await self._stop.wait()
        worker.cancel()

    # ---- HTTP and websocket handlers ------------------------------------------------------------------------------
    def _http(self, connection, request):
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if "upgrade" not in request.headers.get("Connection", "").lower():
            return connection.respond(http.HTTPStatus.NOT_FOUND,
                                      "not found: connect with a websocket, or GET /healthz\n")
        return None

    async def _handle(self, websocket) -> None:
        from websockets.exceptions import ConnectionClosed

        self.counts["connections"] += 1
        prev_total_ms = None
        try:
            await websocket.send(self._metadata)
            while True:
                message = await websocket.recv()
                start = time.perf_counter()
                self.counts["requests"] += 1
                try:
                    request = self._parse(message)
                    job = _Job(request, self._loop.create_future(), time.perf_counter())
                    await self._queue.put(job)
                    result, timing = await job.future
                except (wire.WireError, PolicyInputError, RequestMismatchError) as err:
                    self.counts["errors"] += 1
                    await websocket.send(ERROR_PREFIX + str(err))
                    continue
                timing["prev_total_ms"] = prev_total_ms
                reply = {"actions": result.action[None].astype(np.float32), "motion": result.motion,
                         "server_timing": timing}
                await websocket.send(wire.packb(reply))
                self.counts["replies"] += 1
                prev_total_ms = 1e3 * (time.perf_counter() - start)
        except ConnectionClosed:
            pass

    def _parse(self, message) -> wire.Request:
        if isinstance(message, str):
            raise wire.WireError("expected a binary msgpack frame, got a text frame")
        if len(message) > self.config.soft_limit:
            raise wire.WireError(f"message of {len(message)} bytes is larger than the server's limit of "
                                 f"{self.config.soft_limit} bytes (--max-message-mb)")
        obj = wire.unpackb(message)
        request = wire.parse_request(obj)
        keys = {k.decode("utf-8", "replace") if isinstance(k, bytes) else k: v for k, v in obj.items()}
        check_request(self.policy, keys, request.state)
        return request

    # ---- the model worker -----------------------------------------------------------------------------------------
    async def _worker(self) -> None:
        while True:
            jobs = [await self._queue.get()]
            while len(jobs) < self.config.max_batch and not self._queue.empty():
                jobs.append(self._queue.get_nowait())
            picked = time.perf_counter()
            try:
                outcomes = await self._loop.run_in_executor(self._executor, self._infer, jobs)
            except Exception as err:  # noqa: BLE001  (one failed batch must not stop the server)
                logger.exception("policy call failed")
                outcomes = [PolicyInputError(f"policy failed: {type(err).__name__}: {err}")] * len(jobs)
            for job, outcome in zip(jobs, outcomes):
                if job.future.done():
                    continue
                if isinstance(outcome, Exception):
                    job.future.set_exception(outcome)
                else:
                    result, timing = outcome
                    timing["queue_ms"] = 1e3 * (picked - job.queued)
                    job.future.set_result((result, timing))

    def _infer(self, jobs: list[_Job]) -> list:
        """Runs on the worker thread. Each request is checked and prepared alone, once (``Policy.prepare``), so one
        bad one fails only itself; the prepared rows go to the model as they are."""
        started = time.perf_counter()
        rows, good, outcomes = [], [], [None] * len(jobs)
        for i, job in enumerate(jobs):
            request = job.request
            try:
                rows.append(self.policy.prepare(request.image, request.prompt, motion=request.motion,
                                                wrist_image=request.wrist_image, state=request.state,
                                                fields=_FIELDS))
                good.append(i)
            except PolicyInputError as err:
                outcomes[i] = err
        if not good:
            return outcomes
        pad = (self.config.max_batch - len(rows)) if self.config.max_batch > 1 else 0  # one batch shape: no recompiles
        batch = self.policy.infer_prepared(rows + [rows[0]] * pad, started=started)
        timing = {"infer_ms": batch.timing["infer_ms"], "preprocess_ms": batch.timing["preprocess_ms"]}
        for row, i in enumerate(good):
            outcomes[i] = (batch.row(row), dict(timing))
        return outcomes


def serve(policy: Policy, config: ServerConfig = ServerConfig()) -> None:
    """Blocks serving ``policy`` until interrupted."""
    PolicyServer(policy, config).serve_forever()
