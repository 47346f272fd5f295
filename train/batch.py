"""Run many episodes at once, sharded over every visible JAX device.

A batch is a flat list of (params, key) work items: the method's params pytree with a
leading axis, one candidate per episode, and with a tunnel bank (`sim.bank.Tunnel`
stacked) the index of each episode's tunnel. It is padded to a multiple of the
device count, placed with a `NamedSharding` over a 1-D mesh of all devices, and flown by
one jitted, vmapped rollout per device (`shard_map`), so the same code runs on one CPU, on
8 forced host devices (`XLA_FLAGS=--xla_force_host_platform_device_count=8`) and on
several GPUs.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxheading.sim.bank import pick
from jaxheading.sim.rollout import FlightConfig, Metrics, rollout

__all__ = ["BatchRunner"]


class BatchRunner:
    """Flies fixed-size batches of episodes; compiles once per (world, config, size).

    `runner(params, keys, index)` takes params leaves of shape (N,), keys (N,) and, with
    `tunnels` (a stacked `sim.bank.Tunnel`, copied to every device), each episode's
    tunnel index (N,); N <= size. It returns host-side Metrics of shape (N,). The first
    call compiles and raises `jaxheading.memory.MemoryLimitError` (naming the batch by
    `what`) if it cannot fit.
    """

    def __init__(self, world, config: FlightConfig, size: int, devices=None,
                 what: str = "episodes per batch", tunnels=None):
        self.devices = list(devices or jax.local_devices())  # this process's own
        self.what = what  # names the batch in a MemoryLimitError
        self._compiled = None
        n_dev = len(self.devices)
        self.size = -(-size // n_dev) * n_dev  # round up to a multiple of the devices
        mesh = Mesh(np.array(self.devices), ("episodes",))
        self.sharding = NamedSharding(mesh, PartitionSpec("episodes"))
        self.traces = 0  # compilations, for the no-recompile test
        self.tunnels = None if tunnels is None else jax.device_put(
            tunnels, NamedSharding(mesh, PartitionSpec()))

        def local(params, keys, index, tunnels):  # one device's slice of the episodes
            if tunnels is None:
                return jax.vmap(lambda p, k: rollout(world, config, p, k)[0])(params, keys)
            return jax.vmap(lambda p, k, i: rollout(world, config, p, k, pick(tunnels, i))[0])(
                params, keys, index)

        # shard_map, not XLA's partitioner: the GPU ray kernel is a custom call it has no
        # rule to split (no collectives here, so no varying-axes check either)
        episodes = PartitionSpec("episodes")
        spread = jax.shard_map(local, mesh=mesh, out_specs=episodes, check_vma=False,
                               in_specs=(episodes, episodes, episodes, PartitionSpec()))

        def run(params, keys, index, tunnels):
            self.traces += 1
            return spread(params, keys, index, tunnels)

        self._run = jax.jit(run, out_shardings=self.sharding)

    def compile(self, params):
        """Compile for the runner's size and the structure of `params` (a params pytree,
        its values unused), once; return the executable. Raises MemoryLimitError as a call
        would."""
        if self._compiled is None:
            from jaxheading.memory import check_fits

            shape = lambda dtype: jax.ShapeDtypeStruct((self.size,), dtype,
                                                       sharding=self.sharding)
            params = jax.tree.map(lambda _: shape(jnp.float32), params)
            keys = jax.ShapeDtypeStruct((self.size,), jax.random.key(0).dtype,
                                        sharding=self.sharding)
            self._compiled = self._run.lower(params, keys, shape(jnp.int32),
                                             self.tunnels).compile()
            check_fits(self._compiled, self.size, self.what, self.devices)
        return self._compiled

    def __call__(self, params, keys, index=None) -> Metrics:
        n = keys.shape[0]
        if (index is None) != (self.tunnels is None):
            raise ValueError("pass each episode's tunnel index exactly when the runner has "
                             "a tunnel bank")
        index = np.zeros(n, np.int32) if index is None else np.asarray(index, np.int32)
        if n > self.size:
            raise ValueError(f"batch of {n} episodes exceeds the runner's {self.size}")
        pad = self.size - n

        def padded(x):
            x = jnp.asarray(x)
            if pad:
                x = jnp.concatenate([x, jnp.repeat(x[-1:], pad, axis=0)])
            return jax.device_put(x, self.sharding)

        params, keys, index = jax.tree.map(padded, params), padded(keys), padded(index)
        if self._compiled is None:  # compile once; refuse a batch that cannot fit
            from jaxheading.memory import check_fits

            self._compiled = self._run.lower(params, keys, index, self.tunnels).compile()
            check_fits(self._compiled, self.size, self.what, self.devices)
        out = self._compiled(params, keys, index, self.tunnels)
        return jax.tree.map(lambda a: np.asarray(a)[:n], out)
