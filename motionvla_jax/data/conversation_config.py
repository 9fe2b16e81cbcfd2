"""`ConversationConfig`: where a VLM-stage run's LLaVA conversations are (``TrainConfig.vlm``; ``data.llava`` reads them).

Its own leaf module so the training config imports it without grain or PIL.
"""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class ConversationConfig:
    """Where the conversations are (``data.data_dir`` is the root; the file and the images are relative to it).
    ``annotations`` None (the default) means the run reads robot episodes, not conversations."""

    annotations: str | None = None  # the conversation list, e.g. llava_v1_5_mix665k.json (relative to data_dir)
    image_dir: str | None = None  # image root (relative to data.data_dir, or absolute); None = data.data_dir
    held_out: int = 0  # the file's last conversations kept for split "val" (0: no held-out split)

    def __post_init__(self):
        if self.annotations is not None and (not isinstance(self.annotations, str) or not self.annotations):
            raise ValueError(f"vlm.annotations: must name the conversation JSON file (or be None), "
                             f"got {self.annotations!r}")
        if isinstance(self.held_out, bool) or not isinstance(self.held_out, int) or self.held_out < 0:
            raise ValueError(f"vlm.held_out: must be an int >= 0, got {self.held_out!r}")

    @property
    def enabled(self) -> bool:
        return self.annotations is not None
