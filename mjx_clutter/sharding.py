"""Data parallelism with JAX's own distribution: a 1-D device mesh and `shard_map`.

The training loop (`td3.make_train(..., mesh=...)`) runs one program on every device of a
`jax.sharding.Mesh` with one axis, `DATA_AXIS` ("data"). Arrays with a leading row axis (worlds,
replay rows, minibatch rows) are split into k equal contiguous blocks, device d holding rows
[d n, (d + 1) n); everything else (parameters, optimiser moments, counters, keys) is replicated.
Inside `shard_map` the helpers here turn "the whole batch" into "this device's rows":

- `axis_size(axis)`: k, a Python int;
- `local_rows(x, axis)`: this device's block of an array that every device holds whole;
- `draw(sampler, rng, shape, axis)`: this device's rows of a random draw for the whole batch;
- `shard_map(f, mesh, in_specs, out_specs)`: `jax.shard_map` (or the older
  `jax.experimental.shard_map`) with replication checks off: collectives are plain per-device
  SPMD (`psum` transposes to `psum`, as under `pmap`), which is what the gradient averaging in
  `losses.make_update` is written for.

Several hosts: `maybe_initialize_distributed()` calls `jax.distributed.initialize` when the
environment names a multi-process job (see its docstring); `jax.devices()` then lists every
host's devices and the same mesh code spans them.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

DATA_AXIS = "data"
"""Name of the mesh axis that worlds, replay rows and minibatch rows are split over."""

DISTRIBUTED_ENV = ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID")
"""Environment variables of an explicitly configured multi-process job (all three needed)."""


def make_mesh(devices: int | Sequence[jax.Device] | None = None) -> Mesh:
    """A 1-D mesh with axis `DATA_AXIS`.

    Args:
      devices: a count (the first that many of `jax.devices()`, every host's), a list of
        devices, or None for all of them. With several processes the mesh must hold every
        process's devices (each process runs its share of the one program): pass None or all.
    """
    if devices is None:
        devs = jax.devices()
    elif isinstance(devices, int):
        avail = jax.devices()
        if not 1 <= devices <= len(avail):
            raise ValueError(f"make_mesh: {devices} devices asked for, {len(avail)} visible")
        if jax.process_count() > 1 and devices != len(avail):
            raise ValueError(
                f"make_mesh: {jax.process_count()} processes need all {len(avail)} devices, "
                f"not {devices}"
            )
        devs = avail[:devices]
    else:
        devs = list(devices)
    return Mesh(np.asarray(devs), (DATA_AXIS,))


def shard_map(f: Callable, mesh: Mesh, in_specs, out_specs) -> Callable:
    """`f` mapped over `mesh` (specs as for `jax.shard_map`), replication checks off."""
    if hasattr(jax, "shard_map"):  # jax >= 0.7
        return jax.shard_map(f, mesh=mesh, in_specs=in_specs, out_specs=out_specs, check_vma=False)
    from jax.experimental.shard_map import shard_map as _shard_map

    return _shard_map(f, mesh, in_specs=in_specs, out_specs=out_specs, check_rep=False)


def axis_size(axis_name: str) -> int:
    """Devices along a mesh axis, inside `shard_map` (a Python int)."""
    if hasattr(jax.lax, "axis_size"):
        return int(jax.lax.axis_size(axis_name))
    return int(jax.lax.psum(1, axis_name))  # older jax: a constant folded at trace time


def local_rows(x: jax.Array, axis_name: str | None) -> jax.Array:
    """This device's block of rows of `x` [k n, ...], which every device holds whole: [n, ...].

    With `axis_name` None (one device), `x` itself.
    """
    if axis_name is None:
        return x
    k = axis_size(axis_name)
    if x.shape[0] % k:
        raise ValueError(f"local_rows: {x.shape[0]} rows do not split over {k} devices")
    n = x.shape[0] // k
    return jax.lax.dynamic_slice_in_dim(x, jax.lax.axis_index(axis_name) * n, n, axis=0)


def draw(sampler: Callable, rng: jax.Array, shape, axis_name: str | None, **kw) -> jax.Array:
    """This device's rows f32[shape] of `sampler(rng, shape, f32, **kw)` (a jax.random sampler).

    With `axis_name` (k devices, `shape[0]` rows each), the draw is made for all k * shape[0]
    rows of the global batch and this device's block kept: k devices draw, row for row, what one
    device draws. The redundant draw costs k x rows x A random numbers, nothing beside a step.
    """
    if axis_name is None:
        return sampler(rng, shape, jnp.float32, **kw)
    full = sampler(rng, (shape[0] * axis_size(axis_name), *shape[1:]), jnp.float32, **kw)
    return local_rows(full, axis_name)


def named(mesh: Mesh, specs):
    """`NamedSharding`s of `mesh` for a pytree (or prefix) of `PartitionSpec`s."""
    return jax.tree.map(lambda s: NamedSharding(mesh, s), specs, is_leaf=lambda s: isinstance(s, P))


def maybe_initialize_distributed(environ: Mapping[str, str] | None = None) -> bool:
    """Join a multi-process (several hosts) JAX job when the environment describes one.

    - `JAX_COORDINATOR_ADDRESS` (host:port of process 0), `JAX_NUM_PROCESSES` and
      `JAX_PROCESS_ID` all set: `jax.distributed.initialize(address, num, id)`, one process per
      host seeing all its local GPUs;
    - else, inside `srun` with `SLURM_STEP_NUM_TASKS` > 1 or `mpirun` with
      `OMPI_COMM_WORLD_SIZE` > 1: `jax.distributed.initialize()`, JAX's own cluster detection
      (one process per task, each with one local GPU);
    - else nothing (one process, the usual case).

    Call it before anything asks JAX for devices. Returns True when it initialised.
    """
    env = os.environ if environ is None else environ
    if all(env.get(k) for k in DISTRIBUTED_ENV):
        jax.distributed.initialize(
            coordinator_address=env["JAX_COORDINATOR_ADDRESS"],
            num_processes=int(env["JAX_NUM_PROCESSES"]),
            process_id=int(env["JAX_PROCESS_ID"]),
        )
        return True
    for count in ("SLURM_STEP_NUM_TASKS", "OMPI_COMM_WORLD_SIZE"):
        if int(env.get(count, "1") or "1") > 1:
            jax.distributed.initialize()
            return True
    return False
