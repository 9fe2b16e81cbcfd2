"""Motion language labels of robot episodes: the paper's adaptive labeler and the ECoT-style baseline.

Pure numpy; imports nothing else of the package. See docs/motion.md.
"""

from motionvla_jax.motion.config import STATE_CONFIG, AdaptiveConfig, FixedConfig, default_config, window_steps
from motionvla_jax.motion.errors import MotionInputError
from motionvla_jax.motion.labeler import from_states, label, label_batch, state_signal
from motionvla_jax.motion.normalize import action_stats
from motionvla_jax.motion.text import CODE_FIELDS, code_to_text, codes_to_texts, text_to_code

__all__ = [
    "AdaptiveConfig",
    "CODE_FIELDS",
    "FixedConfig",
    "MotionInputError",
    "STATE_CONFIG",
    "action_stats",
    "code_to_text",
    "codes_to_texts",
    "default_config",
    "from_states",
    "label",
    "label_batch",
    "state_signal",
    "text_to_code",
    "window_steps",
]
