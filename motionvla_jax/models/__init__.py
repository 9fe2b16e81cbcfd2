"""Flax NNX models: the Qwen2.5 decoder, vision towers, projector and the VLA that joins them."""
