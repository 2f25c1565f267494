"""Data parallelism: one ('data',) mesh over every device of every process.

The batch is sharded along its leading axis, parameters and optimizer state are replicated,
and the train step is one global-view `jax.jit`: XLA inserts the gradient all-reduce, and the
PointNet++ BatchNorm statistics are those of the global batch. Each process loads only its
own slice of the batch and `shard_batch` assembles the global array from the local pieces
(docs/architecture.md#parallelism).
"""

import os

import jax
import numpy as np
from jax.sharding import AxisType, Mesh, NamedSharding, PartitionSpec

DATA_AXIS = "data"


def maybe_initialize_distributed() -> None:
  """Joins a multi-process run when the environment describes one.

  TPU pods, Slurm and Open MPI are detected by `jax.distributed.initialize()` itself; for a
  hand-launched run set SPHERE_JAX_COORDINATOR (host:port), SPHERE_JAX_NUM_PROCESSES and
  SPHERE_JAX_PROCESS_ID. A single-process run needs nothing.
  """
  coordinator = os.environ.get("SPHERE_JAX_COORDINATOR")
  if coordinator:
    jax.distributed.initialize(
      coordinator_address=coordinator,
      num_processes=int(os.environ["SPHERE_JAX_NUM_PROCESSES"]),
      process_id=int(os.environ["SPHERE_JAX_PROCESS_ID"]),
    )
  elif any(k in os.environ for k in ("SLURM_JOB_ID", "OMPI_COMM_WORLD_SIZE", "TPU_WORKER_ID")):
    jax.distributed.initialize()


def is_lead_by_environment() -> bool:
  """Whether this process is process 0 of its run, read from the launcher's environment (before
  `maybe_initialize_distributed`, which may wait for the other hosts): the one that locks and
  writes the workdir. A single process is its own lead."""
  for key in ("SPHERE_JAX_PROCESS_ID", "SLURM_PROCID", "OMPI_COMM_WORLD_RANK", "TPU_WORKER_ID"):
    value = os.environ.get(key)
    if value not in (None, ""):
      return value.strip() == "0"
  return True


def make_mesh(devices=None) -> Mesh:
  """A 1-D mesh named 'data' over `devices` (default: every device of every process)."""
  devices = list(jax.devices() if devices is None else devices)
  return jax.make_mesh((len(devices),), (DATA_AXIS,), axis_types=(AxisType.Auto,), devices=devices)


def replicated(mesh: Mesh) -> NamedSharding:
  return NamedSharding(mesh, PartitionSpec())


def batch_sharded(mesh: Mesh) -> NamedSharding:
  return NamedSharding(mesh, PartitionSpec(DATA_AXIS))


def check_batch_size(global_batch_size: int, mesh: Mesh) -> int:
  """The per-process batch size; the global batch must split evenly over devices."""
  if global_batch_size % mesh.size:
    raise ValueError(
      f"config.train.batch_size={global_batch_size} must be divisible by the number of "
      f"devices ({mesh.size})"
    )
  return global_batch_size // jax.process_count()


def shard_batch(local_batch, mesh: Mesh):
  """Assembles the global batch from this process's slice (a pytree of NumPy arrays)."""
  sharding = batch_sharded(mesh)
  return jax.tree.map(
    lambda x: jax.make_array_from_process_local_data(sharding, np.asarray(x)), local_batch
  )


def replicate(tree, mesh: Mesh):
  """Places a pytree replicated on every device of the mesh."""
  return jax.device_put(tree, replicated(mesh))
