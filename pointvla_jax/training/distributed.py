"""Multi-process start-up: one `jax.distributed.initialize` call, from what the launcher put in the environment.

Three ways a job describes itself, tried in this order:

  1. JAX_COORDINATOR_ADDRESS=host:port JAX_NUM_PROCESSES=N JAX_PROCESS_ID=i, set by the user on
     every host (plain GPU hosts, CPU hosts, anything). All three or none; checked here, then passed
     to `jax.distributed.initialize` explicitly (jax does not read the last two itself). CPU
     collectives across processes go through gloo.
  2. Cloud TPU pod slices (TPU_WORKER_HOSTNAMES), SLURM (SLURM_NTASKS > 1, under `srun`) and
     Open MPI (OMPI_COMM_WORLD_SIZE > 1, under `mpirun`): jax finds the coordinator, the process
     count and this process's id by itself, so `initialize()` is called without arguments.
  3. None of these: a single process, nothing to do.

`initialize_from_environment` runs before anything touches a device (jax's backends must
not exist yet) and at most once per process; a second call is a no-op.
"""

from __future__ import annotations

import dataclasses
import logging
import os
from collections.abc import Mapping

import jax

logger = logging.getLogger(__name__)

COORDINATOR, NUM_PROCESSES, PROCESS_ID = "JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID"
EXPLICIT_VARIABLES = (COORDINATOR, NUM_PROCESSES, PROCESS_ID)


@dataclasses.dataclass(frozen=True)
class ProcessGroup:
    """An explicit multi-process launch: where the coordinator listens, how many processes, which one this is."""

    coordinator_address: str
    num_processes: int
    process_id: int


def _integer(environ: Mapping[str, str], name: str) -> int:
    value = environ[name].strip()
    try:
        return int(value)
    except ValueError:
        raise ValueError(f"{name}={value!r} is not an integer") from None


def explicit_process_group(environ: Mapping[str, str]) -> ProcessGroup | None:
    """The JAX_* launch variables, checked; None when none is set. Raises ValueError naming a bad one."""
    present = [name for name in EXPLICIT_VARIABLES if environ.get(name, "").strip()]
    if not present:
        return None
    missing = [name for name in EXPLICIT_VARIABLES if name not in present]
    if missing:
        raise ValueError(f"multi-process launch: {', '.join(present)} set but {', '.join(missing)} missing; set all "
                         f"of {COORDINATOR}=host:port, {NUM_PROCESSES}=N and {PROCESS_ID}=0..N-1 on every process")
    address = environ[COORDINATOR].strip()
    host, _, port = address.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"{COORDINATOR}={address!r} must be host:port (e.g. 10.0.0.1:8476), the address of "
                         f"process 0")
    count, index = _integer(environ, NUM_PROCESSES), _integer(environ, PROCESS_ID)
    if count < 1:
        raise ValueError(f"{NUM_PROCESSES}={count} must be at least 1")
    if not 0 <= index < count:
        raise ValueError(f"{PROCESS_ID}={index} must be in 0..{count - 1} ({NUM_PROCESSES}={count})")
    return ProcessGroup(address, count, index)


def platform_launcher(environ: Mapping[str, str]) -> str | None:
    """The launcher jax detects by itself (a TPU pod slice, SLURM, Open MPI) when it started several processes."""
    if environ.get("TPU_WORKER_HOSTNAMES", "").strip():
        return "tpu"
    for launcher, variable in (("slurm", "SLURM_NTASKS"), ("mpi", "OMPI_COMM_WORLD_SIZE")):
        value = environ.get(variable, "").strip()
        if value.isdigit() and int(value) > 1:
            return launcher
    return None


def initialize_from_environment(environ: Mapping[str, str] | None = None) -> bool:
    """Starts jax.distributed for the launch the environment describes; returns whether it is multi-process.

    Call before any jax computation or device query. Bad JAX_* variables raise ValueError
    before anything starts.
    """
    environ = os.environ if environ is None else environ
    group = explicit_process_group(environ)
    launcher = None if group else platform_launcher(environ)
    if group is None and launcher is None:
        return False
    if jax.distributed.is_initialized():
        return True
    if group is not None:
        if group.num_processes == 1:
            return False
        # CPU devices of different processes exchange data through gloo (the default has no cross-process
        # collectives); accelerator backends are not affected by this setting.
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
        jax.distributed.initialize(coordinator_address=group.coordinator_address,
                                   num_processes=group.num_processes, process_id=group.process_id)
    else:
        jax.distributed.initialize()
    logger.info("distributed (%s): process %d of %d, %d local / %d global devices", launcher or "JAX_* variables",
                jax.process_index(), jax.process_count(), jax.local_device_count(), jax.device_count())
    return True


def wait_for_all_processes(name: str, timeout_s: int = 1800) -> None:
    """Blocks until every process reached the barrier `name` (no-op for one process).

    Goes through the coordination service, not a device collective: gloo gives the processes only
    30 s to meet at their first collective, less than process 0 may spend alone (training the tiny
    tokenizer, writing statistics) while the others wait. Call it after such single-process work.
    """
    if jax.process_count() == 1:
        return
    from jax._src import distributed as jax_distributed  # the public API has no service-level barrier

    jax_distributed.global_state.client.wait_at_barrier(name, timeout_s * 1000)
