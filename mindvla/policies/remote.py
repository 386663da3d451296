"""openpi's websocket policy protocol: a batching server for a run (``mindvla serve``) and a client policy
(``mindvla eval --policy ws://HOST:PORT``) that evaluates any server speaking it on mindvla's protocols.

    mindvla serve --run runs/a6 --host 127.0.0.1 --port 8000
    mindvla eval --policy ws://127.0.0.1:8000 --suite libero_goal --workers 4

Wire format (as openpi's ``websocket_policy_server`` / ``websocket_client_policy``): binary msgpack frames;
numpy arrays travel as ``{"__ndarray__": True, "data": bytes, "dtype": str, "shape": list}`` (openpi's
``msgpack_numpy``; the ``msgpack-numpy`` package's ``{"nd", "type", "shape", "data"}`` form is read too). On
connect the server sends its metadata; then each request is an observation and each reply is
``{"actions": [H, A] float32, "server_timing": {...}}``. A request that cannot be served gets a text frame
with one line saying why, and the connection stays open (openpi's server closes it; its client raises on
the text either way). ``GET /healthz`` answers 200.

Request keys: ``observation/image`` and ``observation/wrist_image`` (uint8 [H, W, 3], any size; oriented as
the metadata's ``image_orientation`` says: "libero" = how openpi's LIBERO client sends them, robosuite's raw
frame rotated 180°, i.e. the upright image mirrored left-right; "upright" = mindvla's own), ``observation/state``
(float [S]) and ``prompt`` (str). mindvla's client adds ``reset`` (bool) and ``seed`` (int) at each episode
start: the server then empties that connection's history window and draws the episode's diffusion noise
from ``seed``, so a deterministic server gives per-episode deterministic evaluation. Each connection holds
one episode's state (the observations it was sent, one per chunk, as openpi's servers see them).

Batching: requests that arrive while a forward pass runs (or within ``wait_ms``) go into the next one; with
``row_invariant`` the network still runs one row at a time (bit-identical to in-process evaluation on CPU),
otherwise all rows in one pass.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import json
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlparse

import msgpack
import numpy as np

from mindvla.errors import UsageError, UserError
from mindvla.formats.lerobot import ORIENTATIONS, mirror  # the LIBERO ports' image orientation, one definition

IMAGE_KEYS = {"observation/image": "agentview_rgb", "observation/wrist_image": "eye_in_hand_rgb"}
STATE_KEY, PROMPT_KEY = "observation/state", "prompt"


class RequestError(UserError):
    """A request the server cannot serve; its text goes back to the client."""


class RemoteError(UserError):
    """A policy server that cannot be reached or answered with an error."""


# ---------------------------------------------------------------- wire format (hand-written: openpi's
# array encoding differs from the msgpack-numpy package's, and both must be read)


def _pack_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind in "VOc":
            raise TypeError(f"cannot send arrays of dtype {obj.dtype}")
        return {b"__ndarray__": True, b"data": np.ascontiguousarray(obj).tobytes(), b"dtype": obj.dtype.str,
                b"shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot send {type(obj).__name__}")


def _unpack_hook(obj: dict) -> Any:
    def get(*names: str) -> Any:
        for n in names:
            for k in (n, n.encode()):
                if k in obj:
                    return obj[k]
        return None

    if get("__ndarray__"):  # copied: a frombuffer view is read-only, and torch warns on those
        return np.frombuffer(get("data"), dtype=np.dtype(get("dtype"))).reshape(get("shape")).copy()
    if get("__npgeneric__"):
        return np.dtype(get("dtype")).type(get("data"))
    if get("nd") is not None and get("type") is not None:  # msgpack-numpy's form
        return np.frombuffer(get("data"), dtype=np.dtype(get("type"))).reshape(get("shape")).copy()
    return {k.decode() if isinstance(k, bytes) else k: v for k, v in obj.items()}


def packb(obj: Any) -> bytes:
    return msgpack.packb(obj, default=_pack_default, use_bin_type=True)


def unpackb(data: bytes) -> Any:
    return msgpack.unpackb(data, object_hook=_unpack_hook, raw=False, strict_map_key=False)


# ---------------------------------------------------------------- server


def parse_request(message: Any, state_dim: int, images: str) -> dict[str, Any]:
    """A request frame -> a mindvla observation dict (upright images); RequestError saying what is wrong."""
    if isinstance(message, str):
        raise RequestError("expected a binary msgpack frame, got text")
    try:
        req = unpackb(message)
    except Exception as e:  # noqa: BLE001 - msgpack raises several types for bad bytes
        raise RequestError(f"not a msgpack message ({type(e).__name__})") from None
    if not isinstance(req, dict):
        raise RequestError(f"a request must be a map, got {type(req).__name__}")
    missing = [k for k in (*IMAGE_KEYS, STATE_KEY, PROMPT_KEY) if k not in req]
    if missing:
        raise RequestError(f"request lacks {', '.join(repr(k) for k in missing)}")
    obs: dict[str, Any] = {}
    for key, ours in IMAGE_KEYS.items():
        img = req[key]
        if not isinstance(img, np.ndarray) or img.dtype != np.uint8 or img.ndim != 3 or img.shape[-1] != 3 \
                or min(img.shape[:2]) < 8:
            desc = f"{list(img.shape)} {img.dtype}" if isinstance(img, np.ndarray) else type(img).__name__
            raise RequestError(f"{key} must be a uint8 [H, W, 3] array (H, W >= 8), got {desc}")
        obs[ours] = mirror(img) if images == "libero" else img
    state = req[STATE_KEY]
    if not isinstance(state, np.ndarray | list) or np.asarray(state).dtype.kind not in "fiu":
        raise RequestError(f"{STATE_KEY} must be a numeric array")
    state = np.asarray(state, np.float32).reshape(-1)
    if state.shape[0] != state_dim:
        raise RequestError(f"{STATE_KEY} has {state.shape[0]} values, the policy takes {state_dim}")
    if not np.isfinite(state).all():
        raise RequestError(f"{STATE_KEY} has NaN or infinite values")
    if not isinstance(req[PROMPT_KEY], str):
        raise RequestError(f"{PROMPT_KEY} must be a string")
    obs.update(state=state, language=req[PROMPT_KEY], reset=bool(req.get("reset", False)))
    seed = req.get("seed")
    if seed is not None and not isinstance(seed, int | np.integer):
        raise RequestError("seed must be an integer")
    obs["seed"] = None if seed is None else int(seed)
    return obs


@dataclass
class _Pending:
    conn: Any  # the connection's state (its Slot)
    obs: dict[str, Any]
    future: asyncio.Future


class PolicyServer:
    """Serves one ``mindvla.policies.learned.Policy`` over the openpi protocol, batching concurrent requests."""

    def __init__(self, policy: Any, host: str = "127.0.0.1", port: int = 8000, images: str = "libero",
                 wait_ms: float = 2.0, max_batch: int = 64):
        if images not in ORIENTATIONS:
            raise UsageError(f"--images must be one of {', '.join(ORIENTATIONS)}, got {images!r}")
        self.policy, self.host, self.port, self.images = policy, host, port, images
        self.wait_s, self.max_batch = wait_ms / 1000.0, max_batch
        self.requests = self.batches = self.rejected = 0  # counters (served, forward passes, bad requests)
        self.batch_sizes: list[int] = []
        self._pending: list[_Pending] = []
        self._ready: threading.Event = threading.Event()
        self._stop: asyncio.Event | None = None
        self._wake: asyncio.Event | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        from mindvla.evaluation.heldout import training_render

        m = policy.config.model
        trained = training_render(policy.run_dir) or {}
        self.metadata = {
            "server": "mindvla", "protocol": "openpi-websocket", "checkpoint_hash": policy.checkpoint_hash,
            "run": Path(policy.run_dir).name, "action_dim": int(policy.action_dim),
            "state_dim": int(policy.state_dim), "action_horizon": int(policy.model.action_head.chunk),
            "image_orientation": images, "model_image_size": int(m.image_size), "history": int(m.history),
            "image_size": trained.get("image_size"),  # the training demos' render size: render at it
            "row_invariant": bool(policy.row_invariant), "keys": [*IMAGE_KEYS, STATE_KEY, PROMPT_KEY],
        }

    # -- forward passes (in a worker thread; the event loop keeps reading requests meanwhile)
    def _serve_batch(self, batch: list[_Pending]) -> list[Any]:
        results: list[Any] = [None] * len(batch)
        live = []
        for j, p in enumerate(batch):
            try:
                if p.obs["reset"] or p.conn["slot"] is None:
                    p.conn["slot"] = self.policy.new_slot(p.obs["seed"] if p.obs["seed"] is not None else 0)
                self.policy.observe(p.conn["slot"], p.obs, "request")
                live.append(j)
            except UserError as e:
                results[j] = RequestError(str(e))
        if live:
            t0 = time.perf_counter()
            chunks = self.policy.plan([batch[j].conn["slot"] for j in live])
            infer_ms = 1000 * (time.perf_counter() - t0)
            for j, chunk in zip(live, chunks):
                results[j] = {"actions": self.policy.unnormalize(batch[j].conn["slot"], chunk),
                              "server_timing": {"infer_ms": infer_ms, "batch": len(live)}}
            self.batches += 1
            self.batch_sizes.append(len(live))
        return results

    async def _batcher(self) -> None:
        loop = asyncio.get_running_loop()
        while not self._stop.is_set():
            if not self._pending:
                self._wake.clear()
                await self._wake.wait()
                continue
            await asyncio.sleep(self.wait_s)  # let concurrent requests join this pass
            batch, self._pending = self._pending[: self.max_batch], self._pending[self.max_batch:]
            try:
                results = await loop.run_in_executor(None, self._serve_batch, batch)
            except Exception as e:  # noqa: BLE001 - a failed pass answers its requests; the server lives on
                results = [RequestError(f"inference failed: {type(e).__name__}: {e}")] * len(batch)
            for p, r in zip(batch, results):
                if not p.future.done():
                    p.future.set_result(r)

    async def _handler(self, ws: Any) -> None:
        import websockets

        conn = {"slot": None}
        try:
            await ws.send(packb(self.metadata))
            async for message in ws:
                try:
                    obs = parse_request(message, int(self.policy.state_dim), self.images)
                except RequestError as e:
                    self.rejected += 1
                    await ws.send(f"bad request: {e}")
                    continue
                fut = asyncio.get_running_loop().create_future()
                self._pending.append(_Pending(conn, obs, fut))
                self._wake.set()
                result = await fut
                if isinstance(result, Exception):
                    self.rejected += 1
                    await ws.send(f"bad request: {result}")
                else:
                    self.requests += 1
                    await ws.send(packb(result))
        except websockets.ConnectionClosed:
            pass

    @staticmethod
    def _health(connection: Any, request: Any) -> Any:
        from http import HTTPStatus

        if request.path == "/healthz":
            return connection.respond(HTTPStatus.OK, "OK\n")
        return None

    async def run(self) -> None:
        """Serve until ``stop()``."""
        import websockets

        self._loop = asyncio.get_running_loop()
        self._stop, self._wake = asyncio.Event(), asyncio.Event()
        async with websockets.serve(self._handler, self.host, self.port, process_request=self._health,
                                    max_size=None, compression=None) as server:
            self.port = server.sockets[0].getsockname()[1]  # the real port when 0 was asked
            self._ready.set()
            batcher = asyncio.create_task(self._batcher())
            await self._stop.wait()
            batcher.cancel()

    def start_in_thread(self) -> threading.Thread:
        """Run the server in a daemon thread (tests, notebooks); returns once it listens."""
        t = threading.Thread(target=lambda: asyncio.run(self.run()), daemon=True)
        t.start()
        if not self._ready.wait(30):
            raise RemoteError(f"policy server did not start on {self.host}:{self.port}")
        return t

    def stop(self) -> None:
        """Ask the server to stop (from any thread). Both events are set in one callback: once ``_stop`` is set
        the loop may finish and close before a second callback could be scheduled."""
        if self._loop is not None and self._stop is not None:
            stop, wake = self._stop, self._wake

            def _set() -> None:
                stop.set()
                wake.set()

            try:
                self._loop.call_soon_threadsafe(_set)
            except RuntimeError:  # the loop has already closed: the server has stopped
                pass


def serve(run_dir: str | Path, host: str = "127.0.0.1", port: int = 8000, device: str = "cpu",
          images: str = "libero", row_invariant: bool = False, checkpoint: str | None = None) -> None:
    """``mindvla serve``: load the run's policy and serve it until interrupted."""
    from mindvla.policies.learned import load_policy

    policy = load_policy(run_dir, device=device, checkpoint=checkpoint)
    policy.row_invariant = row_invariant
    server = PolicyServer(policy, host, port, images=images)
    print(f"serving {run_dir} (checkpoint {policy.checkpoint_hash[:12]}) on ws://{host}:{port} "
          f"(images {images}, batched{' row by row' if row_invariant else ''}); GET /healthz", flush=True)
    asyncio.run(server.run())


# ---------------------------------------------------------------- client


class RemotePolicy:
    """A policy behind a websocket server (``ws://HOST:PORT[?replan=N]``), through the evaluation API.

    One connection per environment slot. An environment asks for a chunk when it has executed the last
    one's first ``replan`` actions (default: all of them); every slot's request goes out before any reply
    is read, so the server can batch them."""

    needs_expert = False
    needs_images = True
    state_dim = None

    def __init__(self, url: str, timeout: float = 300.0):
        u = urlparse(url)
        if u.scheme not in ("ws", "wss") or not u.hostname:
            raise UsageError(f"--policy {url!r}: a remote policy is ws://HOST:PORT[?replan=N]")
        q = parse_qs(u.query)
        self.url, self.timeout = url, timeout
        self.address = f"{u.scheme}://{u.hostname}:{u.port or 8000}{u.path or ''}"
        try:
            self.replan = int(q["replan"][0]) if "replan" in q else None
        except ValueError:
            raise UsageError(f"--policy {url!r}: replan must be an integer") from None
        self._stack = contextlib.ExitStack()  # the open connections (closed by close() / reset())
        self._connect().close()  # the metadata
        meta = self.metadata
        self.action_dim = meta.get("action_dim")
        self.state_dim = meta.get("state_dim")
        self.image_size = meta.get("image_size")  # evaluation renders at it unless --image-size says otherwise
        self.images = meta.get("image_orientation", "libero")  # openpi's LIBERO servers expect that
        digest = hashlib.sha256(json.dumps(meta, sort_keys=True, default=str).encode()).hexdigest()[:12]
        self.checkpoint_hash = f"remote-{meta.get('checkpoint_hash', digest)}"
        self.config = {"policy": url, "server_metadata": meta}
        self._conns: list[Any] = []
        self._queue: list[list[np.ndarray]] = []
        self._reset: list[int | None] = []

    def _connect(self) -> Any:
        from websockets.sync.client import connect

        try:
            # entered at once (websockets >= 17.1 asks for that); closed through close()
            ws = connect(self.address, max_size=None, compression=None, open_timeout=30).__enter__()
            self.metadata = unpackb(ws.recv(timeout=self.timeout))
        except (OSError, TimeoutError) as e:
            raise RemoteError(f"policy server {self.address}: cannot connect ({e})") from None
        if not isinstance(self.metadata, dict):
            raise RemoteError(f"policy server {self.address}: its first message is not metadata")
        return ws

    def close(self) -> None:
        self._stack.close()
        self._conns = []

    def reset(self, batch_size: int) -> None:
        self.close()
        self._conns = [self._connect() for _ in range(batch_size)]
        for ws in self._conns:
            self._stack.callback(ws.close)
        self._queue = [[] for _ in range(batch_size)]
        self._reset = [0] * batch_size

    def needs_frame(self, i: int) -> bool:
        """Only a slot that will ask for a new chunk sends its next observation."""
        return not self._queue[i]

    def reset_env(self, i: int, seed: int | None = None) -> None:
        self._queue[i] = []
        self._reset[i] = 0 if seed is None else int(seed)

    def _request(self, i: int, obs: dict[str, Any]) -> dict[str, Any]:
        img = {k: np.asarray(obs[ours]) for k, ours in IMAGE_KEYS.items()}
        if self.images == "libero":
            img = {k: mirror(v) for k, v in img.items()}
        req = {**img, STATE_KEY: np.asarray(obs["state"], np.float32), PROMPT_KEY: str(obs.get("language", ""))}
        if self._reset[i] is not None:
            req.update(reset=True, seed=self._reset[i])
            self._reset[i] = None
        return req

    def act(self, obs_batch: list[dict[str, Any]]) -> np.ndarray:
        if len(obs_batch) != len(self._conns):
            self.reset(len(obs_batch))
        todo = [i for i in range(len(obs_batch)) if not self._queue[i]]
        for i in todo:
            self._conns[i].send(packb(self._request(i, obs_batch[i])))
        for i in todo:
            reply = self._conns[i].recv(timeout=self.timeout)
            if isinstance(reply, str):
                raise RemoteError(f"policy server {self.address}: {reply.strip().splitlines()[-1]}")
            actions = np.asarray(unpackb(reply)["actions"], np.float32)
            self._queue[i] = list(actions[: self.replan or len(actions)])
        return np.stack([self._queue[i].pop(0) for i in range(len(obs_batch))])
