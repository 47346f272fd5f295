"""Gradient-free search: CMA-ES (evosax) over a method's two gains.

Each generation's population x R episodes is one batched, sharded rollout (a
`BatchRunner`, compiled once). The search runs in the unit square of `train.space`:
candidates outside it are clipped to the bounds for flying and pay a quadratic penalty
on the distance outside, so the distribution is pulled back in. Every candidate of a
generation flies the same R episodes (common random numbers); each generation draws new
episodes, so the search does not overfit one set of starts.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from evosax.algorithms import CMA_ES

from jaxheading.sim.rollout import FlightConfig
from jaxheading.train import space
from jaxheading.train.batch import BatchRunner
from jaxheading.train.cost import DEFAULT_WEIGHTS, hard_cost, objective
from jaxheading.train.limits import check_generation, check_number

__all__ = ["CmaesSettings", "run_cmaes"]

_PENALTY = 10.0  # cost per unit^2 outside the bounds


@dataclasses.dataclass(frozen=True)
class CmaesSettings:
    method: str
    population: int = 8
    episodes: int = 4
    generations: int = 6
    sigma: float = 0.25  # initial step, in unit-square coordinates
    seed: int = 0

    def __post_init__(self):
        """ValueError naming a field out of its range (`train.limits`, as the flags)."""
        for name in ("population", "episodes", "generations", "sigma", "seed"):
            check_number(name, getattr(self, name))
        space.axes(self.method)  # ValueError naming the methods
        check_generation(self.population, self.episodes)

    @property
    def rollouts(self) -> int:
        return self.population * self.episodes * self.generations


def run_cmaes(world, config: FlightConfig, settings: CmaesSettings, start,
              weights=DEFAULT_WEIGHTS, progress=None, devices=None, bank=None,
              objective_name: str = "mean"):
    """Minimise the objective (`train.cost.objective` of the hard costs) from the params
    `start` (its gains are the first mean; its other settings are flown throughout);
    returns (best point, final mean, history), in unit coordinates of `train.space`.

    With `bank` (a `sim.bank.Bank`), each generation's episodes draw their tunnels from it
    at random, the same for every candidate.

    The best point is the lowest-cost candidate seen (optimistic: its episodes may have
    been kind), the mean is where the distribution ended; re-evaluate both on common
    episodes before choosing.

    history[g] has the generation's best, mean and worst cost, the distribution mean and
    std in gains, and the best point so far.
    """
    pop, reps = settings.population, settings.episodes
    n_gains = len(space.axes(start.method))
    es = CMA_ES(population_size=pop, solution=jnp.zeros(n_gains))
    params = es.default_params.replace(std_init=jnp.float32(settings.sigma))
    key = jax.random.key(settings.seed)
    k_init, k_run = jax.random.split(key)
    mean0 = jnp.clip(space.encode(start), 0.0, 1.0)
    state = es.init(k_init, mean0, params)
    runner = BatchRunner(world, config, pop * reps, devices,
                         what="episodes per generation (population x episodes)",
                         tunnels=None if bank is None else bank.tunnels)
    history = []
    for gen in range(settings.generations):
        k_ask, k_tell, k_eval = jax.random.split(jax.random.fold_in(k_run, gen), 3)
        u, state = es.ask(k_ask, state, params)
        inside = jnp.clip(u, 0.0, 1.0)
        penalty = _PENALTY * ((u - inside) ** 2).sum(-1)
        keys = jax.random.split(k_eval, reps)
        index = None
        if bank is not None:  # the generation's tunnels, shared by every candidate
            k_tunnels = jax.random.fold_in(k_eval, 0x7A11)
            index = np.tile(np.asarray(jax.random.randint(k_tunnels, (reps,), 0, bank.size)),
                            pop)
        candidates = space.decode(start, jnp.repeat(inside, reps, axis=0))
        metrics = runner(candidates, jnp.tile(keys, pop), index)
        episode_costs = np.asarray(hard_cost(metrics, weights)).reshape(pop, reps)
        cost = np.asarray(objective(episode_costs, objective_name))
        fitness = jnp.asarray(cost) + penalty
        state, _ = es.tell(k_tell, u, fitness, state, params)
        best = int(np.argmin(np.asarray(fitness)))
        mean_gains = space.gains_of(space.decode(start, state.mean))
        best_gains = space.gains_of(space.decode(start, inside[best]))
        history.append({
            "generation": gen, "rollouts": (gen + 1) * pop * reps,
            "best": float(fitness[best]), "mean": float(np.mean(fitness)),
            "worst": float(np.max(fitness)), "std": float(state.std),
            "success_rate": float(np.asarray(metrics.success).mean()),
            **{f"mean_{k}": v for k, v in mean_gains.items()},
            **{f"best_{k}": v for k, v in best_gains.items()},
            "best_so_far": float(state.best_fitness),
        })
        if progress:
            progress(history[-1])
    best_u = np.asarray(jnp.clip(state.best_solution, 0.0, 1.0))
    return best_u, np.asarray(jnp.clip(state.mean, 0.0, 1.0)), history
