"""Section 5 of benchmarks.gpu, CMA-ES: wall time of one generation of 64 x 64 = 4096
episodes of 10 s (lidar, mjolkudd) through `train.cmaes.run_cmaes` (its BatchRunner is the
generation's code path); the median of the generations after the first, which compiles.

Baseline: the same episodes in MuJoCo C on every core (benchmarks/sim.py's CBaseline),
measured on a slice and scaled (its throughput is flat in the count). Floor: the lidar's
ray tests (harness.py).
"""

from __future__ import annotations

import time

import numpy as np

import benchmarks.sim as bsim
from benchmarks.gpu import harness
from benchmarks.gpu.baselines import c_lidar_rate
from benchmarks.gpu.harness import Row, Run
from jaxheading.params import default_params
from jaxheading.sim.rays import scene_of
from jaxheading.sim.rollout import FlightConfig
from jaxheading.train.cmaes import CmaesSettings, run_cmaes


def measure(run: Run) -> None:
    p = run.plan
    world = run.world()
    config = FlightConfig(method="lidar", duration=p.cma_duration)
    settings = CmaesSettings(method="lidar", population=p.cma_population,
                             episodes=p.cma_episodes, generations=p.cma_generations, seed=0)
    n = p.cma_population * p.cma_episodes
    steps = bsim.episode_steps(p.cma_duration, 10.0)
    stamps = [time.perf_counter()]
    history = []

    def progress(h):
        stamps.append(time.perf_counter())
        history.append(h)
        run.log(f"generation {h['generation']}: {stamps[-1] - stamps[-2]:.2f} s, best "
                f"{h['best']:.4f}")

    run.log(f"CMA-ES {p.cma_population} x {p.cma_episodes} = {n} episodes of "
            f"{p.cma_duration:g} s, {p.cma_generations} generations")
    peak_before = harness.peak_in_use()
    run_cmaes(world, config, settings, default_params("lidar"), progress=progress)
    gens = np.diff(stamps)
    timed = gens[1:] if len(gens) > 1 else gens
    sec = float(np.median(timed))
    row = Row("cmaes", f"CMA-ES generation {p.cma_population}x{p.cma_episodes}, "
                       f"{p.cma_duration:g} s lidar episodes", n, sec, "s", median_s=sec,
              reps=len(timed), compile_s=float(gens[0] - sec) if len(gens) > 1 else None,
              extra={"generation_s": gens.tolist(), "drone_steps_per_s": n * steps / sec,
                     "steps_per_episode": steps, "peak_in_use_before": peak_before,
                     "peak_in_use_after": harness.peak_in_use(),
                     "history": [{k: h[k] for k in ("best", "mean", "success_rate")}
                                 for h in history]})
    n_box, n_cap = harness.tested_geoms(scene_of(world))
    ops = n * steps * harness.lidar_ops_per_step(n_box, n_cap)
    row.set_floor(ops, run.ceil["f32"])
    run.add(row)

    # ---- baseline: the same episodes in MuJoCo C, measured on a slice and scaled
    if run.left() < 15:
        run.note("cmaes", "C baseline skipped: budget")
        return
    drones = run.workers * p.c_cma_per_worker
    rate, _ = c_lidar_rate(run, config, drones, steps,
                           f"{drones} episodes of {p.cma_duration:g} s", 0.0, 2)
    row.set_baseline(f"MuJoCo C x{run.workers} proc (scaled)", n * steps / rate,
                     baseline_measured_episodes=drones, baseline_drone_steps_per_s=rate,
                     baseline_note=f"C measured on {drones} episodes of the same length "
                                   f"and scaled to {n} (its throughput is flat in the count)")
    run.save()
