"""Everything the GPU is for, measured in one call of at most 10 minutes, each figure against
a CPU baseline measured in the same run on the same machine and against a floor.

    python -m benchmarks.gpu                     # full sizes (one H100, 16 host cores)
    python -m benchmarks.gpu --smoke             # every section at tiny sizes (CPU, minutes)
    python -m benchmarks.gpu --out DIR --budget-s 540 --sections 1,2,3,4,5,6
    python -m benchmarks.gpu --sections 7        # the peers alone (with 1: the floors)

Sections (numbers for --sections; 1-6 by default, 7 when asked for), one module each;
its docstring says what it measures, on which inputs and against which baseline:

  1 ceilings     copy bandwidth and float32 matmul rates: the floors below divide by these
  2 estimators   methods a, b, d over batch sizes, images/s (scans/s); OpenCV / NumPy
  3 closed_loop  drone-steps/s of `sim.rollout.fly`, lidar and camera loops; MuJoCo C
  4 cnn          CNN training images/s, on frames rendered on the device and alone; JAX CPU
  5 cmaes        wall time of one CMA-ES generation of 64 x 64 episodes; MuJoCo C
  6 grad         one gradient step through the rollout: wall time and memory; JAX CPU
  7 peers        methods a, b, b's labelling and the CNN step against the GPU tools a user
                 would pick (CuPy + cupyx.scipy.ndimage, PyTorch), outputs compared

The other modules: `harness` (the command line, section selection, the plan of sizes, the
budget, the machine header, timing and memory helpers, the compile-result check, the
operation counts and floors, gpu.json and the table) and `baselines` (the OpenCV, NumPy
and MuJoCo C worker processes and the C lidar loop that sections 3 and 5 share).

How it fits ten minutes: compile times dominate (tens of seconds per rollout shape on a
GPU), so each section traces its shapes in the main thread and then compiles them all at
once in a thread pool (XLA compiles without the GIL), before any timing; compile seconds
are reported per shape, as wall time while the section's other shapes compiled beside it.
CPU baselines run after their section's device rows, when no compile is running. A time
budget (--budget-s) gives each section a share; rows that would start past it, and
sections that would start past the budget, are skipped with a note. Results go to
OUT/gpu.json (OUT: --out, else $OUT) after every row; the table is printed last.

Timing: every figure is the median of repeated calls (time_calls: >= min-time seconds and
>= min-reps calls), after compilation and one untimed warm-up call; each call ends in
jax.block_until_ready, so the host clock brackets finished device work. Inputs rotate
over several sets (different frames, keys) so repeated calls do not sit in the L2 cache.
The ceilings queue several calls before synchronising, so launch gaps do not count.

Memory: XLA_PYTHON_CLIENT_PREALLOCATE=false is set before JAX loads, so the allocator
takes memory as used and `memory_stats()['peak_bytes_in_use']` means something (and
XLA_PYTHON_CLIENT_MEM_FRACTION=0.90, so it may grow to 90% of the card, not 75%). That peak
cannot be reset, so per-unit memory comes from each compiled executable's own buffer
assignment (`memory_analysis()`: arguments + outputs + temporaries - aliased), divided by
the batch; the process peak after each row is recorded beside it (monotone: only a row
that raises it says anything). The same figure decides before running whether a shape fits.

Floors (the op and byte counts are documented where they are defined, in harness.py, and
in benchmarks/GPU_NOTES.md): bytes each input once over the copy bandwidth; operations over
the float32 (HIGHEST) matmul rate (the CNN's matmuls over the default-precision rate). The
larger of the two is the floor; "% of floor" = floor time / measured time.
"""

import os

# Before JAX loads: allocate device memory as used, so peak_bytes_in_use is the real peak,
# and let the allocator grow to 90% of the card (default 75%) for the memory rows.
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
os.environ.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", "0.90")
