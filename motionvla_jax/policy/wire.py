"""openpi's msgpack + numpy wire format, and the checks that turn a client's bytes into a policy request.

Why our own copy of the format: the server must not depend on ``openpi-client`` (it declares ``numpy<2``), yet
the published client must understand it byte for byte. The convention (openpi ``msgpack_numpy``): an ndarray is a
map ``{b"__ndarray__": True, b"data": raw bytes, b"dtype": dtype.str, b"shape": [...]}``, a numpy scalar
``{b"__npgeneric__": True, b"data": item, b"dtype": dtype.str}``; object, void and complex dtypes are refused and
pickle is never used. Unpacking here is stricter than openpi's: every field is checked and a bad one raises
``WireError`` with one line saying which, so a hostile or buggy frame is answered instead of crashing the server.
"""

from __future__ import annotations

import dataclasses
import math

import msgpack
import numpy as np

MAX_DIMS = 8


class WireError(ValueError):
    """A frame that is not a valid request; the message says what was wrong."""


def _pack_default(obj):
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind in ("V", "O", "c"):
        raise WireError(f"unsupported dtype {obj.dtype}")
    if isinstance(obj, np.ndarray):
        array = np.ascontiguousarray(obj)
        return {b"__ndarray__": True, b"data": array.tobytes(), b"dtype": array.dtype.str, b"shape": array.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot pack {type(obj).__name__}")


def packb(obj) -> bytes:
    return msgpack.packb(obj, default=_pack_default)


def _dtype(value) -> np.dtype:
    if isinstance(value, bytes):
        value = value.decode("ascii", "replace")
    if not isinstance(value, str):
        raise WireError(f"ndarray dtype must be a dtype string, got {type(value).__name__}")
    try:
        dtype = np.dtype(value)
    except (TypeError, ValueError):
        raise WireError(f"ndarray dtype {value!r} is not a numpy dtype") from None
    if dtype.kind in ("V", "O", "c") or dtype.fields is not None or dtype.subdtype is not None:
        raise WireError(f"ndarray dtype {value!r} is not allowed (object, void, complex)")
    return dtype


def _object_hook(obj):
    if b"__ndarray__" in obj:
        dtype = _dtype(obj.get(b"dtype"))
        shape = obj.get(b"shape")
        if not isinstance(shape, (list, tuple)) or len(shape) > MAX_DIMS or not all(
                isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape):
            raise WireError(f"ndarray shape must be a list of at most {MAX_DIMS} non-negative ints, got {shape!r}")
        data = obj.get(b"data")
        if not isinstance(data, bytes):
            raise WireError(f"ndarray data must be bytes, got {type(data).__name__}")
        expected = math.prod(shape) * dtype.itemsize
        if len(data) != expected:
            raise WireError(f"ndarray of shape {list(shape)} and dtype {dtype.str} needs {expected} bytes, "
                            f"got {len(data)}")
        return np.frombuffer(data, dtype=dtype).reshape(shape)
    if b"__npgeneric__" in obj:
        dtype = _dtype(obj.get(b"dtype"))
        try:
            return dtype.type(obj.get(b"data"))
        except (TypeError, ValueError, OverflowError):
            raise WireError(f"numpy scalar of dtype {dtype.str} has a bad value {obj.get(b'data')!r}") from None
    return obj


def unpackb(data: bytes):
    """Bytes -> Python objects with ndarrays; ``WireError`` for anything that is not a well-formed frame."""
    try:
        return msgpack.unpackb(data, object_hook=_object_hook, strict_map_key=False)
    except WireError:
        raise
    except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, ValueError, TypeError) as err:
        raise WireError(f"not a msgpack frame ({type(err).__name__}: {str(err)[:120]})") from None


@dataclasses.dataclass(frozen=True)
class Request:
    image: np.ndarray  # uint8 [H, W, 3]
    prompt: str
    motion: str | None  # motion override, or None
    wrist_image: np.ndarray | None = None  # uint8 [H, W, 3], "observation/wrist_image" where sent
    state: np.ndarray | None = None  # the raw proprio vector, "observation/state" where sent


IMAGE_KEY, PROMPT_KEY, MOTION_KEY = "observation/image", "prompt", "motion"
WRIST_KEY, STATE_KEY = "observation/wrist_image", "observation/state"
MAX_IMAGE_SIDE = 4096
MAX_PROMPT_CHARS = 2000


def _image(value, key: str) -> np.ndarray:
    if not isinstance(value, np.ndarray):
        raise WireError(f"{key!r} must be a uint8 [H, W, 3] ndarray, got {type(value).__name__}")
    if value.dtype != np.uint8:
        raise WireError(f"{key!r} must have dtype uint8, got {value.dtype}")
    if value.ndim != 3 or value.shape[-1] != 3 or min(value.shape[:2]) < 1:
        raise WireError(f"{key!r} must have shape [H, W, 3], got {list(value.shape)}")
    if max(value.shape[:2]) > MAX_IMAGE_SIDE:
        raise WireError(f"{key!r} of shape {list(value.shape)} is larger than {MAX_IMAGE_SIDE} px a side")
    return value


def _text(value, key: str, *, allow_empty: bool = False) -> str:
    if isinstance(value, bytes):
        try:
            value = value.decode("utf-8")
        except UnicodeDecodeError:
            raise WireError(f"{key!r} is not UTF-8 text") from None
    if not isinstance(value, str):
        raise WireError(f"{key!r} must be a str, got {type(value).__name__}")
    if not allow_empty and not value.strip():
        raise WireError(f"{key!r} is empty")
    if len(value) > MAX_PROMPT_CHARS:
        raise WireError(f"{key!r} has {len(value)} characters, more than {MAX_PROMPT_CHARS}")
    return value


def parse_request(obj) -> Request:
    """A decoded frame -> ``Request``; ``WireError`` naming the missing or malformed key."""
    if not isinstance(obj, dict):
        raise WireError(f"request must be a map of observation keys, got {type(obj).__name__}")
    obj = {k.decode("utf-8", "replace") if isinstance(k, bytes) else k: v for k, v in obj.items()}
    for key in (IMAGE_KEY, PROMPT_KEY):
        if key not in obj:
            raise WireError(f"request lacks {key!r} (keys: {sorted(map(str, obj))[:8]})")
    image = _image(obj[IMAGE_KEY], IMAGE_KEY)
    prompt = _text(obj[PROMPT_KEY], PROMPT_KEY)
    wrist = _image(obj[WRIST_KEY], WRIST_KEY) if WRIST_KEY in obj else None
    state = None
    if STATE_KEY in obj:
        state = obj[STATE_KEY]
        if not isinstance(state, np.ndarray) or state.dtype.kind not in "fiu" or state.ndim != 1:
            raise WireError(f"{STATE_KEY!r} must be a 1-D numeric ndarray, got "
                            f"{getattr(state, 'dtype', type(state).__name__)} {list(getattr(state, 'shape', []))}")
    motion = None
    if obj.get(MOTION_KEY) is not None:
        motion = _text(obj[MOTION_KEY], MOTION_KEY, allow_empty=True) or None
    return Request(image=image, prompt=prompt, motion=motion, wrist_image=wrist, state=state)
