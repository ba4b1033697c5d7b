"""A websocket policy server speaking openpi's protocol, over any object with the `Policy` interface.

    server = PolicyServer(Policy.load(export_dir), camera_map={"cam_high": "top"}, default_prompt="fold")
    server.run(host="0.0.0.0", port=8000)            # blocks; compiles (warmup) before listening
    with server.running(port=0) as url: ...          # in a background thread (tests, benchmarks)

Per connection: one binary frame with the metadata (msgpack), then for each binary msgpack
observation (optionally with a `realtime` field: real-time chunking, `serve.observation`; the metadata's
"realtime_chunking" says whether this server takes it) one binary msgpack reply {"actions": float32
(horizon, action_dim) in robot units,
"server_timing": {"infer_ms", "queue_ms", "prev_total_ms" (from the second reply on)}}.
`GET /healthz` on the same port answers 200 "OK". A bad request (not msgpack, a missing or
unknown key, a wrong shape or dtype, NaN, an unknown camera: any `ValueError` of the request
adapter or the policy, among them a chunk that would hold NaN or inf actions, never sent: `policy.action_checks`)
gets a text frame naming the problem and close code 1011; so does an
internal error (with its traceback in the log). Other connections and the process live on.

Inference runs in one worker thread fed in arrival order (a FIFO queue): the event loop keeps
answering /healthz, handshakes and decoding while a chunk is sampled, no request waits behind
more than the requests that arrived before it, and the policy sees one observation at a time
(batch 1, the size compiled at start, each with its own rng). `queue_ms` is how long a request
waited for the worker.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import gc
import http
import inspect
import logging
import socket
import statistics
import threading
import time
import traceback

import jax
import numpy as np
from websockets.asyncio.server import ServerConnection, serve
from websockets.exceptions import ConnectionClosed
from websockets.frames import CloseCode

from pointvla_jax.policy.action_checks import check_chunk
from pointvla_jax.policy.observation import example_observation
from pointvla_jax.serve.msgpack_numpy import packb, unpackb
from pointvla_jax.serve.observation import REALTIME_KEY, RNG_KEY, RequestAdapter

log = logging.getLogger("pointvla_jax.serve")
HEALTH_PATH = "/healthz"


# The largest request frame read by default: float32 frames of three 480x640 cameras and a 640x480 depth
# camera's (N, 6) float32 cloud are about 22 MB; a frame far past that is a client bug, not an observation.
DEFAULT_MAX_FRAME_BYTES = 64 * 2**20


class PolicyServer:
    """Serves `policy` (`metadata`, `sample(observation, rng)`) over websockets.

    `seed`: the key of a request without "rng" is fold_in(PRNGKey(seed), n), n counting such requests.
    """

    def __init__(self, policy, *, camera_map: dict[str, str] | None = None, default_prompt: str | None = None,
                 seed: int = 0, max_frame_bytes: int | None = DEFAULT_MAX_FRAME_BYTES):
        self.policy = policy
        # A client frame larger than this closes its connection with code 1009 (message too big) and the
        # limit in the reason, before the frame is read into memory; None: no limit.
        self.max_frame_bytes = max_frame_bytes
        # Requests without an rng (openpi's clients) get fold_in(PRNGKey(seed), n) for the n-th of them:
        # the policy is always called with an explicit key, one code path, warmed up once.
        self._base_key = jax.random.PRNGKey(seed)
        self._unkeyed_requests = 0
        self.adapter = RequestAdapter(policy.metadata, camera_map, default_prompt)
        # Real-time chunking needs a policy whose sample takes `realtime` (Policy does; a PolicyClient of
        # another server only where that one does).
        self.supports_realtime = "realtime" in inspect.signature(policy.sample).parameters and \
            bool(getattr(policy, "metadata", {}).get("realtime_chunking", True))
        self.metadata = {**policy.metadata, "server": "pointvla_jax.serve", "rng_key": RNG_KEY,
                         "client_cameras": self.adapter.client_cameras(), "default_prompt": self.adapter.default_prompt,
                         "realtime_chunking": {"key": REALTIME_KEY, "fields": ["previous_actions", "delay",
                                                                               "execute_horizon", "max_guidance",
                                                                               "schedule"]}
                         if self.supports_realtime else None}
        self._worker = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="policy-worker")
        self._warm = False
        self.requests_served = 0

    def warmup(self) -> None:
        """Compiles the policy for batch 1 (once), so the first request is as fast as the rest.

        One request's whole path (adapter, the server's key, sampling) on an example observation, on
        the worker thread. Not `policy.warmup` as well: its key is made differently (a first call with
        such a key gets jit cache entries of its own, 3-5x a steady call on the tiny policy), so it would
        add a second pass of the policy (1.6 s for a ScaleDP_L expert on 2 cores) and compile nothing
        that the request path does not compile itself.
        """
        if not self._warm:
            started = time.monotonic()
            example = example_observation(self.policy.metadata, prompt=self.adapter.default_prompt or "warm up")
            observation, rng = self.adapter(example)
            self._worker.submit(self._infer, observation, rng, time.monotonic()).result()
            if self.supports_realtime:  # the guided sampler is a second program: compile it now too
                horizon, action_dim = self._chunk_shape()
                realtime = RequestAdapter.realtime({REALTIME_KEY: {
                    "previous_actions": np.zeros((horizon // 2, action_dim), np.float32),
                    "delay": min(1, horizon - horizon // 2)}}, horizon)
                self._worker.submit(self._infer, observation, rng, time.monotonic(), realtime).result()
            self._unkeyed_requests = 0  # the warm-up's key is not taken from the clients' sequence
            # Collect the loading and compilation garbage now, and keep what is left out of later
            # collections, so that no early request pays for a full collection of it.
            gc.collect()
            gc.freeze()
            self._warm = True
            log.info("policy compiled in %.1f s", time.monotonic() - started)

    # --- inference (worker thread) -----------------------------------------------------------------

    def _chunk_shape(self) -> tuple[int, int]:
        """(horizon, action_dim) of the policy's chunks, from its metadata."""
        return int(self.policy.metadata["action_horizon"]), int(self.policy.metadata["action_dim"])

    def _infer(self, observation: dict, rng: np.ndarray | None, enqueued: float,
               realtime=None) -> tuple[np.ndarray, float, float]:
        started = time.monotonic()
        if rng is None:  # only this worker thread counts, so no lock
            rng = np.asarray(jax.random.fold_in(self._base_key, self._unkeyed_requests))
            self._unkeyed_requests += 1
        # Both kinds of key reach the policy made alike (a jax array from numpy key data): a key made
        # otherwise (e.g. a jit output) gets jit cache entries of its own, compiled on its first use.
        if realtime is None:
            actions = self.policy.sample(observation, rng=jax.numpy.asarray(rng))
        else:
            actions = self.policy.sample(observation, rng=jax.numpy.asarray(rng), realtime=realtime)
        # Never a NaN or inf action on the wire, whatever the policy (a `Policy` refuses one itself, naming the
        # input; a relayed PolicyClient may not): a ValueError, so the client gets "bad request: ...".
        actions = check_chunk(actions, source=type(self.policy).__name__)
        return actions, (time.monotonic() - started) * 1e3, (started - enqueued) * 1e3

    # --- websocket side (event loop) ---------------------------------------------------------------

    @staticmethod
    def _health(connection: ServerConnection, request):
        if request.path == HEALTH_PATH:
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        return None  # go on with the websocket handshake

    @staticmethod
    async def _refuse(connection: ServerConnection, text: str, reason: str) -> None:
        with contextlib.suppress(ConnectionClosed):
            await connection.send(text)  # a str is sent as a text frame: openpi's clients raise on it
            await connection.close(code=CloseCode.INTERNAL_ERROR, reason=reason)

    async def _handle(self, connection: ServerConnection) -> None:
        peer = connection.remote_address
        log.info("connection from %s", peer)
        loop = asyncio.get_running_loop()
        latencies = []
        prev_total_ms = None
        try:
            await connection.send(packb(self.metadata))
            while True:
                message = await connection.recv()
                received = time.monotonic()
                try:
                    if isinstance(message, str):
                        raise ValueError("expected a binary msgpack frame, got a text frame")
                    request = unpackb(message)
                    observation, rng = self.adapter(request)
                    realtime = None
                    if isinstance(request, dict) and request.get(REALTIME_KEY) is not None:
                        if not self.supports_realtime:
                            raise ValueError(f"this server's policy ({type(self.policy).__name__}) does not "
                                             f"sample with real-time chunking: send no {REALTIME_KEY!r} field")
                        realtime = RequestAdapter.realtime(request, self._chunk_shape()[0])
                    actions, infer_ms, queue_ms = await loop.run_in_executor(
                        self._worker, self._infer, observation, rng, time.monotonic(), realtime)
                except ValueError as error:
                    log.warning("bad request from %s: %s", peer, error)
                    await self._refuse(connection, f"bad request: {error}", "bad request")
                    return
                except Exception as error:  # the policy failed: report it, keep the process serving
                    log.error("inference failed for %s:\n%s", peer, traceback.format_exc())
                    await self._refuse(connection, f"internal server error: {type(error).__name__}: {error}\n"
                                                   f"{traceback.format_exc()}", "internal server error")
                    return
                timing = {"infer_ms": infer_ms, "queue_ms": queue_ms}
                if prev_total_ms is not None:
                    timing["prev_total_ms"] = prev_total_ms
                await connection.send(packb({"actions": actions, "server_timing": timing}))
                prev_total_ms = (time.monotonic() - received) * 1e3
                latencies.append(prev_total_ms)
                self.requests_served += 1
        except ConnectionClosed:
            pass
        finally:
            if latencies:
                log.info("%s closed after %d requests, median %.1f ms per request", peer, len(latencies),
                         statistics.median(latencies))
            else:
                log.info("%s closed", peer)

    async def serve(self, host: str, port: int, *, started=None, stop: asyncio.Future | None = None,
                    sock: socket.socket | None = None) -> None:
        """Listens until `stop` resolves (forever if None); calls `started(port)` once listening.

        `sock`: a socket bound already (`bind_socket`), listened on instead of binding `host`:`port`."""
        where = dict(sock=sock) if sock is not None else dict(host=host, port=port)
        async with serve(self._handle, **where, compression=None, max_size=self.max_frame_bytes,
                         process_request=self._health) as server:
            bound = server.sockets[0].getsockname()[1]
            log.info("serving on ws://%s:%d (health: http://%s:%d%s)", host, bound, host, bound, HEALTH_PATH)
            if started is not None:
                started(bound)
            await (stop if stop is not None else asyncio.get_running_loop().create_future())

    def run(self, host: str = "0.0.0.0", port: int = 8000, sock: socket.socket | None = None) -> None:
        """Compiles, then serves until interrupted (Ctrl-C / SIGTERM); on `sock` if given (bound before loading)."""
        self.warmup()
        try:
            asyncio.run(self._serve_until_signal(host, port, sock))
        except KeyboardInterrupt:
            pass
        finally:
            self._worker.shutdown(wait=False, cancel_futures=True)
            log.info("stopped after %d requests", self.requests_served)

    async def _serve_until_signal(self, host: str, port: int, sock: socket.socket | None = None) -> None:
        import signal

        loop = asyncio.get_running_loop()
        stop = loop.create_future()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, lambda: stop.done() or stop.set_result(None))
        await self.serve(host, port, stop=stop, sock=sock)

    @contextlib.contextmanager
    def running(self, host: str = "127.0.0.1", port: int = 0, timeout: float = 30.0):
        """Compiles, serves in a daemon thread, yields "ws://HOST:PORT", stops on exit."""
        self.warmup()
        loop = asyncio.new_event_loop()
        stop = loop.create_future()
        bound = concurrent.futures.Future()
        errors = []

        def main():
            try:
                loop.run_until_complete(self.serve(host, port, started=bound.set_result, stop=stop))
            except BaseException as error:  # surfaced to the caller below
                errors.append(error)
                if not bound.done():
                    bound.set_exception(error)
            finally:
                loop.close()

        thread = threading.Thread(target=main, name="policy-server", daemon=True)
        thread.start()
        try:
            yield f"ws://{host}:{bound.result(timeout=timeout)}"
        finally:
            loop.call_soon_threadsafe(lambda: stop.done() or stop.set_result(None))
            thread.join(timeout=timeout)
            if errors:
                raise errors[0]


def bind_socket(host: str, port: int) -> socket.socket:
    """A TCP socket bound to `host`:`port` (not listening yet: clients are refused until the policy is compiled).

    Bound before the policy is loaded, so a port in use is a one-line error at once, not after the loading
    and compilation. Raises OSError saying which port and what to do.
    """
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # a restarted server rebinds at once
    try:
        sock.bind((host, port))
    except OSError as error:
        sock.close()
        raise OSError(error.errno, f"cannot listen on {host}:{port} ({error.strerror}): another process (a server "
                                   "still running?) uses that port; stop it or pass another --port") from None
    return sock
