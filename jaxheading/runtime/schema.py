"""The settings schema and the method registry: every setting and paper value, written once.

Standard library only, so the onboard runtime (NumPy) and every layer above it read the
same table. Per method it lists each setting's type, default (the paper's), unit,
constraint, whether it is static (a size: part of the `jit` key) or traced, whether it is a
tunable gain (with its search transform) and a one-line doc. Generated from it:

    jaxheading.params           the JAX params pytrees (LidarParams, DepthParams, ...)
    jaxheading.runtime.bundle   the manifest's validation and defaults
    jaxheading.app              the estimator flags of estimate / fly / export / tune
    train.space                 the search space of every tuner

A method is one `Method` entry in `METHODS`: name, sensor, settings, and the dotted names of
its JAX function and its NumPy twin (resolved lazily by the layers that may import them).
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Callable

from jaxheading.runtime import conventions

__all__ = ["PAPER", "Trial", "SENSORS", "CONTOUR_MODES", "CNN_LABELS", "CNN_PRECISIONS",
           "FIELD_LAWS", "FIELD_LAW", "LIMITS", "RUN_LIMITS", "Search", "Setting", "Method",
           "METHODS", "SettingError", "cnn_parameters", "method", "method_names",
           "camera_methods"]


@dataclasses.dataclass(frozen=True)
class _Paper:
    """The paper's platform and sensors (sections 2.2.4, 2.3 and 4), SI units."""

    image_width: int = 640  # alpha: the PlayStation Eye's width, px
    image_height: int = 480
    camera_fov: float = math.radians(75.0)  # horizontal
    camera_hz: float = 20.0
    lidar_beams: int = 360  # RPLidar A2
    lidar_hz: float = 10.0
    range_min: float = 0.15  # m
    range_max: float = 12.0  # m
    vx: float = 0.5  # m/s forward
    altitude: float = 1.0  # m above the floor
    mass: float = 1.5  # kg
    cnn_mape_train: float = 10.4  # %, the CNN's reported error against label (i)
    cnn_mape_validation: float = 12.9
    cnn_images: int = 5067  # 2.2.3: frames of 50 m of tunnel, shuffled, 70% train / 30% val
    cnn_tunnel_length: float = 50.0  # m
    cnn_label_size: int = 512  # px: the offline labels come from 512x512 images
    cnn_epochs: int = 200  # 2.2.3: trained for 200 epochs of 150 steps
    cnn_steps: int = 150
    figure_duration: float = 100.0  # s: the time axis of Figs 8, 10, 12 and 13
    trials: tuple = ()  # the field trials of section 4, one `Trial` per method

    def trial(self, method: str) -> Trial:
        for t in self.trials:
            if t.method == method:
                return t
        raise KeyError(method)


@dataclasses.dataclass(frozen=True)
class Trial:
    """One field trial of section 4: where a method flew and the figures that show it.

    `site` is a sim tunnel preset (`jaxheading.sim.tunnel.PRESETS`); `axis` is the yaw-rate
    axis of its command figure, rad/s: None where it is the method's own span 0.5 / beta.
    """

    method: str
    letter: str  # the paper's a) - d)
    site: str
    rate_figure: int  # the heading-rate command against time
    frame_figure: int | None = None  # onboard frames with the estimate
    axis: float | None = None


PAPER = _Paper(trials=(
    Trial("depth", "a", "mjolkudd", rate_figure=8, frame_figure=7),
    Trial("contour", "b", "mjolkudd", rate_figure=10, frame_figure=9),
    Trial("cnn", "c", "mine790", rate_figure=12, frame_figure=11),
    Trial("lidar", "d", "mjolkudd", rate_figure=13, axis=0.2),  # Fig. 13's axis: +-0.2 rad/s
))
SENSORS = ("camera", "lidar")
CONTOUR_MODES = ("paper", "moments", "otsu2", "band")  # jaxheading.contour's docstring
CNN_LABELS = ("truth", "paper", "pursuit")  # what the CNN regresses (train.cnn_train's doc)
# the compute dtype of the CNN's training step (train.cnn_train's doc); the weights, the
# optimizer, the loss, the bundle and inference stay float32 either way
CNN_PRECISIONS = ("float32", "bfloat16")


class SettingError(ValueError):
    """A setting value outside its declared type or constraint; the text says what it needs."""


# ------------------------------------------------------------------ value kinds
# Each takes a value and returns it normalised (ints as int, floats as float, sectors as
# [lo, hi], architectures as dicts) or raises SettingError with what was expected.


# The estimators compute in float32: a setting must be a float32 number, and a divisor
# one that float32 does not flush to 0 (1e-300 would, and 1e300 would become inf).
_FLOAT32_MAX = 3.4028234663852886e38


def _real(value) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise SettingError("a number")
    try:
        value = float(value)
    except OverflowError:  # an integer of hundreds of digits
        raise SettingError("a finite number") from None
    if not abs(value) <= _FLOAT32_MAX:  # NaN too
        raise SettingError("a finite number (within float32's range)")
    return value


def _positive(value) -> float:
    value = _real(value)
    if not value > 0:
        raise SettingError("a number > 0")
    if value < conventions.FLT_MIN:
        raise SettingError("a number >= 1.2e-38 (float32's least normal)")
    return value


def _scattering(value) -> float:
    """theta of eq. 2, 1/m: it only scales the depth map, -ln(T) / theta with -ln(T) in
    [0, -ln(t_min)] <= 87.4, and K-means is blind to scale, but only while the map and its
    squared distances stay normal float32 numbers: 1e-38 made every depth inf (one
    cluster, a valid centred command) and 3e38 made them subnormal (XLA flushes those to 0,
    NumPy does not). [1e-6, 1e6] is any medium's range, clean air to dense smoke, and
    more."""
    value = _real(value)
    if not SCATTERING[0] <= value <= SCATTERING[1]:
        raise SettingError(f"a number in [{SCATTERING[0]:g}, {SCATTERING[1]:g}] 1/m")
    return value


def _below_one(value) -> float:
    value = _positive(value)
    if not value < 1:
        raise SettingError("a number in (0, 1)")
    return value


def _yaw_rate(value) -> float:
    value = _positive(value)
    if not value <= LIMITS["yaw_rate"]:
        raise SettingError(f"a number in (0, {LIMITS['yaw_rate']:.4g}] rad/s")
    return value


def _non_negative(value) -> float:
    value = _real(value)
    if value < 0:
        raise SettingError("a number >= 0")
    return value


def _distance(value) -> float:
    """A lidar range limit, m: within a 2D lidar's reach (`conventions.MAX_RANGE`), as the
    limits a message sends are (past it, float32 sums of the ranges overflow)."""
    value = _non_negative(value)
    if not value <= conventions.MAX_RANGE:
        raise SettingError(f"a number in [0, {conventions.MAX_RANGE:g}] m")
    return value


def _reach(value) -> float:
    value = _positive(value)
    if not value <= conventions.MAX_RANGE:
        raise SettingError(f"a number in (0, {conventions.MAX_RANGE:g}] m")
    return value


def _fraction(value) -> float:
    value = _real(value)
    if not 0 < value <= 1:
        raise SettingError("a number in (0, 1]")
    return value


def _integer(value, least: int, most: int) -> int:
    """An int in [least, most]: `most` bounds the sizes that drive memory or time (LIMITS)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) \
            or not least <= value <= most:
        raise SettingError(f"an integer in [{least}, {most}]")
    return int(value)


def _odd(value, most: int) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) \
            or not 1 <= value <= most or value % 2 == 0:
        raise SettingError(f"an odd integer in [1, {most}]")
    return int(value)


_SECTOR_SLACK = 1e-3  # rad: takes pi written to 3 decimals


def _sector(value) -> list:
    if not isinstance(value, (list, tuple)) or len(value) != 2:  # a dict has a len too
        raise SettingError("[lo, hi] in radians")
    lo, hi = _real(value[0]), _real(value[1])
    if not lo < hi:
        raise SettingError("[lo, hi] with lo < hi")
    # beam angles are wrapped to [-pi, pi): an edge beyond would only look like it widens
    # the sector
    if not (-math.pi - _SECTOR_SLACK <= lo and hi <= math.pi + _SECTOR_SLACK):
        raise SettingError("[lo, hi] within [-pi, pi]")
    return [lo, hi]


SCATTERING = (1e-6, 1e6)  # 1/m: the bounds of `_scattering`

# `Setting.holds`: each kind's rule on float32 arrays (traced settings pass `check`
# unseen). NaN fails every comparison.
_HOLDS = {
    _real: lambda v: abs(v) <= _FLOAT32_MAX,
    _positive: lambda v: (v >= conventions.FLT_MIN) & (v <= _FLOAT32_MAX),
    _below_one: lambda v: (v >= conventions.FLT_MIN) & (v < 1),
    _yaw_rate: lambda v: (v >= conventions.FLT_MIN) & (v <= LIMITS["yaw_rate"]),
    _non_negative: lambda v: (v >= 0) & (v <= _FLOAT32_MAX),
    _fraction: lambda v: (v > 0) & (v <= 1),
    _scattering: lambda v: (v >= SCATTERING[0]) & (v <= SCATTERING[1]),
    _distance: lambda v: (v >= 0) & (v <= conventions.MAX_RANGE),
    _reach: lambda v: (v >= conventions.FLT_MIN) & (v <= conventions.MAX_RANGE),
    _sector: lambda lo, hi: ((lo < hi) & (-math.pi - _SECTOR_SLACK <= lo)
                             & (hi <= math.pi + _SECTOR_SLACK)),
}

# Upper bounds of the sizes that drive memory or time (README, "Failure behaviour"); every
# default is well inside. Windows: 99 px/beams is 6.6x the paper's 15 px patch (the
# window's cost grows with it, and a wider one flattens a 640 px frame to a few blobs).
LIMITS = {
    "k": 64,  # K-means clusters: (H*W, K) distances per Lloyd step; the paper uses 3
    "iterations": 1000,  # Lloyd steps; they converge in tens
    "window": 99,  # patch, closing_size, median_window: odd, px or beams
    "size": 1024,  # CNN input side, px: above the paper's 640 px frames nothing is gained
    "blocks": 8,  # CNN conv + pool blocks
    "width": 1024,  # filters per block
    "dense": 8192,  # dense units
    "kernel": 15,  # conv kernel side, px
    "cnn_params": 2**26,  # 67M weights = 256 MiB of float32; the default net has 7.4M
    # max_yaw_rate, rad/s: two turns a second, 12x the paper's clip; a heading command past
    # it is a typo, not a gain (the tuners search 0.1-1.5)
    "yaw_rate": 4 * math.pi,
}

# The lateral laws of a flight's --avoid-walls, each with the FlightConfig field of its gain
# (sim.rollout: what each law computes), and the default, chosen on train tunnels
# (BENCHMARKS.md, "The potential field").
FIELD_LAWS = {"inverse_square": "field_gain", "balance": "centring_gain"}
FIELD_LAW = "balance"

# Limits of a run, shared by the sim, the tuners and the command line (README, "Failure
# behaviour"); a batch under them can still be refused by the memory check.
RUN_LIMITS = {
    "seed": 2**31 - 1,  # JAX keys wrap at 2**32 (2**32 flies as 0); tune uses seed + 1
    "batch": 2**20,  # drones / episodes flown at once: ~0.2 MB each for lidar, 11 MB camera
    "duration": 14400.0,  # s per episode: the longest tunnel (5000 m) at 0.5 m/s + 30% is 13000
    "image_side": 8192,  # px of an input image (decoded RGB: 200 MB at 8192 x 8192)
    # beams of an input scan: the RPLidar A2 gives 360, dense 2D lidars ~3000
    "scan_beams": conventions.MAX_BEAMS,
}

ARCH_DEFAULT = {"widths": [32, 64], "dense": 128, "kernel": 3, "dropout": 0.5, "size": 128}


def feature_side(arch: dict) -> int:
    """Side of the CNN's last feature map: each block is a 'valid' conv then a 2x2 pool."""
    side = arch["size"]
    for _ in arch["widths"]:
        side = (side - arch["kernel"] + 1) // 2
    return side


def _arch(value) -> dict:
    """The CNN's shape, `jaxheading.cnn.Architecture.to_dict()`."""
    keys = ", ".join(ARCH_DEFAULT)
    if not isinstance(value, dict):
        raise SettingError(f"an object with keys {keys}")
    missing = [k for k in ARCH_DEFAULT if k not in value]
    unknown = sorted(set(value) - set(ARCH_DEFAULT))
    if missing or unknown:
        raise SettingError(f"an object with keys {keys} (missing {missing}, unknown {unknown})")
    widths = value["widths"]
    if not isinstance(widths, (list, tuple)) or not 1 <= len(widths) <= LIMITS["blocks"]:
        raise SettingError(f"an arch whose widths is a list of 1 to {LIMITS['blocks']} "
                           f"integers")

    def field(name, v, check, *bounds):
        try:
            return check(v, *bounds)
        except SettingError as bad:
            raise SettingError(f"an arch whose {name} is {bad}") from None

    out = {"widths": [field(f"widths[{i}]", w, _integer, 1, LIMITS["width"])
                      for i, w in enumerate(widths)],
           "dense": field("dense", value["dense"], _integer, 1, LIMITS["dense"]),
           "kernel": field("kernel", value["kernel"], _integer, 1, LIMITS["kernel"]),
           "dropout": field("dropout", value["dropout"], _real),
           "size": field("size", value["size"], _integer, 1, LIMITS["size"])}
    if not 0 <= out["dropout"] < 1:
        raise SettingError("an arch whose dropout is in [0, 1)")
    if feature_side(out) < 1:
        raise SettingError(f"an arch whose {out['size']} px input survives "
                           f"{len(out['widths'])} conv + pool blocks")
    if cnn_parameters(out) > LIMITS["cnn_params"]:
        raise SettingError(f"an arch of at most {LIMITS['cnn_params']:,} weights (this one has "
                           f"{cnn_parameters(out):,})")
    return out


def cnn_parameters(arch: dict) -> int:
    """Weights and biases of `jaxheading.cnn.HeadingCNN` with this arch."""
    chans = [1, *arch["widths"]]
    k2 = arch["kernel"] ** 2
    convs = sum(k2 * cin * cout + cout for cin, cout in zip(chans[:-1], chans[1:], strict=True))
    flat = feature_side(arch) ** 2 * chans[-1]
    return convs + flat * arch["dense"] + arch["dense"] + arch["dense"] + 1


# ------------------------------------------------------------------ settings


@dataclasses.dataclass(frozen=True)
class Search:
    """How a tuner moves a gain: u in [0, 1] maps to [low, high], log-scaled.

    `xp` is the array namespace (math for scalars, numpy or jax.numpy for arrays).
    """

    low: float
    high: float

    def decode(self, u, xp=math):
        lo, hi = math.log(self.low), math.log(self.high)
        return xp.exp(lo + u * (hi - lo))

    def encode(self, value, xp=math):
        lo, hi = math.log(self.low), math.log(self.high)
        return (xp.log(value) - lo) / (hi - lo)


@dataclasses.dataclass(frozen=True)
class Setting:
    """One estimator setting. `check(value)` returns it normalised or raises SettingError."""

    name: str
    default: object
    unit: str
    doc: str
    kind: Callable = _real
    static: bool = False  # a size or mode: part of the jit key, never traced
    search: Search | None = None  # set for the gains the tuners move
    optional: bool = False  # None allowed (alpha: "the image width")
    flag: str | None = None  # CLI flag when it is not --NAME (mode: --contour-mode)
    choices: tuple = ()

    @property
    def gain(self) -> bool:
        return self.search is not None

    @property
    def cli_flag(self) -> str:
        return "--" + (self.flag or self.name.replace("_", "-"))

    def check(self, value):
        if value is None and self.optional:
            return None
        if self.choices:
            if value not in self.choices:
                raise SettingError(f"one of {', '.join(self.choices)}")
            return value
        return self.kind(value)

    def holds(self, value, xp):
        """`check` for a value that may be an array or a tracer: a boolean (array), True
        where it is what `check` accepts. Static settings are checked when made: True."""
        if value is None and self.optional:
            return True
        rule = _HOLDS.get(self.kind)
        if rule is None:
            return True
        if self.kind is _sector:
            lo, hi = (xp.asarray(v, xp.float32) for v in value)
            return rule(lo, hi)
        return rule(xp.asarray(value, xp.float32))

    def expectation(self) -> str:
        """What a value must be, for help texts and messages."""
        try:
            self.check(object())
        except SettingError as bad:
            return str(bad) + (" or null" if self.optional else "")
        return "any value"


def _gain_rate() -> Setting:
    return Setting("max_yaw_rate", 1.0, "rad/s", "symmetric clip of the command (paper 2.3: "
                   "[-1, 1])", _yaw_rate, search=Search(0.1, 1.5))


def _beta(default: float, span: str) -> Setting:
    return Setting("beta", default, "", f"gain divisor: psi_dot = -(sx/alpha - 0.5)/beta "
                   f"(paper 2.2.4; {span})", _positive, search=Search(0.3, 8.0))


def _alpha() -> Setting:
    return Setting("alpha", None, "px", "normaliser of sx; null = the image width (paper: 640)",
                   _positive, optional=True)


def _lidar_ordered(s: dict):
    """The lidar's range limits in order: a bool, or a boolean array for traced values."""
    return s["range_min"] < s["range_max"]


def _lidar_consistent(s: dict) -> str | None:
    if not _lidar_ordered(s):
        return f"range_min {s['range_min']} must be below estimator.range_max {s['range_max']}"
    return None


def _cnn_consistent(s: dict) -> str | None:
    if s["size"] != s["arch"]["size"]:
        return f"size {s['size']} differs from estimator.arch.size {s['arch']['size']}"
    return None


@dataclasses.dataclass(frozen=True)
class Method:
    """A heading method: its settings and where its two implementations live.

    `jax` is "module:function" of the JAX estimator, `numpy` of its NumPy twin (a
    `(reading, settings, weights) -> dict` step); `bundle_only` settings go into the bundle
    but are no params field (the CNN's arch comes with its weights).
    """

    name: str
    sensor: str
    paper: str
    summary: str
    params: str  # the JAX params class name
    jax: str
    numpy: str
    settings: tuple[Setting, ...]
    bundle_only: tuple[Setting, ...] = ()
    weights: tuple[str, ...] = ()  # weight sets a bundle must hold
    consistent: Callable[[dict], str | None] = lambda s: None
    # the part of `consistent` that holds between traced settings, as a boolean (array)
    ordered: Callable[[dict], object] | None = None

    @property
    def all_settings(self) -> tuple[Setting, ...]:
        return self.settings + self.bundle_only

    def setting(self, name: str) -> Setting:
        for s in self.all_settings:
            if s.name == name:
                return s
        raise KeyError(name)

    @property
    def keys(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.all_settings)

    @property
    def gains(self) -> tuple[Setting, ...]:
        return tuple(s for s in self.settings if s.gain)

    def defaults(self) -> dict:
        """Every setting's default, as fresh JSON-ready values."""
        return {s.name: _fresh(s.check(s.default)) for s in self.all_settings}

    def check(self, estimator: dict) -> dict:
        """A complete, normalised copy of `estimator`, or SettingError naming the key."""
        if not isinstance(estimator, dict):
            raise SettingError(f"estimator must be an object, got {type(estimator).__name__}")
        missing = [k for k in self.keys if k not in estimator]
        if missing:
            raise SettingError(f"missing key estimator.{missing[0]} (method {self.name} needs "
                               f"{', '.join(self.keys)})")
        unknown = sorted(set(estimator) - set(self.keys))
        if unknown:
            raise SettingError(f"unknown key estimator.{unknown[0]} for method {self.name} "
                               f"(known: {', '.join(self.keys)})")
        out = {}
        for s in self.all_settings:
            try:
                out[s.name] = s.check(estimator[s.name])
            except SettingError as bad:
                raise SettingError(f"estimator.{s.name} must be {bad}, got "
                                   f"{estimator[s.name]!r}"[:300]) from None
        problem = self.consistent(out)
        if problem:
            raise SettingError(f"estimator.{problem}")
        return out


def _fresh(value):
    return [_fresh(v) for v in value] if isinstance(value, (list, tuple)) else (
        {k: _fresh(v) for k, v in value.items()} if isinstance(value, dict) else value)


_LIDAR = Method(
    name="lidar", sensor="lidar", paper="2.3", params="LidarParams",
    summary="2D lidar vector geometry: psi_dot = angle(d_l + d_c + d_r) / theta_geom",
    jax="jaxheading.lidar:lidar_heading", numpy="jaxheading.runtime.estimators:lidar_step",
    settings=(
        Setting("theta_geom", math.pi / 3, "rad", "divisor of the heading (paper 2.3: pi/3)",
                _positive, search=Search(0.3, 4.0)),
        Setting("centre_sector", (-math.pi / 4, math.pi / 4), "rad", "[lo, hi] CCW from +x",
                _sector),
        Setting("left_sector", (math.pi / 4, math.pi / 2), "rad", "[lo, hi] CCW from +x",
                _sector),
        Setting("right_sector", (-math.pi / 2, -math.pi / 4), "rad", "[lo, hi] CCW from +x",
                _sector),
        Setting("range_min", PAPER.range_min, "m", "closer returns are excluded (RPLidar A2)",
                _distance),
        Setting("range_max", PAPER.range_max, "m", "farther returns count as open space",
                _reach),
        _gain_rate(),
        Setting("median_window", 5, "beams", "median filter over neighbouring beams (paper "
                "4.4; odd, 1 = off)", lambda v: _odd(v, LIMITS["window"]), static=True),
    ),
    consistent=_lidar_consistent,
    ordered=_lidar_ordered,
)

_DEPTH = Method(
    name="depth", sensor="camera", paper="2.2.1", params="DepthParams",
    summary="dark-channel depth -> grey closing -> K-means -> darkest cluster's centroid",
    jax="jaxheading.depth:depth_heading", numpy="jaxheading.runtime.estimators:depth_step",
    settings=(
        _beta(1.25, "+-0.4 rad/s"), _alpha(), _gain_rate(),
        Setting("omega", 0.95, "", "haze kept by the dark channel prior (He et al.)", _fraction),
        Setting("t_min", 0.1, "", "lower clip of the transmission: keeps -ln(T) finite",
                _below_one),
        Setting("scattering", 1.0, "1/m", "theta of eq. 2; scales D only", _scattering),
        Setting("patch", 15, "px", "dark-channel min filter (odd)",
                lambda v: _odd(v, LIMITS["window"]), static=True),
        Setting("closing_size", 15, "px", "square structuring element of the closing (odd)",
                lambda v: _odd(v, LIMITS["window"]), static=True),
        Setting("k", 3, "", "K-means clusters", lambda v: _integer(v, 2, LIMITS["k"]),
                static=True),
        Setting("iterations", 10, "", "Lloyd iterations",
                lambda v: _integer(v, 1, LIMITS["iterations"]), static=True),
        Setting("airlight_fraction", 0.001, "", "share of pixels that set the airlight",
                _fraction, static=True),
    ),
)

_CONTOUR = Method(
    name="contour", sensor="camera", paper="2.2.2", params="ContourParams",
    summary="Otsu -> largest dark 8-connected region -> bounding-box centre",
    jax="jaxheading.contour:contour_heading",
    numpy="jaxheading.runtime.estimators:contour_step",
    settings=(
        _beta(2.5, "+-0.2 rad/s"), _alpha(), _gain_rate(),
        # band has the best worst case over three renderings of held-out tunnels (BENCHMARKS.md,
        # "Camera methods on two renderers"); "paper" is the method as published.
        Setting("mode", "band", "", "variant: paper (the literal box centre), moments, otsu2, "
                "band", static=True, flag="contour-mode", choices=CONTOUR_MODES),
        Setting("band", 1 / 3, "", "band mode: band height as a fraction of the image height",
                _fraction, static=True),
    ),
)

_CNN = Method(
    name="cnn", sensor="camera", paper="2.2.3", params="CnnParams",
    summary="a small CNN regresses the centroid from 128x128 grey",
    jax="jaxheading.cnn:cnn_heading", numpy="jaxheading.runtime.estimators:cnn_step",
    settings=(
        _beta(2.5, "+-0.2 rad/s"), _gain_rate(),
        Setting("size", ARCH_DEFAULT["size"], "px", "the network's square input",
                lambda v: _integer(v, 1, LIMITS["size"]), static=True),
    ),
    bundle_only=(Setting("arch", ARCH_DEFAULT, "", "the network's shape (widths, dense, "
                         "kernel, dropout, size)", _arch),),
    weights=("cnn",),
    consistent=_cnn_consistent,
)

METHODS: dict[str, Method] = {m.name: m for m in (_LIDAR, _DEPTH, _CONTOUR, _CNN)}


def method_names() -> tuple[str, ...]:
    return tuple(METHODS)


def camera_methods() -> tuple[str, ...]:
    return tuple(name for name, m in METHODS.items() if m.sensor == "camera")


def method(name) -> Method:
    """The registry entry of `name`; SettingError listing the methods otherwise."""
    if not isinstance(name, str) or name not in METHODS:
        raise SettingError(f"unknown method {name!r}; expected one of {', '.join(METHODS)}")
    return METHODS[name]


def check_rate(alpha, beta, max_yaw_rate) -> None:
    """SettingError for an `alpha`, `beta` or `max_yaw_rate` of section 2.2.4's map that is
    a known number outside its setting's rule (a negative limit made every centroid a full
    turn). Arrays and traced values pass: the estimators' gate makes those no command."""
    rules = METHODS["contour"]
    for name, value in (("alpha", alpha), ("beta", beta), ("max_yaw_rate", max_yaw_rate)):
        if isinstance(value, numbers.Real):  # Python and NumPy numbers, not arrays
            try:
                rules.setting(name).check(value)
            except SettingError as bad:
                raise SettingError(f"{name} must be {bad}, got {value!r}"[:300]) from None
