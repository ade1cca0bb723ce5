"""Test setup: CPU backend, the XLA flag that makes MJX fast on CPU, headless GL."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
flags = os.environ.get("XLA_FLAGS", "")
if "xla_cpu_use_fusion_emitters" not in flags:
    os.environ["XLA_FLAGS"] = (flags + " --xla_cpu_use_fusion_emitters=false").strip()
os.environ.setdefault("MUJOCO_GL", "egl")


import pytest  # noqa: E402


@pytest.fixture(scope="session")
def tiny_physics_env():
    """The tiny suite's scene without a renderer (state observations only), shared by the tests that step it."""
    from sva_jax.sim import env as env_lib
    from sva_jax.suite import get_suite

    return env_lib.TabletopEnv(get_suite("tiny"), env_lib.EnvConfig(render=False))
