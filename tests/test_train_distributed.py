"""When `nbs train` joins a multi-process run (no cluster is started here)."""

import pytest

from nbs_jax.errors import ConfigError
from nbs_jax.train.distributed import DistributedArgs, wanted

CLUSTER_ENV = (
    "NBS_COORDINATOR_ADDRESS",
    "NBS_NUM_PROCESSES",
    "NBS_PROCESS_ID",
    "NBS_LOCAL_DEVICE_IDS",
    "JAX_COORDINATOR_ADDRESS",
    "SLURM_NTASKS",
    "OMPI_COMM_WORLD_SIZE",
)


@pytest.fixture
def clean_env(monkeypatch):
    for name in CLUSTER_ENV:
        monkeypatch.delenv(name, raising=False)
    return monkeypatch


def test_single_process_by_default(clean_env):
    assert not wanted(DistributedArgs.from_env())
    clean_env.setenv("SLURM_NTASKS", "1")  # an interactive salloc shell
    assert not wanted(DistributedArgs.from_env())


@pytest.mark.parametrize(
    "name, value",
    [
        ("NBS_NUM_PROCESSES", "2"),
        ("NBS_COORDINATOR_ADDRESS", "127.0.0.1:1234"),
        ("JAX_COORDINATOR_ADDRESS", "10.0.0.1:1234"),
        ("SLURM_NTASKS", "16"),
        ("OMPI_COMM_WORLD_SIZE", "4"),
    ],
)
def test_the_environment_says_multi_process(clean_env, name, value):
    clean_env.setenv(name, value)
    assert wanted(DistributedArgs.from_env())


def test_explicit_values_win_over_the_environment(clean_env):
    clean_env.setenv("NBS_NUM_PROCESSES", "4")
    clean_env.setenv("NBS_PROCESS_ID", "3")
    clean_env.setenv("NBS_LOCAL_DEVICE_IDS", "0,1")
    args = DistributedArgs.from_env(num_processes=2)
    assert (args.num_processes, args.process_id, args.local_device_ids) == (2, 3, (0, 1))
    assert not wanted(DistributedArgs.from_env("off"))
    assert wanted(DistributedArgs(mode="on"))


def test_bad_values_are_named(clean_env):
    clean_env.setenv("NBS_NUM_PROCESSES", "two")
    with pytest.raises(ConfigError, match="NBS_NUM_PROCESSES='two'"):
        DistributedArgs.from_env()
    with pytest.raises(ConfigError, match="--distributed"):
        wanted(DistributedArgs(mode="maybe"))
