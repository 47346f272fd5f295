"""The three searches against each other on one tunnel, and their throughput.

1. Grid sweep: cells x R episodes (the reference: its best cell's mean cost).
2. CMA-ES from the paper's gains with a quarter of the grid's rollouts.
3. Adam on the smooth cost from a poor start (by default aggressive turning: theta_geom
   or beta near the lower bound and a high yaw-rate limit), a quarter of the grid's
   rollouts too.
Every result is scored on the grid's own R episodes (common random numbers), so
"within 5% of the grid's best" compares like with like. Then one CMA-ES generation at
population x episodes >= 1024 is timed.

    python -m benchmarks.tuning [--tunnel mjolkudd] [--method lidar] [--cells 8x8]
                                 [--episodes 8] [--gen-duration 10] [--out FILE.json]
"""

from __future__ import annotations

import argparse
import datetime
import json
import platform
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxheading.params import default_params
from jaxheading.sim.rollout import FlightConfig, tunnel_duration
from jaxheading.sim.tunnel import parse_tunnel
from jaxheading.sim.world import make_world
from jaxheading.train.batch import BatchRunner
from jaxheading.train.cmaes import CmaesSettings, run_cmaes
from jaxheading.train.cost import hard_cost
from jaxheading.train.grad import GradSettings, best_iterate, run_grad
from jaxheading.train.space import axes, decode, encode, gains_of
from jaxheading.train.sweep import SweepSettings, episode_keys, run_sweep, sweep_table


def _score(runner, method, u, keys) -> float:
    n = keys.shape[0]
    params = decode(default_params(method), u)
    gains = jax.tree.map(lambda v: np.full((n,), float(v), np.float32), params)
    return float(np.mean(np.asarray(hard_cost(runner(gains, keys)))))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--tunnel", default="mjolkudd")
    parser.add_argument("--method", default="lidar")
    parser.add_argument("--cells", default="8x8")
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--duration", type=float, default=0.0, help="0: fly the tunnel")
    parser.add_argument("--grad-episodes", type=int, default=4)
    parser.add_argument("--grad-steps", type=int, default=0,
                        help="Adam steps (0: a quarter of the grid's rollouts)")
    parser.add_argument("--skip-generation", action="store_true")
    parser.add_argument("--horizon", type=float, default=12.0)
    parser.add_argument("--grad-start", choices=("weak", "aggressive"), default="aggressive",
                        help="poor start: weak (divisor high, rate limit low) or aggressive "
                             "(divisor low, rate limit high)")
    parser.add_argument("--gen-duration", type=float, default=10.0,
                        help="episode length of the timed 1024-episode generation, s")
    parser.add_argument("--gen-population", type=int, default=32)
    parser.add_argument("--gen-episodes", type=int, default=32)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out")
    args = parser.parse_args(argv)
    cells = tuple(int(v) for v in args.cells.split("x"))
    method = args.method
    world = make_world(parse_tunnel(args.tunnel))
    duration = args.duration or tunnel_duration(world)
    config = FlightConfig(method=method, duration=duration)
    grid_rollouts = cells[0] * cells[1] * args.episodes
    budget = grid_rollouts // 4
    result = {"date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
              "machine": platform.processor() or platform.machine(),
              "devices": [str(d) for d in jax.devices()], "jax": jax.__version__,
              "tunnel": args.tunnel, "method": method, "duration": duration}

    t0 = time.perf_counter()
    settings = SweepSettings(method=method, tunnel=args.tunnel, cells=cells,
                             episodes=args.episodes, seed=args.seed,
                             chunk=min(grid_rollouts, 1024), duration=duration)
    with tempfile.TemporaryDirectory() as tmp:
        run_sweep(world, config, settings, tmp)
        table = sweep_table(tmp, settings)
    grid_s = time.perf_counter() - t0
    best = min(table, key=lambda r: r["cost"])
    keys = episode_keys(args.seed, args.episodes)
    scorer = BatchRunner(world, config, args.episodes)
    gain_axes = axes(method)
    result["grid"] = {"rollouts": grid_rollouts, "seconds": grid_s,
                      "rollouts_per_s": grid_rollouts / grid_s, "best_cost": best["cost"],
                      "best": {a.name: best[a.name] for a in gain_axes},
                      "paper_cost": _score(scorer, method, encode(default_params(method)),
                                           keys)}
    print(f"grid {cells[0]}x{cells[1]}x{args.episodes}: best cost {best['cost']:.4f} at "
          f"{result['grid']['best']} in {grid_s:.0f} s ({grid_rollouts / grid_s:.1f} "
          f"rollouts/s); paper gains {result['grid']['paper_cost']:.4f}", flush=True)

    population, reps = 8, 4
    generations = max(1, budget // (population * reps))
    t0 = time.perf_counter()
    best_u, mean_u, history = run_cmaes(
        world, config, CmaesSettings(method=method, population=population, episodes=reps,
                                     generations=generations, seed=args.seed),
        default_params(method))
    cma_s = time.perf_counter() - t0
    cma_cost = min(_score(scorer, method, best_u, keys), _score(scorer, method, mean_u, keys))
    result["cmaes"] = {"rollouts": population * reps * generations, "seconds": cma_s,
                       "cost_on_grid_episodes": cma_cost,
                       "ratio_to_grid_best": cma_cost / best["cost"], "history": history}
    print(f"cmaes {population}x{reps}x{generations} = {population * reps * generations} "
          f"rollouts: cost {cma_cost:.4f} ({cma_cost / best['cost']:.3f} of the grid's best) "
          f"in {cma_s:.0f} s", flush=True)

    if args.grad_start == "weak":
        poor = {gain_axes[0].name: gain_axes[0].search.high * 0.9,
                gain_axes[1].name: gain_axes[1].search.low * 1.5}
    else:
        poor = {gain_axes[0].name: gain_axes[0].search.low * 1.2,
                gain_axes[1].name: gain_axes[1].search.high * 0.9}
    poor = default_params(method).replace(**poor)
    steps = args.grad_steps or max(1, budget // args.grad_episodes)
    t0 = time.perf_counter()
    final_u, grad_history = run_grad(
        world, config, GradSettings(method=method, steps=steps, episodes=args.grad_episodes,
                                    horizon=args.horizon, seed=args.seed), poor)
    grad_s = time.perf_counter() - t0
    start_cost = _score(scorer, method, encode(poor), keys)
    # like CMA-ES's best and mean: the final point and the best iterate, the better one
    grad_cost = min(_score(scorer, method, final_u, keys),
                    _score(scorer, method, best_iterate(grad_history), keys))
    result["grad"] = {"rollouts": steps * args.grad_episodes, "horizon": args.horizon,
                      "start": gains_of(poor),
                      "seconds": grad_s, "start_cost": start_cost,
                      "cost_on_grid_episodes": grad_cost,
                      "ratio_to_grid_best": grad_cost / best["cost"],
                      "final": gains_of(decode(default_params(method), final_u)),
                      "history": grad_history}
    print(f"grad {steps} steps x {args.grad_episodes} episodes ({args.horizon:.0f} s horizon) "
          f"from cost {start_cost:.4f}: cost {grad_cost:.4f} ({grad_cost / best['cost']:.3f} "
          f"of the grid's best) in {grad_s:.0f} s", flush=True)

    if args.skip_generation:
        return _write(args.out, result)
    gen_config = FlightConfig(method=method, duration=args.gen_duration)
    n = args.gen_population * args.gen_episodes
    runner = BatchRunner(world, gen_config, n)
    u = np.random.default_rng(0).uniform(0.2, 0.8, (args.gen_population, 2))
    gains = decode(default_params(method), np.repeat(u, args.gen_episodes, axis=0))
    gen_keys = jnp.tile(episode_keys(1, args.gen_episodes), args.gen_population)
    runner(gains, gen_keys)  # compile
    t0 = time.perf_counter()
    jax.block_until_ready(runner(gains, gen_keys).progress)
    gen_s = time.perf_counter() - t0
    steps_per_episode = int(round(args.gen_duration / float(world.model.opt.timestep)))
    result["generation"] = {"population": args.gen_population, "episodes": args.gen_episodes,
                            "episode_s": args.gen_duration, "seconds": gen_s,
                            "drone_steps_per_s": n * steps_per_episode / gen_s}
    print(f"one CMA-ES generation of {args.gen_population} x {args.gen_episodes} = {n} "
          f"episodes of {args.gen_duration:.0f} s: {gen_s:.2f} s "
          f"({n * steps_per_episode / gen_s:,.0f} drone-steps/s)", flush=True)
    return _write(args.out, result)


def _write(path, result) -> int:
    if path:
        with open(path, "w") as handle:
            json.dump(result, handle, indent=1, default=float)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
