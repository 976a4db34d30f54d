"""The glibc malloc tuning of nbs_jax/_malloc.py: applied by the `nbs` entry
point before jax is imported, effective, and turned off by NBS_MALLOC_TUNING=0.

Each case runs in a fresh interpreter: the settings are per process, and must
be made before jax starts its threads."""

import json
import os
import platform
import subprocess
import sys

import pytest

pytestmark = pytest.mark.skipif(
    platform.system() != "Linux" or platform.libc_ver()[0] != "glibc", reason="glibc only"
)

# Runs the `nbs` entry point as far as its argument parser, then asks glibc
# whether a 64 MB allocation was served by mmap (mallinfo2's hblkhd: bytes mapped).
ENTRY_POINT_PROBE = r"""
import ctypes, json, sys
from nbs_jax import _malloc, cli
jax_imported_by_cli = "jax" in sys.modules
try:
    cli.main(sys.argv[1:] or ["--help"])
except SystemExit:
    pass

class MallInfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in (
        "arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks",
        "uordblks", "fordblks", "keepcost")]

libc = ctypes.CDLL("libc.so.6")
libc.malloc.restype = ctypes.c_void_p
libc.free.argtypes = [ctypes.c_void_p]
libc.mallinfo2.restype = MallInfo2
before = libc.mallinfo2().hblkhd  # what start-up mapped before the tuning
block = libc.malloc(64 << 20)
mmapped = libc.mallinfo2().hblkhd - before
libc.free(block)
print(json.dumps({"applied": _malloc.applied(), "mmapped_bytes": mmapped,
                  "jax_imported_by_cli": jax_imported_by_cli}))
"""

# The reason for the tuning: XLA:CPU's temporaries (here attention's 2048 x 2048
# x 4 heads scores, 64 MB) are faulted in again on every call unless glibc keeps them.
XLA_PROBE = r"""
import json, resource
from nbs_jax import _malloc
_malloc.tune_malloc()
import jax
from nbs_jax.ops.attention import xla_attention
q = jax.random.normal(jax.random.key(0), (1, 2048, 4, 64))
f = jax.jit(xla_attention)
for _ in range(2):
    f(q, q, q).block_until_ready()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(3):
    f(q, q, q).block_until_ready()
faults = (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / 3
print(json.dumps({"applied": _malloc.applied(), "faults_per_call": faults}))
"""


def run_probe(code: str, tuning: str | None, *args: str) -> dict:
    env = os.environ.copy()
    env.pop("GLIBC_TUNABLES", None)  # would tune glibc whatever the variable says
    env.pop("NBS_MALLOC_TUNING", None)
    if tuning is not None:
        env["NBS_MALLOC_TUNING"] = tuning
    out = subprocess.run(
        [sys.executable, "-c", code, *args], capture_output=True, text=True, env=env, timeout=300
    )
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_entry_point_tunes_malloc_before_jax():
    r = run_probe(ENTRY_POINT_PROBE, None)
    assert not r["jax_imported_by_cli"]  # so main() tunes before any command imports jax
    assert r["applied"]
    assert r["mmapped_bytes"] == 0  # 64 MB came from the heap


@pytest.mark.parametrize("value", ["0", "off"])
def test_opt_out(value):
    r = run_probe(ENTRY_POINT_PROBE, value)
    assert not r["applied"]
    assert r["mmapped_bytes"] >= 64 << 20  # glibc's default: mmap above the threshold


@pytest.mark.parametrize("command", ["train", "demo"])
def test_training_commands_keep_glibc_defaults_unless_asked(command):
    # One arena slows training's threads; NBS_MALLOC_TUNING=1 still tunes.
    r = run_probe(ENTRY_POINT_PROBE, None, command, "--help")
    assert not r["applied"]
    assert r["mmapped_bytes"] >= 64 << 20
    assert run_probe(ENTRY_POINT_PROBE, "1", command, "--help")["applied"]


def test_xla_temporaries_stop_faulting():
    tuned = run_probe(XLA_PROBE, "1")
    untuned = run_probe(XLA_PROBE, "0")
    assert tuned["applied"] and not untuned["applied"]
    pages = (2 * 64 << 20) / os.sysconf("SC_PAGE_SIZE")  # scores and their exponentials
    assert untuned["faults_per_call"] > 0.5 * pages
    assert tuned["faults_per_call"] < 0.05 * pages
