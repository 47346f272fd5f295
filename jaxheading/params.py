"""The JAX params pytrees, generated from the settings schema (`jaxheading.runtime.schema`).

    LidarParams, DepthParams, ContourParams, CnnParams = (params_class(m) for m in METHODS)

Each is a frozen dataclass registered as a pytree: traced settings (the gains, ranges,
sectors) are leaves you can `vmap` or `grad` over; static ones (sizes, modes, the median
window) are part of the `jit` key. A Python value is checked against the schema when the
params are made (ValueError naming the field); arrays and tracers cannot be refused there,
since under `jit`/`vmap` their values are not known: the estimators judge them with the
same rules (`settings_hold`) and report valid=False with rate 0 where one is out of its
range, or where the gains give no finite command (`jaxheading.rate.gate`).
"""

from __future__ import annotations

import dataclasses
import functools
import numbers

from jaxheading.pytree import register
from jaxheading.runtime import schema

__all__ = ["params_class", "default_params", "params_from_settings", "settings_of",
           "settings_hold"]


def _is_concrete(value) -> bool:
    """A plain Python value the schema can check (not an array or a tracer). None is
    one: it is no setting's value, and unchecked it failed deep inside an estimator."""
    if value is None or isinstance(value, (str, numbers.Number)):
        return True
    return isinstance(value, (tuple, list)) and all(
        v is None or isinstance(v, numbers.Number) for v in value)


def _doc(spec: schema.Method) -> str:
    lines = [f"Settings of method {spec.name} (paper {spec.paper}): {spec.summary}.", "",
             "Generated from jaxheading.runtime.schema; defaults are the paper's.", ""]
    for s in spec.settings:
        tags = ", ".join(t for t in ("static" if s.static else "traced",
                                     "gain" if s.gain else "", s.unit) if t)
        lines.append(f"  {s.name} = {s.default!r} ({tags}): {s.doc}")
    return "\n".join(lines)


@functools.cache
def params_class(method: str) -> type:
    """The params pytree class of `method`, one per method (cached)."""
    spec = schema.method(method)

    def __post_init__(self):
        for s in spec.settings:
            value = getattr(self, s.name)
            if s.static or _is_concrete(value):
                try:
                    s.check(value)
                except schema.SettingError as bad:
                    raise ValueError(f"{spec.params}.{s.name} must be {bad}, got "
                                     f"{value!r}") from None
        values = {s.name: getattr(self, s.name) for s in spec.settings}
        if spec.ordered and all(map(_is_concrete, values.values())) \
                and not spec.ordered(values):
            raise ValueError(f"{spec.params}: {spec.consistent(values)}")

    fields = [(s.name, object, dataclasses.field(default=s.default,
                                                 metadata={"static": s.static}))
              for s in spec.settings]
    cls = dataclasses.make_dataclass(spec.params, fields, frozen=True, namespace={
        "__post_init__": __post_init__, "__doc__": _doc(spec), "method": spec.name})
    cls.__module__ = spec.jax.split(":")[0]
    return register(cls)


def check_params(params, method: str) -> None:
    """TypeError unless `params` is `method`'s params class: a wrong one (another method's,
    a dict, None) failed deep inside with an AttributeError naming some setting."""
    cls = params_class(method)
    if not isinstance(params, cls):
        raise TypeError(f"method {method} takes {cls.__name__}, got {type(params).__name__}")


def settings_hold(params):
    """A boolean scalar: every traced setting of `params` is what the schema accepts (its
    range, and the method's order between settings), judged on the values themselves.
    Plain numbers were checked when the params were made; arrays and tracers (vmapped or
    jitted gains) are judged here, so that the estimators report valid=False with rate 0
    where a gain is out of its range: a divisor <= 0 or inf made a full-rate command."""
    import jax.numpy as jnp

    spec = schema.method(params.method)
    ok = jnp.asarray(True)
    for s in spec.settings:
        if not s.static:
            ok = ok & s.holds(getattr(params, s.name), jnp)
    if spec.ordered:
        ok = ok & spec.ordered({s.name: getattr(params, s.name) for s in spec.settings})
    return ok


def default_params(method: str):
    """The paper's settings of `method` as its params pytree."""
    return params_class(method)()


def params_from_settings(method: str, settings: dict, strict: bool = False):
    """Params from a bundle's estimator dict (bundle-only keys such as the CNN's arch are
    dropped; sectors become tuples, as the defaults are). `strict`: a key that is no
    setting of the method is a ValueError naming it, not dropped (a typo in a settings
    file would otherwise leave the default in place without a word)."""
    spec = schema.method(method)
    if not isinstance(settings, dict):
        raise TypeError(f"settings of method {spec.name} must be a dict of setting names, "
                        f"got {type(settings).__name__}")
    names = {s.name for s in spec.settings}
    unknown = sorted(set(settings) - names)
    if strict and unknown:
        raise ValueError(f"method {spec.name} has no setting {unknown[0]!r}")
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in settings.items()
              if k in names}
    return params_class(method)(**values)


def settings_of(params) -> dict:
    """The JSON-ready settings of a params pytree (0-d arrays to numbers, tuples to lists)."""
    import numpy as np

    def plain(value):
        if isinstance(value, (tuple, list)):
            return [plain(v) for v in value]
        if value is None or isinstance(value, (str, bool, int, float)):
            return value
        array = np.asarray(value)
        if array.ndim != 0:
            raise ValueError(f"expected a scalar setting, got an array of shape {array.shape}")
        return array.item()

    return {f.name: plain(getattr(params, f.name)) for f in dataclasses.fields(params)}
