"""One cost for every search, and its smooth twin for gradients.

    cost = w_crash * crashed + w_progress * (1 - progress_frac)
         + w_lateral * rms_lateral + w_oscillation * sign_flips_per_s

averaged over R episodes. The smooth twin replaces each hard term by a differentiable
one accumulated over the whole (truncated) horizon with no termination:

    smooth = w_crash * soft_wall / horizon + w_progress * (1 - smooth_progress)
           + w_lateral * smooth_lateral + w_oscillation * smooth_oscillation / tick_dt

`evaluate` scores a population of gains with common random numbers: every candidate
flies the same R episodes (the same initial offsets, yaws and sensor noise, and with a
tunnel bank the same tunnels), so the differences between candidates are differences of
gains, not of luck.

The objective turns a candidate's R episode costs into one number: `mean` (the default),
or `cvar10`, the mean of the worst 10% of its episodes (at least one): a robust choice
that prefers gains with no bad tunnel over gains that are best on average.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from jaxheading.pytree import pytree_dataclass
from jaxheading.sim.bank import pick
from jaxheading.sim.rollout import FlightConfig, Metrics, rollout, timing

__all__ = ["CostWeights", "DEFAULT_WEIGHTS", "hard_cost", "smooth_cost", "evaluate",
           "population_metrics", "OBJECTIVES", "objective", "worst_count"]

OBJECTIVES = ("mean", "cvar10")


@pytree_dataclass
class CostWeights:
    crash: float = 10.0  # a crash outweighs everything else
    progress: float = 5.0  # per fraction of the tunnel not flown
    lateral: float = 1.0  # per m RMS off the centreline
    oscillation: float = 0.5  # per yaw-rate sign flip per second (the paper's Fig. 12)


DEFAULT_WEIGHTS = CostWeights()


def hard_cost(m: Metrics, w: CostWeights = DEFAULT_WEIGHTS):
    """Per-episode cost from the rollout metrics (any leading shape)."""
    return (w.crash * m.crashed + w.progress * (1.0 - m.progress_frac)
            + w.lateral * m.rms_lateral + w.oscillation * m.sign_flips_per_s)


def smooth_cost(m: Metrics, horizon: float, tick_dt: float, w: CostWeights = DEFAULT_WEIGHTS):
    """The differentiable twin of `hard_cost` (see the module docstring)."""
    return (w.crash * m.soft_wall / horizon + w.progress * (1.0 - m.smooth_progress)
            + w.lateral * m.smooth_lateral + w.oscillation * m.smooth_oscillation / tick_dt)


def worst_count(episodes: int) -> int:
    """Episodes averaged by `cvar10`: the worst 10%, at least one."""
    return max(1, math.ceil(0.1 * episodes))


def objective(costs, name: str = "mean"):
    """Episode costs (..., R) -> one per candidate (...): `mean` or `cvar10`."""
    if name == "mean":
        return costs.mean(-1)
    if name == "cvar10":
        worst = jax.lax.top_k(jnp.asarray(costs), worst_count(costs.shape[-1]))[0]
        return worst.mean(-1)
    raise ValueError(f"unknown objective {name!r}; choose one of {list(OBJECTIVES)}")


def population_metrics(world, config: FlightConfig, params, keys, tunnels=None,
                       index=None) -> Metrics:
    """Metrics of shape (P, R): P candidates (leading axis of the params) x R episodes.

    The same R keys (and, with a tunnel bank, tunnel indices) for every candidate: common
    random numbers.
    """
    if tunnels is None:
        per_episode = jax.vmap(lambda g, k: rollout(world, config, g, k)[0],
                               in_axes=(None, 0))
        return jax.vmap(per_episode, in_axes=(0, None))(params, keys)
    per_episode = jax.vmap(lambda g, k, i: rollout(world, config, g, k, pick(tunnels, i))[0],
                           in_axes=(None, 0, 0))
    return jax.vmap(per_episode, in_axes=(0, None, None))(params, keys, index)


def evaluate(world, config: FlightConfig, params, keys, w: CostWeights = DEFAULT_WEIGHTS,
             smooth: bool = False, tunnels=None, index=None, objective_name: str = "mean"):
    """The objective per candidate, shape (P,), over the R episodes of `keys`."""
    m = population_metrics(world, config, params, keys, tunnels, index)
    if smooth:
        tick_dt = timing(world, config)[3]
        return objective(smooth_cost(m, config.duration, tick_dt, w), objective_name)
    return objective(hard_cost(m, w), objective_name)
