"""Test-wide setup: 8 fake CPU devices for sharding tests, set before jax is imported anywhere."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=8").strip()
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
os.environ.setdefault("MPLBACKEND", "Agg")

# CI runs each property test on the same examples every time (a failure there reproduces locally with
# HYPOTHESIS_PROFILE=ci); local runs keep exploring new random examples.
try:
    from hypothesis import settings

    settings.register_profile("ci", derandomize=True)
    if os.environ.get("CI") or os.environ.get("HYPOTHESIS_PROFILE") == "ci":
        settings.load_profile("ci")
except ImportError:  # hypothesis is a test extra; the suite still imports without it
    pass
