"""`StandardEpisode`: one episode after its dataset's standardization, the same shape for every dataset."""

from __future__ import annotations

import dataclasses

import numpy as np

from motionvla_jax.data.errors import EmptyEpisodeError, ImageDecodeError, MissingFieldError, NonFiniteError, ShapeError
from motionvla_jax.motion.magnitude import first_unrepresentable


@dataclasses.dataclass(frozen=True)
class StandardEpisode:
    """A standardized episode.

    ``actions`` are 7-D end-effector actions ``(dx, dy, dz, droll, dpitch, dyaw, gripper)`` with the gripper absolute,
    1 = open and 0 = closed. ``states`` (where the dataset has an end-effector state) are
    ``(x, y, z, roll, pitch, yaw, gripper)``: position, extrinsic-xyz euler angles of the end effector, and in the
    last column the standardized gripper command (datasets measure gripper width in incomparable units, so the
    command is the one gripper signal that means the same everywhere). ``images`` holds the primary camera either
    decoded (uint8 [T, H, W, 3]) or as one encoded JPEG/PNG ``bytes`` per step; ``decode_images`` turns the latter
    into the former.

    Optional model inputs (``DatasetSpec.wrist_image_key`` / ``proprio_key``): ``wrist_images``, the wrist camera in
    the same forms as ``images`` (loaded only when a source is opened with ``wrist=True``), and ``proprio``, the
    dataset's raw proprio vector float32 [T, S] as stored (e.g. LIBERO's 8-D EEF position, axis-angle, finger
    positions). ``proprio`` is what the model's state token sees; ``states`` is the standardized pose the motion
    labeler reads, whose last column (the gripper *command*) must never be a model input.
    """

    dataset: str
    episode: int | str
    instruction: str
    images: np.ndarray | tuple[bytes, ...]
    actions: np.ndarray
    states: np.ndarray | None
    fps: float
    wrist_images: np.ndarray | tuple[bytes, ...] | None = None
    proprio: np.ndarray | None = None

    def __post_init__(self):
        where = dict(dataset=self.dataset, episode=self.episode)
        actions = np.asarray(self.actions)
        if actions.ndim != 2 or actions.shape[1] != 7:
            raise ShapeError(f"actions must be [T, 7], got shape {actions.shape}", field="action", **where)
        if actions.shape[0] == 0:
            raise EmptyEpisodeError("episode has no steps", field="steps", **where)
        _check_finite(actions, "action", where)
        object.__setattr__(self, "actions", actions.astype(np.float32, copy=False))
        if self.states is not None:
            states = np.asarray(self.states)
            if states.shape != actions.shape:
                raise ShapeError(f"states must be [T, 7] like actions {actions.shape}, got {states.shape}",
                                 field="observation/state", **where)
            _check_finite(states, "observation/state", where)
            object.__setattr__(self, "states", states.astype(np.float32, copy=False))
        if not isinstance(self.instruction, str) or not self.instruction.strip():
            raise MissingFieldError("language instruction is missing or empty", field="language_instruction", **where)
        num_images = len(self.images)
        if num_images != actions.shape[0]:
            raise ShapeError(f"{num_images} images for {actions.shape[0]} actions", field="image", **where)
        if isinstance(self.images, np.ndarray):
            if self.images.dtype != np.uint8 or self.images.ndim != 4 or self.images.shape[-1] != 3:
                raise ShapeError(f"images must be uint8 [T, H, W, 3], got {self.images.dtype} {self.images.shape}",
                                 field="image", **where)
        elif not all(isinstance(image, bytes) for image in self.images):
            raise ShapeError("images must be a uint8 array or one encoded bytes object per step", field="image", **where)
        if self.wrist_images is not None:
            if len(self.wrist_images) != actions.shape[0]:
                raise ShapeError(f"{len(self.wrist_images)} wrist images for {actions.shape[0]} actions",
                                 field="wrist_image", **where)
            if isinstance(self.wrist_images, np.ndarray):
                if self.wrist_images.dtype != np.uint8 or self.wrist_images.ndim != 4 or self.wrist_images.shape[-1] != 3:
                    raise ShapeError(f"wrist images must be uint8 [T, H, W, 3], got {self.wrist_images.dtype} "
                                     f"{self.wrist_images.shape}", field="wrist_image", **where)
            elif not all(isinstance(image, bytes) for image in self.wrist_images):
                raise ShapeError("wrist images must be a uint8 array or one encoded bytes object per step",
                                 field="wrist_image", **where)
        if self.proprio is not None:
            proprio = np.asarray(self.proprio)
            if proprio.ndim != 2 or proprio.shape[0] != actions.shape[0] or proprio.shape[1] < 1:
                raise ShapeError(f"proprio must be [T, S] with T = {actions.shape[0]}, got {proprio.shape}",
                                 field="proprio", **where)
            _check_finite(proprio, "proprio", where)
            object.__setattr__(self, "proprio", proprio.astype(np.float32, copy=False))
        if not (np.isfinite(self.fps) and self.fps > 0):
            raise ValueError(f"dataset {self.dataset!r}: fps must be positive, got {self.fps}")

    def __len__(self) -> int:
        return int(self.actions.shape[0])

    def decode_images(self) -> StandardEpisode:
        """The same episode with images decoded to uint8 [T, H, W, 3]."""
        if isinstance(self.images, np.ndarray):
            return self
        frames = [decode_image(data, dataset=self.dataset, episode=self.episode, step=t)
                  for t, data in enumerate(self.images)]
        shapes = {frame.shape for frame in frames}
        if len(shapes) != 1:
            raise ShapeError(f"frames of different sizes {sorted(shapes)}", field="image",
                             dataset=self.dataset, episode=self.episode)
        return dataclasses.replace(self, images=np.stack(frames))


def decode_image(data: bytes, *, dataset: str, episode: int | str, step: int, field: str = "image") -> np.ndarray:
    """Decode one JPEG/PNG image to uint8 [H, W, 3] (``augment.decode_image``, the one decoder), raising
    ``ImageDecodeError`` that says where it came from."""
    from PIL import UnidentifiedImageError

    from motionvla_jax.data.augment import decode_image as to_rgb

    try:
        return np.asarray(to_rgb(data), dtype=np.uint8)
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as err:
        raise ImageDecodeError(f"cannot decode image ({len(data)} bytes): {err}", dataset=dataset, episode=episode,
                               step=step, field=field) from None


def _check_finite(values: np.ndarray, field: str, where: dict) -> None:
    if not np.issubdtype(values.dtype, np.number) or np.issubdtype(values.dtype, np.complexfloating):
        raise ShapeError(f"expected real numbers, got dtype {values.dtype}", field=field, **where)
    found = first_unrepresentable(values)  # NaN, inf, or so large that arithmetic on it overflows
    if found is not None:
        step, dim, what = found
        raise NonFiniteError(f"{what} in dimension {dim}", step=step, field=field, **where)
