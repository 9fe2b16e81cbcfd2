"""Motion codes <-> text: the paper's vocabulary and order, every code round-trips."""

import itertools

import numpy as np
import pytest

from motionvla_jax.motion import MotionInputError, code_to_text, codes_to_texts, text_to_code

ALL_CODES = np.array(list(itertools.product((-1, 0, 1), repeat=6)), dtype=np.int8)


def plain_text(code) -> str:
    """The template written out one field at a time."""
    x, y, z, tilt, rot, grip = (int(v) for v in code)
    words = [w for v, w in ((x, "forward" if x > 0 else "backward"), (y, "left" if y > 0 else "right"),
                            (z, "up" if z > 0 else "down")) if v]
    parts = ["move " + " ".join(words)] if words else []
    if tilt:
        parts.append("tilt up" if tilt > 0 else "tilt down")
    if rot:
        parts.append("rotate counterclockwise" if rot > 0 else "rotate clockwise")
    if grip:
        parts.append("open gripper" if grip > 0 else "close gripper")
    return ", ".join(parts) or "stop"


def test_every_code_has_the_template_text_and_round_trips():
    texts = codes_to_texts(ALL_CODES)
    assert texts == [plain_text(c) for c in ALL_CODES]
    assert len(set(texts)) == 3 ** 6
    for code, text in zip(ALL_CODES, texts):
        assert code_to_text(code) == text
        np.testing.assert_array_equal(text_to_code(text), code)
        assert text_to_code(text).dtype == np.int8


def test_examples_from_the_paper_vocabulary():
    assert code_to_text([0, 0, 0, 0, 0, 0]) == "stop"
    assert code_to_text([1, 1, 1, 0, 0, 0]) == "move forward left up"
    assert code_to_text([0, 0, 0, -1, -1, -1]) == "tilt down, rotate clockwise, close gripper"
    assert code_to_text([-1, 0, -1, 1, 1, 1]) == "move backward down, tilt up, rotate counterclockwise, open gripper"


@pytest.mark.parametrize("text", ["", "move", "move up forward", "stop, open gripper", "rotate left", "Stop"])
def test_text_that_the_labeler_never_writes_is_rejected(text):
    with pytest.raises(MotionInputError, match="not a motion text"):
        text_to_code(text)


def test_bad_codes_are_rejected():
    with pytest.raises(MotionInputError, match="field 'rotate': value 2"):
        codes_to_texts(np.array([[0, 0, 0, 0, 0, 0], [0, 0, 0, 0, 2, 0]]))
    with pytest.raises(MotionInputError, match="last axis of 6"):
        code_to_text([0, 0, 0])
    with pytest.raises(MotionInputError, match="one code"):
        code_to_text(np.zeros((2, 6)))
