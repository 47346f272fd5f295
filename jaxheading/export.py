"""From the JAX side to a runtime bundle: a params pytree (+ a trained CNN) -> bundle.

    estimator_from_params(params, model=None) -> dict     every setting, JSON-ready
    export_bundle(path, params, model=None, provenance=None) -> Path
    load_flight(path) -> (params, model or None, Bundle)   back: what the bundle flies

The params pytree is what was flown or tuned (`jaxheading.methods`); the bundle holds
exactly its settings, plus, for the CNN, the network's shape and weights. The bundle
format itself is `jaxheading.runtime.bundle`.
"""

from __future__ import annotations

from pathlib import Path

from jaxheading.params import params_from_settings, settings_of
from jaxheading.runtime import schema
from jaxheading.runtime.bundle import BundleError, check_estimator, write_bundle

__all__ = ["estimator_from_params", "export_bundle", "load_flight"]


def _method_of(params) -> schema.Method:
    name = getattr(type(params), "method", None)
    if name not in schema.METHODS:
        raise TypeError(f"expected a method's params pytree (LidarParams, DepthParams, ...), "
                        f"got {type(params).__name__}")
    return schema.METHODS[name]


def estimator_from_params(params, model=None) -> dict:
    """The bundle's `estimator` dict: every field of `params` (and, for the CNN, the
    architecture of `model`, whose input size must be the params' `size`)."""
    spec = _method_of(params)
    estimator = settings_of(params)
    if "arch" in spec.keys:
        if model is not None:
            if estimator["size"] != model.arch.size:  # as `cnn_heading` refuses the pair
                raise BundleError(f"params size {estimator['size']} px, but the model takes "
                                  f"{model.arch.size} px images: make the params with "
                                  f"size={model.arch.size}")
            estimator["arch"] = model.arch.to_dict()
        else:
            estimator["arch"] = spec.setting("arch").default
    return check_estimator(spec.name, estimator)


def export_bundle(path, params, model=None, provenance=None) -> Path:
    """Write the bundle of `params` (see the module docstring); returns its path.

    A learned method (the CNN) needs `model`, whose weights become `cnn.npz`.
    """
    spec = _method_of(params)
    estimator = estimator_from_params(params, model)
    weights = None
    if spec.weights:
        if model is None:
            raise BundleError(f"method {spec.name} needs model= (a trained network) for its "
                              f"weights")
        from jaxheading.cnn import weights_dict

        weights = {"cnn": weights_dict(model)}
    elif model is not None:
        raise ValueError(f"model= applies to method cnn only, not {spec.name}")
    return write_bundle(path, spec.name, estimator, weights, provenance)


def load_flight(path):
    """(params, model, bundle): a bundle's params pytree with exactly its settings and, for
    a learned method, its network. Errors (`BundleError`) name the file and the problem."""
    from jaxheading.runtime.bundle import read_bundle

    bundle = read_bundle(path)
    params = params_from_settings(bundle.method, bundle.estimator)
    model = None
    if schema.METHODS[bundle.method].weights:
        from jaxheading.cnn import Architecture, model_from_weights

        model = model_from_weights(bundle.weights["cnn"],
                                   Architecture.from_dict(bundle.estimator["arch"]))
    return params, model, bundle
