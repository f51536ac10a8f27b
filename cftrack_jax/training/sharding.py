"""Data parallelism: one 1-D 'data' mesh over every device of every host, no pmap.

The train state is replicated (`replicated(mesh)`); a batch is split along its leading axis
(`data_sharding(mesh)`). Each host reads only its own shard of the data (its *per-host* batch,
`global_batch / process_count` examples) and `shard_batch` assembles the global jax.Array from
the per-host pieces with `jax.make_array_from_process_local_data`, so the same `jax.jit` runs
unchanged on one CPU, one GPU, or many hosts.

Multi-host runs start JAX's multi-controller runtime with `initialize_distributed`, from flags
or from the environment (CFTRACK_COORDINATOR=host:port, CFTRACK_NUM_PROCESSES,
CFTRACK_PROCESS_ID); with none of them set the run is single-process.
"""

from __future__ import annotations

import os

import jax
from jax.experimental import multihost_utils
from jax.sharding import Mesh
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P
import numpy as np

ENV_COORDINATOR = 'CFTRACK_COORDINATOR'
ENV_NUM_PROCESSES = 'CFTRACK_NUM_PROCESSES'
ENV_PROCESS_ID = 'CFTRACK_PROCESS_ID'


def initialize_distributed(coordinator: str | None = None, num_processes: int | None = None,
                           process_id: int | None = None) -> bool:
  """Calls `jax.distributed.initialize` when a coordinator is given (flag or environment).

  Returns True when the multi-controller runtime was started. Must run before any other JAX
  call touches the devices.
  """
  coordinator = coordinator or os.environ.get(ENV_COORDINATOR)
  if num_processes is None and os.environ.get(ENV_NUM_PROCESSES):
    num_processes = int(os.environ[ENV_NUM_PROCESSES])
  if process_id is None and os.environ.get(ENV_PROCESS_ID):
    process_id = int(os.environ[ENV_PROCESS_ID])
  if not coordinator:
    if num_processes not in (None, 1):
      raise ValueError(f'num_processes={num_processes} needs a coordinator address '
                       f'(--coordinator or ${ENV_COORDINATOR})')
    return False
  if num_processes is None or process_id is None:
    raise ValueError(f'coordinator {coordinator!r} given without num_processes/process_id '
                     f'(flags or ${ENV_NUM_PROCESSES} / ${ENV_PROCESS_ID})')
  if not 0 <= process_id < num_processes:
    raise ValueError(f'process_id={process_id} outside [0, num_processes={num_processes})')
  jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes,
                             process_id=process_id)
  return True


def all_hosts_agree(flag: bool) -> bool:
  """Host 0's `flag` on every host (a broadcast when there are several), for decisions that
  must not differ between hosts, e.g. stopping on a time limit each host measures itself."""
  if jax.process_count() == 1:
    return bool(flag)
  return bool(multihost_utils.broadcast_one_to_all(np.asarray(flag, np.bool_)))


def all_hosts_min(n: int) -> int:
  """The smallest `n` over the hosts (a gather when there are several): e.g. how many
  validation batches every host has, so that all run the same number of collectives."""
  if jax.process_count() == 1:
    return int(n)
  return int(np.min(multihost_utils.process_allgather(np.asarray(n, np.int32))))


def make_mesh() -> Mesh:
  """A 1-D mesh named 'data' over all devices of all processes."""
  return Mesh(np.asarray(jax.devices()), ('data',))


def replicated(mesh: Mesh) -> NamedSharding:
  return NamedSharding(mesh, P())


def data_sharding(mesh: Mesh) -> NamedSharding:
  """Leading (batch) axis split over 'data', other axes whole."""
  return NamedSharding(mesh, P('data'))


def per_host_batch_size(global_batch: int) -> int:
  """The examples each host loads; checks the batch divides over hosts and devices."""
  hosts, devices = jax.process_count(), jax.device_count()
  if global_batch % devices:
    raise ValueError(f'batch_size={global_batch} is not divisible by the {devices} devices '
                     f'of the data mesh')
  return global_batch // hosts


def shard_batch(batch, mesh: Mesh):
  """Per-host pytree of NumPy arrays [B_host, ...] -> global jax.Arrays [B_host * hosts, ...]."""
  sharding = data_sharding(mesh)
  local = jax.local_device_count()

  def put(path, x):
    x = np.asarray(x)
    if x.ndim == 0 or x.shape[0] % local:
      raise ValueError(f'batch leaf {jax.tree_util.keystr(path)} has shape {x.shape}: its '
                       f'leading (batch) axis must divide over the {local} local devices')
    return jax.make_array_from_process_local_data(sharding, x)

  return jax.tree_util.tree_map_with_path(put, batch)
