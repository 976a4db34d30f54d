"""Test setup: 8 simulated CPU devices, a persistent compilation cache, and
a kernel cache of the session's own.

XLA reads the device flag when the backend starts, so it must be set before
jax is imported anywhere. The cache lets tests (and the subprocesses they
start) that compile the same program share one compilation, which is most of
the suite's time on a 2-core machine. The fused CPU attention kernel is built
on first use into $NBS_KERNELS_CACHE: a fresh folder per session (removed at
exit), so that no test depends on an earlier build or calibration, and the
session and its subprocesses build it once.
"""

import atexit
import os
import shutil
import tempfile

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=8")
os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault(
    "JAX_COMPILATION_CACHE_DIR", os.path.join(tempfile.gettempdir(), "nbs_jax_test_cache")
)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
if "NBS_KERNELS_CACHE" not in os.environ:
    os.environ["NBS_KERNELS_CACHE"] = tempfile.mkdtemp(prefix="nbs_jax_kernels_")
    atexit.register(shutil.rmtree, os.environ["NBS_KERNELS_CACHE"], ignore_errors=True)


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


@pytest.fixture(scope="session")
def tiny_confidence_checkpoint(tmp_path_factory):
    """`tiny_checkpoint` with the learned-confidence head: (root, config, params)."""
    from helpers import EXPORT_TINY, random_params

    from nbs_jax.checkpoint import save_checkpoint
    from nbs_jax.config import load_config

    config = load_config("nbs_tiny", [*EXPORT_TINY, "model.decoder.confidence=true"])
    params = random_params(config)
    root = tmp_path_factory.mktemp("tiny_confidence_checkpoint")
    save_checkpoint(root, 1, params, config)
    return root, config, params
