"""Test setup: 8 simulated CPU devices, and a persistent compilation cache.

XLA reads the device flag when the backend starts, so it must be set before
jax is imported anywhere. The cache lets tests (and the subprocesses they
start) that compile the same program share one compilation, which is most of
the suite's time on a 2-core machine.
"""

import os
import tempfile

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=8")
os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault(
    "JAX_COMPILATION_CACHE_DIR", os.path.join(tempfile.gettempdir(), "nbs_jax_test_cache")
)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")


import pytest  # noqa: E402


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory):
    """A random-weight tiny checkpoint at EXPORT_NATIVE: (root, config, params)."""
    from helpers import EXPORT_TINY, random_params

    from nbs_jax.checkpoint import save_checkpoint
    from nbs_jax.config import load_config

    config = load_config("nbs_tiny", EXPORT_TINY)
    params = random_params(config)
    root = tmp_path_factory.mktemp("tiny_checkpoint")
    save_checkpoint(root, 1, params, config)
    return root, config, params
