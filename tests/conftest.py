"""Test-wide setup: 8 fake CPU devices for sharding tests, set before jax is imported anywhere."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=8").strip()
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
os.environ.setdefault("MPLBACKEND", "Agg")
# MuJoCo (Meta-World, LIBERO, robosuite) renders offscreen through EGL, as .ci/run sets it; read when mujoco is
# first imported, so set here, before any test module imports it (the README's test command sets nothing).
os.environ.setdefault("MUJOCO_GL", "egl")
if os.environ["MUJOCO_GL"] == "egl":
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

# CI runs each property test on the same examples every time (a failure there reproduces locally with
# HYPOTHESIS_PROFILE=ci); local runs keep exploring new random examples.
try:
    from hypothesis import settings

    settings.register_profile("ci", derandomize=True)
    if os.environ.get("CI") or os.environ.get("HYPOTHESIS_PROFILE") == "ci":
        settings.load_profile("ci")
except ImportError:  # hypothesis is a test extra; the suite still imports without it
    pass


import pytest  # noqa: E402  (after the environment above: nothing here imports jax at collection)


@pytest.fixture(scope="module")
def compile_cache(tmp_path_factory):
    """jax's persistent compilation cache in a fresh directory for one test module: the module's several runs of
    the same program compile it once."""
    import jax

    path = tmp_path_factory.mktemp("jax_cache")
    old = (jax.config.jax_compilation_cache_dir, jax.config.jax_persistent_cache_min_compile_time_secs)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    yield path
    jax.config.update("jax_compilation_cache_dir", old[0])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", old[1])
