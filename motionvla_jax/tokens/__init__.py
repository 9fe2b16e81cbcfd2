"""Tokens: the Qwen2.5 tokenizer with action tokens, action binning, and the motion-role prompt with loss masks."""

from motionvla_jax.tokens.actions import ActionTokenError, ActionTokenizer
from motionvla_jax.tokens.prompt import (STAGES, SYSTEM_TEXT, PaddedPrompts, Prompt, PromptBuilder, PromptConfig,
                                         PromptError, Stage, pad_prompts, prompt_for_inference)
from motionvla_jax.tokens.qwen import QWEN, QwenIds, load_qwen_tokenizer

__all__ = ["QWEN", "QwenIds", "load_qwen_tokenizer", "ActionTokenizer", "ActionTokenError", "Stage", "STAGES",
           "SYSTEM_TEXT", "Prompt", "PromptBuilder", "PromptConfig", "PromptError", "PaddedPrompts", "pad_prompts",
           "prompt_for_inference"]
