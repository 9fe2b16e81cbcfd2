"""Motion codes <-> motion text, in the paper's vocabulary and order.

A code is six values in {-1, 0, +1}: x (+1 forward), y (+1 left), z (+1 up), tilt (+1 up),
rotate (+1 counterclockwise), gripper (+1 open). The text is `move <x> <y> <z>, tilt <..>, rotate <..>,
<open|close> gripper` with the parts that fired, joined by ", ", or `stop` when none did.
"""

from __future__ import annotations

import itertools

import numpy as np

from motionvla_jax.motion.errors import MotionInputError

CODE_FIELDS = ("x", "y", "z", "tilt", "rotate", "gripper")
STOP = "stop"
_MOVE_WORDS = ({1: "forward", -1: "backward"}, {1: "left", -1: "right"}, {1: "up", -1: "down"})
_TILT = {1: "tilt up", -1: "tilt down"}
_ROTATE = {1: "rotate counterclockwise", -1: "rotate clockwise"}
_GRIPPER = {1: "open gripper", -1: "close gripper"}


def _compose(code: tuple[int, ...]) -> str:
    parts = []
    moves = [words[v] for words, v in zip(_MOVE_WORDS, code[:3]) if v]
    if moves:
        parts.append("move " + " ".join(moves))
    for table, value in ((_TILT, code[3]), (_ROTATE, code[4]), (_GRIPPER, code[5])):
        if value:
            parts.append(table[value])
    return ", ".join(parts) if parts else STOP


# All 3^6 codes, indexed by sum((c_k + 1) * 3^k): texts of a whole episode are one table lookup.
_ALL_CODES = [tuple(reversed(c)) for c in itertools.product((-1, 0, 1), repeat=6)]
_POWERS = 3 ** np.arange(6)
_TEXTS = np.empty(len(_ALL_CODES), dtype=object)
for _code in _ALL_CODES:
    _TEXTS[int(np.dot(np.asarray(_code) + 1, _POWERS))] = _compose(_code)
_CODE_OF_TEXT = {_compose(c): c for c in _ALL_CODES}


def _check_codes(codes: np.ndarray) -> np.ndarray:
    arr = np.asarray(codes)
    if arr.shape[-1:] != (6,):
        raise MotionInputError(f"motion codes must have a last axis of 6 ({', '.join(CODE_FIELDS)}), got {arr.shape}")
    bad = np.argwhere((arr < -1) | (arr > 1))
    if bad.size:
        raise MotionInputError(f"motion code at index {tuple(bad[0][:-1])}, field {CODE_FIELDS[bad[0][-1]]!r}: "
                               f"value {arr[tuple(bad[0])]} is not in {{-1, 0, 1}}")
    return arr.astype(np.int64)


def code_to_text(code) -> str:
    """The motion text of one code [6]."""
    arr = _check_codes(code)
    if arr.ndim != 1:
        raise MotionInputError(f"code_to_text takes one code of shape (6,), got {arr.shape}; use codes_to_texts")
    return str(_TEXTS[int(np.dot(arr + 1, _POWERS))])


def codes_to_texts(codes) -> list[str]:
    """The motion texts of codes [T, 6], one per step."""
    arr = _check_codes(codes)
    if arr.ndim != 2:
        raise MotionInputError(f"codes_to_texts takes codes of shape (T, 6), got {arr.shape}")
    return _TEXTS[(arr + 1) @ _POWERS].tolist()


def text_to_code(text: str) -> np.ndarray:
    """The int8 [6] code of a motion text; the text must be exactly one that `code_to_text` writes."""
    code = _CODE_OF_TEXT.get(text.strip())
    if code is None:
        raise MotionInputError(f"not a motion text: {text!r} (expected e.g. 'move forward left, rotate clockwise' "
                               "or 'stop')")
    return np.asarray(code, dtype=np.int8)
