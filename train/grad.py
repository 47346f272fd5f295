"""Gradient search: Adam (optax) on a method's two gains through `jax.grad` of the sim.

The loss is the smooth cost (`train.cost.smooth_cost`) of R episodes over a truncated
horizon, differentiated through the whole MJX closed loop: the lidar's `mjx.ray`
ranges, the estimator, the controller and `mjx.step`. Each tick is rematerialised in
the backward pass (`FlightConfig.remat`), so memory grows with the number of ticks, not
of physics steps. Episodes start at random places along the tunnel
(`start_spread`) so that short horizons still see every bend. Camera methods
differentiate through a soft-centroid surrogate (`FlightConfig.surrogate`) used only for
the gradient; the forward pass is the real estimator.

The parameters are the unit-square coordinates of `train.space`; after each Adam step
they are projected back into [0, 1]^2 (the bounds). Gradients are clipped by global
norm. The forward pass that gives the gradient also gives the hard cost of the same
episodes at no extra cost; `best_iterate` picks the step whose point scored lowest on it,
since near the optimum the smooth loss is flat where the hard cost still separates points.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxheading.sim.bank import pick
from jaxheading.sim.rollout import FlightConfig, rollout, timing
from jaxheading.train import space
from jaxheading.train.cost import DEFAULT_WEIGHTS, hard_cost, objective, smooth_cost
from jaxheading.train.limits import check_number

__all__ = ["GradSettings", "run_grad", "grad_config", "smooth_loss", "best_iterate"]


@dataclasses.dataclass(frozen=True)
class GradSettings:
    method: str
    steps: int = 20
    episodes: int = 4
    horizon: float = 12.0  # s of flight per episode (truncated backprop)
    learning_rate: float = 0.08  # in unit-square coordinates per step
    clip: float = 1.0  # global gradient-norm clip
    seed: int = 0
    fresh_episodes: bool = True  # new episodes every step; False: the same R every step

    def __post_init__(self):
        """ValueError naming a field out of its range (`train.limits`, as the flags)."""
        for name in ("steps", "episodes", "horizon", "learning_rate", "clip", "seed"):
            check_number(name, getattr(self, name))
        if not isinstance(self.fresh_episodes, bool):
            raise ValueError(f"fresh_episodes must be true or false, got "
                             f"{self.fresh_episodes!r}")
        space.axes(self.method)  # ValueError naming the methods

    @property
    def rollouts(self) -> int:
        return self.steps * self.episodes


def grad_config(config: FlightConfig, settings: GradSettings, tunnel_length: float):
    """The flight config of the gradient path: truncated, rematerialised, spread starts."""
    spread = max(0.0, tunnel_length - 2.0 - 0.5 * settings.horizon - config.start_s)
    return config.replace(duration=settings.horizon, remat=True, trace=False,
                          surrogate=config.method != "lidar", start_spread=spread)


def smooth_loss(world, config: FlightConfig, base, u, keys, weights=DEFAULT_WEIGHTS,
                with_hard: bool = False, tunnels=None, index=None,
                objective_name: str = "mean"):
    """The objective of the smooth costs of the params `base` with gains at `u` (unit
    coords, (n,)) over the episodes `keys` (in tunnels `index` of the bank `tunnels`, if
    given); with `with_hard`, (that, the same objective of the hard costs) for `has_aux`."""
    params = space.decode(base, u)
    tick_dt = timing(world, config)[3]

    def one(key, i):
        tunnel = None if tunnels is None else pick(tunnels, i)
        m, _ = rollout(world, config, params, key, tunnel)
        return smooth_cost(m, config.duration, tick_dt, weights), hard_cost(m, weights)

    index = jnp.zeros(keys.shape[0], jnp.int32) if index is None else index
    smooth, hard = jax.vmap(one)(keys, index)
    loss = objective(smooth, objective_name)
    if with_hard:
        return loss, jax.lax.stop_gradient(objective(hard, objective_name))
    return loss


def run_grad(world, config: FlightConfig, settings: GradSettings, start,
             weights=DEFAULT_WEIGHTS, progress=None, bank=None,
             objective_name: str = "mean"):
    """Adam on the smooth objective from the params `start` (its gains are the first point,
    its other settings are flown throughout); returns (final unit point, history). With
    `bank` (a `sim.bank.Bank`), each step's episodes draw their tunnels from it."""
    shortest = float(world.meta.length) if bank is None else \
        min(float(w.meta.length) for w in bank.worlds)
    config = grad_config(config, settings, shortest)
    tunnels = None if bank is None else bank.tunnels
    value_and_grad = jax.jit(jax.value_and_grad(
        lambda u, keys, index, tunnels: smooth_loss(world, config, start, u, keys, weights,
                                                    True, tunnels, index, objective_name),
        has_aux=True))
    optimiser = optax.chain(optax.clip_by_global_norm(settings.clip),
                            optax.adam(settings.learning_rate))
    u = jnp.clip(space.encode(start), 0.0, 1.0)
    opt_state = optimiser.init(u)
    key = jax.random.key(settings.seed)
    from jaxheading.memory import check_fits

    keys0 = jax.random.split(key, settings.episodes)  # compile once, refuse what cannot fit

    def tunnel_index(keys):
        if bank is None:
            return jnp.zeros(settings.episodes, jnp.int32)
        return jax.random.randint(jax.random.fold_in(keys[0], 0x7A11), (settings.episodes,),
                                  0, bank.size)

    value_and_grad = value_and_grad.lower(u, keys0, tunnel_index(keys0), tunnels).compile()
    check_fits(value_and_grad, settings.episodes, "episodes per step (over the horizon)",
               devices=[jax.devices()[0]])
    history = []
    for step in range(settings.steps):
        draw = step if settings.fresh_episodes else 0
        keys = jax.random.split(jax.random.fold_in(key, draw), settings.episodes)
        point = np.asarray(u)
        (loss, hard), grad = value_and_grad(u, keys, tunnel_index(keys), tunnels)
        if not bool(jnp.all(jnp.isfinite(grad))):
            raise FloatingPointError(f"non-finite gradient at step {step}: {grad}")
        updates, opt_state = optimiser.update(grad, opt_state, u)
        u = jnp.clip(optax.apply_updates(u, updates), 0.0, 1.0)
        history.append({"step": step, "rollouts": (step + 1) * settings.episodes,
                        "loss": float(loss), "hard_cost": float(hard), "u": point.tolist(),
                        "grad_norm": float(jnp.linalg.norm(grad)),
                        **space.gains_of(space.decode(start, u))})
        if progress:
            progress(history[-1])
    return np.asarray(u), history


def best_iterate(history: list[dict]) -> np.ndarray:
    """The unit point of the step whose flights had the lowest hard cost."""
    return np.asarray(min(history, key=lambda h: h["hard_cost"])["u"], np.float32)
