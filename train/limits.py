"""The limits of the tuners' and train-cnn's numbers (README, "Failure behaviour").

One table for the flags, the settings files (`train.tune.check_settings`) and the settings
classes (`SweepSettings`, `CmaesSettings`, `GradSettings`, `TrainSettings`), so all refuse
the same values. Standard library and the schema only: the command line reads it before
JAX loads.
"""

from __future__ import annotations

import math
import numbers

from jaxheading.runtime.schema import RUN_LIMITS

__all__ = ["NUMBERS", "CELLS_MAX", "check_number", "check_cells", "check_generation"]

_BATCH = RUN_LIMITS["batch"]  # batches are also held to what fits in memory (BatchRunner)
# name: (type, least, most, least excluded); most None: no limit (time only) but finite
NUMBERS = {
    "budget": (int, 1, 10**7, False),  # search rollouts: time only, the history is small
    "population": (int, 4, 4096, False),  # CMA-ES needs 4
    "episodes": (int, 1, 4096, False),  # per candidate or cell
    "eval_episodes": (int, 1, _BATCH, False),
    "train_tunnels": (int, 1, 4096, False),  # each is built and kept on the device
    "eval_tunnels": (int, 1, 4096, False),
    "chunk": (int, 1, _BATCH, False),
    "seed": (int, 0, RUN_LIMITS["seed"], False),
    "duration": ((int, float), 0, RUN_LIMITS["duration"], False),  # 0: fly the tunnel
    "horizon": ((int, float), 0, RUN_LIMITS["duration"], True),
    "learning_rate": ((int, float), 0, 10.0, True),
    "generations": (int, 1, None, False),
    "steps": (int, 1, None, False),  # gradient steps, or train-cnn's steps per epoch
    "sigma": ((int, float), 0, None, True),  # CMA-ES's first step, unit-square coordinates
    "clip": ((int, float), 0, None, True),  # gradient-norm clip
    # train-cnn: the pool is 128x128 float frames (64 KB each: 4 GB at the limit); the
    # paper trains batches of 32 on 16 tunnels
    "epochs": (int, 1, None, False),
    "batch": (int, 1, 1024, False),
    "images": (int, 0, 65536, False),  # 0: stream fresh frames
    "eval_images": (int, 1, 8192, False),
    "cnn_tunnels": (int, 1, 256, False),  # train-cnn's training or held-out tunnels
}
CELLS_MAX = 256  # per axis: 65536 cells; finer steps across a gain's range are below the noise


def check_number(name: str, value, limit=None):
    """`value`, or ValueError naming `name` unless it is within `limit` (default
    NUMBERS[name]): of its type (a bool is none), finite and within the range."""
    kind, least, most, open_ = limit or NUMBERS[name]
    whole = kind is int
    show = (lambda v: f"{v}") if whole else (lambda v: f"{v:g}")
    noun = "an integer" if whole else "a number" if most is not None else "a finite number"
    what = (f"{noun} in {'(' if open_ else '['}"
            f"{show(least)}, " + ("inf)" if most is None else f"{show(most)}]"))
    ok = (not isinstance(value, bool) and isinstance(value, kind)
          and (isinstance(value, int) or math.isfinite(value))  # NaN, inf
          and (least < value if open_ else least <= value)
          and (most is None or value <= most))
    if not ok:
        got = repr(value)
        if isinstance(value, numbers.Real) and type(value).__module__ == "numpy":
            # a number, but not one a settings file holds: say so, or the message reads
            # "must be an integer in [1, 4096], got np.int64(4)"
            got += (f" (a NumPy {type(value).__name__}: settings hold Python numbers; "
                    "pass int(...) or float(...))")
        raise ValueError(f"{name} must be {what}, got {got}")
    return value


def check_cells(cells) -> tuple[int, int]:
    """A sweep's grid (cells along each gain), or ValueError."""
    if not (isinstance(cells, (tuple, list)) and len(cells) == 2 and all(
            not isinstance(n, bool) and isinstance(n, int) and 1 <= n <= CELLS_MAX
            for n in cells)):
        raise ValueError(f"cells must be in [1, {CELLS_MAX}] along each axis (two integers), "
                         f"got {cells!r}")
    return tuple(cells)


def check_generation(population: int, episodes: int):
    """ValueError unless a CMA-ES generation, population x episodes, is one batch."""
    if population * episodes > _BATCH:
        raise ValueError(f"population x episodes = {population * episodes} episodes per "
                         f"generation; at most {_BATCH}")
