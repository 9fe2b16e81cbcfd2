"""motionvla-jax."""
