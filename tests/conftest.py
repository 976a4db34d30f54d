"""Test setup: 8 simulated CPU devices, so mesh tests run on one machine.

XLA reads the flag when the backend starts, so it must be set before jax is
imported anywhere.
"""

import os

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=8")
os.environ.setdefault("JAX_PLATFORMS", "cpu")
