"""The estimator registry on the JAX side: one entry per method of the settings schema.

    est = methods.get("contour")
    est.params                      ContourParams (generated from the schema)
    est.run(params, reading, model) the JAX estimator: reading is an image, or
                                    (ranges, angles) for the lidar; model is the CNN
    est.spec                        the schema entry: sensor, settings, gains, NumPy twin

The rollout, the reports, the command line and export all dispatch through here, so a new
method is one `schema.Method` entry plus its two functions.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
from collections.abc import Callable

from jaxheading.params import check_params, default_params, params_class
from jaxheading.runtime import schema

__all__ = ["Estimator", "get", "default_params", "names"]


@dataclasses.dataclass(frozen=True)
class Estimator:
    spec: schema.Method
    params: type
    fn: Callable

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def sensor(self) -> str:
        return self.spec.sensor

    def run(self, params, reading, model=None):
        """The result pytree (`yaw_rate`, `valid`, ...) of one reading or a batch."""
        check_params(params, self.name)
        if self.sensor == "lidar":
            if not (isinstance(reading, (tuple, list)) and len(reading) == 2):
                raise TypeError(f"method {self.name} reads a (ranges, angles) pair, got "
                                f"{type(reading).__name__}")
            ranges, angles = reading
            return self.fn(params, ranges, angles)
        if self.spec.weights:  # a learned estimator takes its model
            if model is None:
                raise ValueError(f"method {self.name} needs its trained model")
            return self.fn(params, model, reading)
        return self.fn(params, reading)


def names() -> tuple[str, ...]:
    return schema.method_names()


def get(name: str) -> Estimator:
    """The registry entry of `name` (ValueError listing the methods otherwise)."""
    return _entry(schema.method(name).name)  # checked before the cache hashes it


@functools.cache
def _entry(name: str) -> Estimator:
    spec = schema.method(name)
    module, function = spec.jax.split(":")
    return Estimator(spec, params_class(name), getattr(importlib.import_module(module), function))
