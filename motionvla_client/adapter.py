"""One interface for "the policy" whether it is a ``motionvla serve`` server or an object in this process.

Why: the benchmark loops (``libero.py``, ``simpler.py``) should not care where the model runs. A server is reached
through the published ``openpi-client`` package (``WebsocketClientPolicy``: openpi's msgpack-numpy wire format, the
metadata frame on connect), exactly as any openpi user would; an in-process policy is any object with
``infer(image, instruction, *, motion=None)`` returning ``.action`` (float [7]) and ``.motion`` (str) and a
``metadata`` dict (``motionvla_jax.policy.Policy`` is one). Both give back a validated ``Reply``. A checkpoint
with a wrist camera or a proprio token says so in its metadata (``uses_wrist_camera``, ``state_dim``); the
loops then pass ``wrist_image=`` / ``state=`` too.
"""

from __future__ import annotations

import dataclasses
import time
import urllib.error
import urllib.request
import warnings
from collections.abc import Mapping
from typing import Any, Protocol

import numpy as np

from motionvla_client.errors import EvalError, ServerError


@dataclasses.dataclass(frozen=True)
class Reply:
    """One policy answer: the 7-D action in the training convention (gripper 1 = open) and the motion text."""

    action: np.ndarray  # float32 [7]
    motion: str
    timing: Mapping[str, Any]


class PolicyLike(Protocol):
    metadata: Mapping[str, Any]

    def infer(self, image: np.ndarray, instruction: str, *, motion: str | None = None,
              wrist_image: np.ndarray | None = None, state: np.ndarray | None = None) -> Reply: ...

    def close(self) -> None: ...


def uses_wrist_camera(metadata: Mapping[str, Any]) -> bool:
    """Whether the policy sees a wrist camera (``"wrist"`` in its metadata's ``cameras``)."""
    return "wrist" in (metadata.get("cameras") or ())


def state_dim(metadata: Mapping[str, Any]) -> int:
    """Length of the proprio state the policy takes (0: none), from its metadata's ``state`` entry."""
    state = metadata.get("state")
    return int(state.get("dim", 0)) if isinstance(state, Mapping) else 0


def _check_action(action: Any, source: str) -> np.ndarray:
    a = np.asarray(action)
    if a.ndim == 2 and a.shape[0] == 1:
        a = a[0]
    if a.shape != (7,) or not np.issubdtype(a.dtype, np.number):
        raise ServerError(f"{source}: 'actions' must be a number array of shape [1, 7] or [7], got "
                          f"{a.dtype} {list(np.shape(action))}")
    a = a.astype(np.float32)
    if not np.all(np.isfinite(a)):
        raise ServerError(f"{source}: 'actions' holds non-finite values {a.tolist()}")
    return a


def parse_address(text: str) -> tuple[str, int]:
    """``host:port`` (or ``:port`` for localhost) -> (host, port); one clear error otherwise."""
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit() or not 0 < int(port) < 65536:
        raise EvalError(f"--server {text!r}: expected HOST:PORT, e.g. 127.0.0.1:8000")
    return host or "127.0.0.1", int(port)


def wait_healthy(host: str, port: int, timeout_s: float) -> None:
    """Polls the server's ``GET /healthz`` until it answers 200 (the server loads and compiles before listening)."""
    deadline = time.monotonic() + timeout_s
    url = f"http://{host}:{port}/healthz"
    last: Exception | None = None
    while True:
        try:
            with urllib.request.urlopen(url, timeout=5) as response:
                if response.status == 200:
                    return
        except (urllib.error.URLError, ConnectionError, TimeoutError, OSError) as err:
            last = err
        if time.monotonic() >= deadline:
            raise ServerError(f"no policy server answered {url} within {timeout_s:.0f} s ({last}); start one with "
                              "`motionvla serve --checkpoint DIR --port PORT`")
        time.sleep(0.5)


class ServerPolicy:
    """A ``motionvla serve`` server, through ``openpi_client.websocket_client_policy.WebsocketClientPolicy``."""

    def __init__(self, host: str, port: int, *, connect_timeout_s: float = 120.0):
        wait_healthy(host, port, connect_timeout_s)
        try:
            from openpi_client.websocket_client_policy import WebsocketClientPolicy
        except ImportError as err:
            raise EvalError(f"--server needs the openpi client: pip install --no-deps openpi-client==0.1.2 msgpack "
                            f"websockets dm-tree pillow ({err})") from None
        self.address = f"{host}:{port}"
        try:
            with warnings.catch_warnings():  # openpi-client 0.1.2 calls websockets' sync connect() outside a
                warnings.filterwarnings(   # context manager; websockets >= 15 warns about it on every connection
                    "ignore", message=r"connect\(\) must be used as a context manager", category=DeprecationWarning)
                self._client = WebsocketClientPolicy(host=host, port=port)
        except OSError as err:
            raise ServerError(f"cannot connect to the policy server at {self.address}: {err}") from None
        metadata = self._client.get_server_metadata()
        if not isinstance(metadata, dict):
            raise ServerError(f"{self.address}: the metadata frame is not a map (got {type(metadata).__name__})")
        self.metadata = metadata

    def infer(self, image: np.ndarray, instruction: str, *, motion: str | None = None,
              wrist_image: np.ndarray | None = None, state: np.ndarray | None = None) -> Reply:
        obs: dict[str, Any] = {"observation/image": np.ascontiguousarray(image, dtype=np.uint8),
                               "prompt": instruction}
        if wrist_image is not None:
            obs["observation/wrist_image"] = np.ascontiguousarray(wrist_image, dtype=np.uint8)
        if state is not None:
            obs["observation/state"] = np.ascontiguousarray(state, dtype=np.float32).reshape(-1)
        if motion:
            obs["motion"] = motion
        try:
            reply = self._client.infer(obs)
        except RuntimeError as err:  # openpi's client raises with the server's text frame
            raise ServerError(f"{self.address}: {' '.join(str(err).split())}") from None
        if not isinstance(reply, dict) or "actions" not in reply:
            raise ServerError(f"{self.address}: reply has no 'actions' (keys: {sorted(reply) if isinstance(reply, dict) else type(reply).__name__})")
        return Reply(action=_check_action(reply["actions"], self.address), motion=str(reply.get("motion", "")),
                     timing=dict(reply.get("server_timing", {})))

    def close(self) -> None:
        ws = getattr(self._client, "_ws", None)  # openpi's client has no close(); its connection does
        if ws is not None:
            ws.close()


class LocalPolicy:
    """An in-process policy object (``motionvla_jax.policy.Policy`` or anything with the same ``infer``)."""

    def __init__(self, policy: Any, metadata: Mapping[str, Any] | None = None):
        self._policy = policy
        self.metadata = dict(metadata if metadata is not None else policy.metadata)

    def infer(self, image: np.ndarray, instruction: str, *, motion: str | None = None,
              wrist_image: np.ndarray | None = None, state: np.ndarray | None = None) -> Reply:
        extra = {k: v for k, v in (("wrist_image", wrist_image), ("state", state)) if v is not None}
        result = self._policy.infer(image, instruction, motion=motion, **extra)
        return Reply(action=_check_action(result.action, "policy"), motion=str(getattr(result, "motion", "") or ""),
                     timing=dict(getattr(result, "timing", {}) or {}))

    def close(self) -> None:
        pass


def require(metadata: Mapping[str, Any], key: str, source: str) -> Any:
    """A metadata field the client cannot work without; one clear error naming it."""
    if key not in metadata:
        raise ServerError(f"{source}: policy metadata has no {key!r} (keys: {sorted(metadata)}); is this a "
                          "`motionvla serve` server?")
    return metadata[key]
