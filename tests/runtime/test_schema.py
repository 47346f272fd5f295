"""One source of truth: the settings schema drives the params, the bundle and the CLI.

Also the layers: an AST walk of every import fails on an arrow that runs back up.
"""

import ast
import dataclasses
import math
import re
from pathlib import Path

import pytest

import jaxheading as jh
from jaxheading import methods
from jaxheading.app import cli
from jaxheading.app.flags import settings_from_flags
from jaxheading.params import default_params
from jaxheading.runtime import schema
from jaxheading.runtime.bundle import default_estimator

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("name", schema.method_names())
def test_params_bundle_and_registry_derive_from_the_schema(name):
    spec = schema.METHODS[name]
    params = default_params(name)
    fields = dataclasses.fields(params)
    assert [f.name for f in fields] == [s.name for s in spec.settings]
    for f, s in zip(fields, spec.settings, strict=True):
        assert getattr(params, f.name) == s.default, f.name
        assert f.metadata.get("static", False) == s.static, f.name
    bundle = default_estimator(name)
    assert list(bundle) == list(spec.keys)
    for s in spec.all_settings:
        want = list(s.default) if isinstance(s.default, tuple) else s.default
        assert bundle[s.name] == want, s.name
    est = methods.get(name)
    assert est.params is type(params) and est.sensor == spec.sensor
    assert est.fn.__module__ + ":" + est.fn.__name__ == spec.jax


@pytest.mark.parametrize("name", schema.method_names())
def test_cli_defaults_are_the_schemas(name):
    parser = cli.build_parser()
    argv = ["estimate", name, "x"] + (["--weights", "w"] if name == "cnn" else [])
    args = parser.parse_args(argv)
    assert settings_from_flags(args, name) == {}  # nothing given: the params' defaults apply
    helps = {a.dest: a for a in parser._subparsers._group_actions[0].choices["estimate"]._actions}
    for s in schema.METHODS[name].settings:
        action = helps[f"setting_{s.name}"]
        assert s.cli_flag in action.option_strings
        assert f"{name} {s.default!r}" in action.help, s.name  # the default shown is the schema's
    for s in schema.METHODS[name].settings:  # and a value given is checked by the schema
        value = s.default if s.default is not None else 1.0
        text = ",".join(map(str, value)) if isinstance(value, tuple) else str(value)
        args = parser.parse_args(argv + [f"{s.cli_flag}={text}"])
        got = settings_from_flags(args, name)[s.name]
        assert got == (list(value) if isinstance(value, tuple) else value), s.name


def test_cli_refuses_a_setting_the_method_lacks_and_bad_values():
    parser = cli.build_parser()
    args = parser.parse_args(["estimate", "lidar", "x", "--beta", "2"])
    with pytest.raises(ValueError, match="--beta applies to method depth and contour and cnn"):
        settings_from_flags(args, "lidar")
    for argv in (["--median-window", "4"], ["--contour-mode", "nope"], ["--beta", "NaN"]):
        with pytest.raises(SystemExit):
            parser.parse_args(["estimate", "lidar", "x", *argv])


def test_tuners_search_the_schemas_gains():
    from jaxheading.train.space import axes

    for name, spec in schema.METHODS.items():
        assert axes(name) == spec.gains
        assert [g.name for g in spec.gains][-1] == "max_yaw_rate"
    assert [g.name for g in schema.METHODS["lidar"].gains] == ["theta_geom", "max_yaw_rate"]


# A paper value or default written anywhere but the schema is a second source of truth.
_PAPER_LITERALS = {
    r"beta\W.*\b(1\.25|2\.5)\b": "a beta", r"\bmath\.pi / 3\b": "theta_geom",
    r"range_min\W.*\b0\.15\b": "range_min", r"range_max\W.*\b12(\.0)?\b": "range_max",
    r'"band"': "the contour default", r"math\.radians\(75": "the camera FoV",
    r"(width|alpha)\w*\W.*\b640\b": "the image width", r"height\w*\W.*\b480\b": "the image height",
    r'\("paper", "moments"': "the contour modes", r"\b9798\b": "the grey weights",
    r"\bvx\b.*\b0\.5\b": "the forward speed", r"median_window\W.*\b[35]\b": "the median window",
}
_SOURCES = ["jaxheading", "sim", "train"]


def test_paper_values_are_written_once():
    found = []
    for folder in _SOURCES:
        for path in (ROOT / folder).rglob("*.py"):
            if path.name == "schema.py" or path.name == "conventions.py":
                continue
            for n, line in enumerate(path.read_text().splitlines(), 1):
                code = line.split("#")[0]
                for pattern, what in _PAPER_LITERALS.items():
                    if re.search(pattern, code) and '"""' not in line:
                        found.append(f"{path.relative_to(ROOT)}:{n}: {what}: {line.strip()}")
    # docstrings may name the values; code may not
    found = [f for f in found if not _in_docstring(f)]
    assert not found, "\n".join(found)


def _in_docstring(entry: str) -> bool:
    file, line = entry.split(":")[:2]
    tree = ast.parse((ROOT / file).read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str):
            if node.lineno <= int(line) <= node.end_lineno:
                return True
    return False


# ------------------------------------------------------------------ layers

# Bottom to top; a module may import only its own layer and those below.
_LAYERS = [
    ("runtime", ("jaxheading.runtime",)),
    ("estimators", ("jaxheading",)),  # every other jaxheading module but the three below
    ("sim", ("jaxheading.sim",)),
    ("train", ("jaxheading.train",)),
    ("app", ("jaxheading.app",)),
]


def _layer(module: str) -> int:
    best = None
    for i, (_, prefixes) in enumerate(_LAYERS):
        for p in prefixes:
            if module == p or module.startswith(p + "."):
                if best is None or len(p) > len(_LAYERS[best][1][0]):
                    best = i
    return best


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[0] in ("sim", "train"):
        parts = ["jaxheading"] + parts
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _imports(path: Path):
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield node.lineno, a.name
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.lineno, node.module
            for a in node.names:  # from jaxheading import methods: a module too
                yield node.lineno, f"{node.module}.{a.name}"


def test_imports_never_run_back_up_the_layers():
    bad = []
    for folder in _SOURCES:
        for path in (ROOT / folder).rglob("*.py"):
            me = _module_name(path)
            mine = _layer(me)
            for line, target in _imports(path):
                if target == "jaxheading":  # the lazy package root (its __version__)
                    continue
                if target.split(".")[0] in ("sim", "train"):
                    bad.append(f"{me}:{line} imports {target} (a top-level name: use "
                               f"jaxheading.{target})")
                    continue
                if not target.startswith("jaxheading"):
                    continue
                theirs = _layer(target)
                if theirs is not None and theirs > mine:
                    bad.append(f"{me}:{line} ({_LAYERS[mine][0]}) imports {target} "
                               f"({_LAYERS[theirs][0]})")
                if me.startswith("jaxheading.runtime") and not target.startswith(
                        "jaxheading.runtime") and target not in ("jaxheading",):
                    bad.append(f"{me}:{line}: the runtime imports {target}")
    assert not bad, "\n".join(bad)


def test_the_layer_walk_can_fail(tmp_path):
    # the walk sees `from jaxheading.train import x` in a sim module as running back up
    assert _layer("jaxheading.train.sweep") > _layer("jaxheading.sim.rollout")
    assert _layer("jaxheading.sim") > _layer("jaxheading.lidar")
    assert _layer("jaxheading.lidar") > _layer("jaxheading.runtime.bundle")
    assert _layer("jaxheading.app.cli") == len(_LAYERS) - 1


def test_paper_presets_are_the_papers():
    lidar = schema.METHODS["lidar"]
    assert lidar.setting("theta_geom").default == pytest.approx(math.pi / 3)
    assert schema.METHODS["depth"].setting("beta").default == 1.25
    assert schema.METHODS["contour"].setting("beta").default == 2.5
    assert (schema.PAPER.range_min, schema.PAPER.range_max) == (0.15, 12.0)
    assert schema.PAPER.image_width == 640 and schema.PAPER.vx == 0.5


def test_setting_checks_refuse_odd_types_with_a_setting_error():
    sector = schema.METHODS["lidar"].setting("centre_sector")
    theta = schema.METHODS["lidar"].setting("theta_geom")
    for bad in ({"0": 1, "1": 2}, "ab", [1.0], 3.0, [0.5, 0.1], [float("nan"), 1.0]):
        with pytest.raises(schema.SettingError):
            sector.check(bad)
    for bad in (10**400, float("inf"), True, "1.0", None, [1.0]):
        with pytest.raises(schema.SettingError):
            theta.check(bad)


def test_settings_that_make_no_sane_command_are_refused():
    # what an absurd value would do: 1e-300 becomes 0 in float32 (the divisor guard then
    # turns every offset into a full turn), 1e300 becomes inf, a 1e300 rad/s clip clips
    # nothing, a sector edge past pi covers no beam (angles wrap to [-pi, pi)), and a
    # transmission floor >= 1 makes every depth map flat
    lidar, depth = schema.METHODS["lidar"], schema.METHODS["depth"]
    refused = {lidar.setting("theta_geom"): (1e-300, 1e300, 0.0, -1.0),
               lidar.setting("max_yaw_rate"): (1e300, 13.0, 0.0),
               lidar.setting("centre_sector"): ([-100.0, 100.0], [3.0, 3.2], [-3.2, 0.0]),
               depth.setting("beta"): (1e-300, 1e39),
               depth.setting("t_min"): (1.0, 5.0, 0.0)}
    for setting, values in refused.items():
        for value in values:
            with pytest.raises(schema.SettingError):
                setting.check(value)
    kept = {lidar.setting("theta_geom"): (1e-30, 1e30), lidar.setting("max_yaw_rate"): (12.0,),
            lidar.setting("centre_sector"): ([-math.pi, math.pi], [-3.1416, 3.1416]),
            depth.setting("t_min"): (0.999,)}
    for setting, values in kept.items():
        for value in values:
            assert setting.check(value) == value
    # the same refusal reaches the params classes and the bundle checks (one schema)
    with pytest.raises(ValueError, match="max_yaw_rate"):
        jh.LidarParams(max_yaw_rate=1e300)
    with pytest.raises(schema.SettingError, match="t_min"):
        depth.check({**depth.defaults(), "t_min": 5.0})
