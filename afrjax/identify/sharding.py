"""Spread a batch axis (seeds x data sets) over all devices with ``jax.sharding``.

The batch is padded to a multiple of the device count, every leaf is placed with a
:class:`~jax.sharding.NamedSharding` that splits its leading axis over a one-dimensional
mesh, and ``jit`` partitions the vmapped computation accordingly. The mesh axis is of
type ``Auto`` (the default ``Explicit`` axes do not combine with the vmapped evosax code).
"""
from __future__ import annotations

from functools import lru_cache

import jax
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from .._jax import host_arrays

BATCH_AXIS = "batch"


def batch_mesh(devices=None, batch_size: int | None = None) -> jax.sharding.Mesh:
    """A one-dimensional mesh named ``"batch"`` over ``devices`` (default: all).

    With ``batch_size`` below the device count, one device only: padding a batch of one
    to two devices would double the work for nothing.
    """
    devices = list(jax.devices() if devices is None else devices)
    if batch_size is not None and batch_size < len(devices):
        devices = devices[:1]
    return _mesh(tuple(devices))


@lru_cache(maxsize=None)
def _mesh(devices: tuple) -> jax.sharding.Mesh:
    return jax.sharding.Mesh(np.asarray(devices), (BATCH_AXIS,),
                             axis_types=(jax.sharding.AxisType.Auto,))


def pad_batch(tree, multiple: int):
    """Pad every leaf's leading axis to a multiple of ``multiple`` by repeating entry 0
    (numpy, so no device code is compiled for it).

    **Returns:** ``(padded_tree, n)``, ``n`` the original batch size.
    """
    leaves = jax.tree.leaves(tree)
    n = int(np.shape(leaves[0])[0])
    extra = (-n) % multiple
    if extra == 0:
        return tree, n

    def pad(x):
        x = np.asarray(x)
        return np.concatenate([x, np.repeat(x[:1], extra, axis=0)], axis=0)

    return jax.tree.map(pad, tree), n


@lru_cache(maxsize=None)
def batch_sharding(mesh: jax.sharding.Mesh) -> NamedSharding:
    """The sharding that splits a leading batch axis over ``mesh``."""
    return NamedSharding(mesh, PartitionSpec(BATCH_AXIS))


def _placed(x, sharding: NamedSharding) -> bool:
    if not isinstance(x, jax.Array):
        return False
    return x.sharding == sharding or x.sharding.is_equivalent_to(sharding, x.ndim)


def shard_batch(tree, mesh: jax.sharding.Mesh):
    """Place every leaf with its leading axis split over ``mesh`` (size must divide it).

    Leaves already placed that way are passed through (no copy, no transfer), so a batch
    placed once can be handed to several calls. On a mesh of the default device alone, host
    (numpy) leaves stay on the host: a compiled call takes them there itself, for a fraction
    of what a ``device_put`` of each costs (about 6 us against 40 us a leaf on a CPU).
    """
    sharding = batch_sharding(mesh)
    leaves, treedef = jax.tree.flatten(tree)
    host = mesh.devices.size == 1 and mesh.devices.flat[0] == jax.devices()[0]
    todo = [i for i, x in enumerate(leaves)
            if not (_placed(x, sharding) or (host and not isinstance(x, jax.Array)))]
    if todo:
        for i, x in zip(todo, jax.device_put([leaves[i] for i in todo], sharding)):  # one batched put
            leaves[i] = x
    return jax.tree.unflatten(treedef, leaves)


def per_device(fn, mesh=None):
    """``fn`` (batched over the leading axis of every argument and output) run by each
    device of ``mesh`` on its own shard, under ``shard_map``; ``fn`` itself for no mesh or
    one device. For independent runs: nothing crosses shards, so no collective is needed,
    and a data-dependent loop in ``fn`` stops on each device's own entries."""
    if mesh is None or mesh.devices.size == 1:
        return fn
    spec = PartitionSpec(BATCH_AXIS)
    # check_vma off: loop carries start from constants; nothing crosses shards
    return jax.shard_map(fn, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False)


def sharded_call(fn, args, mesh=None, *, pass_mesh: bool = False):
    """Call a batched function ``fn(*args)`` with the batch padded and sharded over ``mesh``
    (default: all devices, one for a batch smaller than the device count); the outputs are
    cut back to the original batch size (numpy). With ``pass_mesh`` it is called as
    ``fn(*args, mesh=mesh)`` (for functions that map over the shards themselves)."""
    mesh = batch_mesh(batch_size=int(np.shape(jax.tree.leaves(args)[0])[0])) if mesh is None else mesh
    padded, n = pad_batch(args, mesh.devices.size)
    placed = shard_batch(padded, mesh)
    out = host_arrays(fn(*placed, mesh=mesh) if pass_mesh else fn(*placed))
    return jax.tree.map(lambda x: x[:n], out)
