"""The export bundle: round trips, strict validation, the JAX-free runtime, `jaxheading export`."""

import json
import math
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import jaxheading as jh
from jaxheading.app import cli
from jaxheading.export import estimator_from_params, export_bundle
from jaxheading.params import default_params
from jaxheading.runtime import (
    BundleError,
    HeadingRuntime,
    SensorMismatchError,
    default_estimator,
    read_bundle,
    write_bundle,
)
from jaxheading.runtime.bundle import ESTIMATOR_KEYS, METHODS, cnn_weight_shapes
from jaxheading.synthetic import tunnel_frame, tunnel_scan

SMALL_ARCH = {"widths": [4, 8], "dense": 16, "kernel": 3, "dropout": 0.5, "size": 32}


def _random_cnn(arch=SMALL_ARCH, seed=0) -> dict:
    rng = np.random.default_rng(seed)
    return {k: (0.2 * rng.standard_normal(s)).astype(np.float32)
            for k, s in cnn_weight_shapes(arch).items()}


def _cnn_estimator(arch=SMALL_ARCH) -> dict:
    return {**default_estimator("cnn"), "size": arch["size"], "arch": dict(arch)}


@pytest.fixture()
def cnn_bundle(tmp_path):
    return write_bundle(tmp_path / "cnn", "cnn", _cnn_estimator(), {"cnn": _random_cnn()},
                        {"tunnel": "mjolkudd", "seed": 3})


# ------------------------------------------------------------------ round trip


@pytest.mark.parametrize("method", METHODS)
def test_round_trip(method, tmp_path):
    estimator = _cnn_estimator() if method == "cnn" else default_estimator(method)
    weights = {"cnn": _random_cnn()} if method == "cnn" else None
    path = write_bundle(tmp_path / method, method, estimator, weights,
                        {"metrics": {"cost": np.float32(1.5), "nan": float("nan")}})
    bundle = read_bundle(path)
    assert bundle.method == method and bundle.schema_version == 1 and bundle.path == path
    assert bundle.estimator == estimator
    assert bundle.provenance["jaxheading_version"] == jh.__version__
    assert bundle.provenance["created"].endswith("+00:00")  # ISO 8601, UTC
    assert bundle.provenance["metrics"] == {"cost": 1.5, "nan": None}  # strict JSON
    if weights:
        for key, value in weights["cnn"].items():
            np.testing.assert_array_equal(bundle.weights["cnn"][key], value)
            assert bundle.weights["cnn"][key].dtype == np.float32
    manifest = json.loads((path / "manifest.json").read_text())
    assert set(manifest) == {"schema_version", "method", "estimator", "weights", "provenance"}
    assert sorted(p.name for p in path.iterdir()) == (
        ["cnn.npz", "manifest.json"] if weights else ["manifest.json"])
    assert read_bundle(path / "manifest.json").estimator == estimator  # the file works too


def test_same_weights_same_digest(tmp_path):
    weights = {"cnn": _random_cnn()}
    a = write_bundle(tmp_path / "a", "cnn", _cnn_estimator(), weights)
    b = write_bundle(tmp_path / "b", "cnn", _cnn_estimator(), weights)
    digest = lambda p: json.loads((p / "manifest.json").read_text())["weights"]["cnn"]["sha256"]
    assert digest(a) == digest(b)  # fixed zip timestamps: reproducible files


def test_overwrite_is_atomic_and_refuses_foreign_directories(tmp_path, cnn_bundle):
    before = read_bundle(cnn_bundle).weights["cnn"]["head.bias"]
    bad = {"cnn": {**_random_cnn(seed=1), "head.bias": np.zeros((2,), np.float32)}}
    with pytest.raises(BundleError):
        write_bundle(cnn_bundle, "cnn", _cnn_estimator(), bad)
    np.testing.assert_array_equal(read_bundle(cnn_bundle).weights["cnn"]["head.bias"], before)
    write_bundle(cnn_bundle, "cnn", _cnn_estimator(), {"cnn": _random_cnn(seed=2)})
    after = read_bundle(cnn_bundle).weights["cnn"]["head.bias"]
    assert not np.array_equal(after, before)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cnn"]  # no temp dirs left
    other = tmp_path / "photos"
    other.mkdir()
    (other / "keep.jpg").write_bytes(b"x")
    with pytest.raises(BundleError, match="exists and is not a bundle"):
        write_bundle(other, "lidar", default_estimator("lidar"))
    assert (other / "keep.jpg").exists()


def test_defaults_and_keys_follow_the_jax_dataclasses():
    import dataclasses

    from jaxheading.cnn import CnnParams
    classes = {"lidar": jh.LidarParams, "depth": jh.DepthParams, "contour": jh.ContourParams,
               "cnn": CnnParams}
    for method, cls in classes.items():
        fields = tuple(f.name for f in dataclasses.fields(cls))
        assert ESTIMATOR_KEYS[method] == fields + (("arch",) if method == "cnn" else ())
        assert estimator_from_params(default_params(method)) == default_estimator(method), method


def test_cnn_weight_shapes_match_the_flax_model():
    from flax import nnx

    from jaxheading.cnn import Architecture, HeadingCNN, weights_dict

    for arch in (Architecture.from_dict(SMALL_ARCH),
                 Architecture(widths=(3, 5, 7), dense=9, kernel=5, size=64)):
        model = HeadingCNN(arch, rngs=nnx.Rngs(0))
        shapes = {k: v.shape for k, v in weights_dict(model).items()}
        assert shapes == cnn_weight_shapes(arch.to_dict())
    # the paper-sized network (7.4 M parameters) by shape only: no weights drawn
    model = nnx.eval_shape(lambda: HeadingCNN(Architecture(), rngs=nnx.Rngs(0)))
    flat = nnx.to_flat_state(nnx.state(model, nnx.Param))
    shapes = {".".join(map(str, path)): v.get_value().shape for path, v in flat}
    assert shapes == cnn_weight_shapes(Architecture().to_dict())


def test_export_bundle_holds_exactly_the_params(tmp_path):
    import jax.numpy as jnp

    # traced gains (0-d arrays, as a tuner leaves them) and static settings alike
    lidar = jh.LidarParams(theta_geom=jnp.float32(0.9), max_yaw_rate=0.6, median_window=3)
    got = read_bundle(export_bundle(tmp_path / "l", lidar)).estimator
    assert got["theta_geom"] == pytest.approx(0.9) and got["max_yaw_rate"] == 0.6
    assert got["median_window"] == 3 and got["range_max"] == lidar.range_max
    contour = read_bundle(export_bundle(tmp_path / "c", jh.ContourParams(beta=1.7,
                                                                         mode="paper")))
    assert contour.estimator["beta"] == 1.7 and contour.estimator["mode"] == "paper"
    # the defaults: the paper's presets
    assert read_bundle(export_bundle(tmp_path / "d", jh.DepthParams())).estimator["beta"] == 1.25
    with pytest.raises(TypeError, match="params pytree"):
        export_bundle(tmp_path / "x", {"beta": 1.0})
    with pytest.raises(BundleError, match="needs model="):
        export_bundle(tmp_path / "x", default_params("cnn"))


# ------------------------------------------------------------------ corruptions


def _edit_manifest(path, change):
    manifest = json.loads((path / "manifest.json").read_text())
    change(manifest)
    (path / "manifest.json").write_text(json.dumps(manifest))


def _flip_byte(path):
    npz = path / "cnn.npz"
    data = bytearray(npz.read_bytes())
    data[len(data) // 2] ^= 0x01
    npz.write_bytes(bytes(data))


def _set(section, key, value):
    return lambda m: m[section].__setitem__(key, value)


def _shape_in_manifest(m):
    m["weights"]["cnn"]["arrays"]["head.bias"] = [2]


def _object_array(path):
    """A pickled object array under the right name, with the manifest's digest updated."""
    import hashlib

    npz = path / "cnn.npz"
    arrays = dict(np.load(npz))
    arrays["head.bias"] = np.array([{"evil": 1}], dtype=object)
    np.savez(npz, allow_pickle=True, **arrays)
    digest = hashlib.sha256(npz.read_bytes()).hexdigest()
    _edit_manifest(path, lambda m: m["weights"]["cnn"].__setitem__("sha256", digest))


CORRUPTIONS = {
    "schema version": (lambda p: _edit_manifest(p, lambda m: m.update(schema_version=2)),
                       "manifest.json: unknown schema_version 2"),
    "no schema version": (lambda p: _edit_manifest(p, lambda m: m.pop("schema_version")),
                          "manifest.json: missing key schema_version"),
    "missing key": (lambda p: _edit_manifest(p, lambda m: m["estimator"].pop("beta")),
                    "manifest.json: missing key estimator.beta"),
    "missing section": (lambda p: _edit_manifest(p, lambda m: m.pop("provenance")),
                        "manifest.json: missing key provenance"),
    "missing created": (lambda p: _edit_manifest(p, lambda m: m["provenance"].pop("created")),
                        "manifest.json: missing key provenance.created"),
    "created no date": (lambda p: _edit_manifest(p, _set("provenance", "created", "today")),
                        "manifest.json: provenance.created must be an ISO 8601 time"),
    "created no offset": (lambda p: _edit_manifest(
        p, _set("provenance", "created", "2026-12-22T16:00:00")),
        "manifest.json: provenance.created must be an ISO 8601 time with its UTC offset"),
    "unknown key": (lambda p: _edit_manifest(p, _set("estimator", "betta", 2.0)),
                    "manifest.json: unknown key estimator.betta for method cnn"),
    "unknown method": (lambda p: _edit_manifest(p, lambda m: m.update(method="sonar")),
                       "manifest.json: unknown method 'sonar'"),
    "wrong type": (lambda p: _edit_manifest(p, _set("estimator", "beta", "fast")),
                   "manifest.json: estimator.beta must be a number, got 'fast'"),
    "bad value": (lambda p: _edit_manifest(p, _set("estimator", "max_yaw_rate", -1)),
                  "manifest.json: estimator.max_yaw_rate must be a number > 0, got -1"),
    "flipped byte": (_flip_byte, "cnn.npz: sha256 mismatch"),
    "shape in manifest": (lambda p: _edit_manifest(p, _shape_in_manifest),
                          "cnn.npz: array head.bias has shape (1,), weights.cnn.arrays"),
    "arch vs weights": (lambda p: _edit_manifest(p, lambda m: m["estimator"]["arch"].update(
                            dense=8)),
                        "weights 'cnn': dense.kernel has shape (288, 16), estimator.arch "
                        "needs (288, 8)"),
    "missing file": (lambda p: (p / "cnn.npz").unlink(), "cnn.npz: missing (listed as"),
    "escaping file": (lambda p: _edit_manifest(p, lambda m: m["weights"]["cnn"].update(
                          file="../cnn.npz")), "weights.cnn.file must be a .npz file name"),
    "pickle": (_object_array, "cnn.npz: cannot load without pickle"),
    "not json": (lambda p: (p / "manifest.json").write_text("{nope"),
                 "manifest.json: not valid JSON"),
    "no manifest": (lambda p: (p / "manifest.json").unlink(), "no manifest.json; not a bundle"),
}


@pytest.mark.parametrize("name", sorted(CORRUPTIONS))
def test_each_corruption_has_its_own_message(name, cnn_bundle):
    corrupt, message = CORRUPTIONS[name]
    corrupt(cnn_bundle)
    with pytest.raises(BundleError) as info:
        read_bundle(cnn_bundle)
    assert message in str(info.value)
    assert str(cnn_bundle) in str(info.value)  # names the bundle's file
    with pytest.raises(BundleError):
        HeadingRuntime.from_bundle(cnn_bundle)


def test_corruption_messages_are_distinct():
    messages = [message for _, message in CORRUPTIONS.values()]
    assert len(set(messages)) == len(messages)


def test_write_refuses_what_read_would_refuse(tmp_path):
    where = tmp_path / "b"
    with pytest.raises(BundleError, match="estimator.median_window must be an odd integer"):
        write_bundle(where, "lidar", {**default_estimator("lidar"), "median_window": 4})
    with pytest.raises(BundleError, match="estimator.arch needs"):
        write_bundle(where, "cnn", _cnn_estimator(),
                     {"cnn": {**_random_cnn(), "convs.0.kernel": np.zeros((3, 3, 1, 5))}})
    with pytest.raises(BundleError, match="method cnn needs weights 'cnn'"):
        write_bundle(where, "cnn", _cnn_estimator())
    with pytest.raises(BundleError, match="only numeric arrays"):
        write_bundle(where, "lidar", default_estimator("lidar"),
                     {"extra": {"x": np.array([object()])}})
    with pytest.raises(BundleError, match="estimator.size 32 differs from estimator.arch"):
        write_bundle(where, "cnn", {**_cnn_estimator(), "size": 32,
                                    "arch": {**SMALL_ARCH, "size": 64}}, {"cnn": _random_cnn()})
    assert not where.exists()


# ------------------------------------------------------------------ runtime vs JAX


def _jax_rates(frame, ranges, angles, model) -> dict:
    from jaxheading.cnn import CnnParams, cnn_heading

    return {"lidar": float(jh.lidar_heading(jh.LidarParams(), ranges, angles).yaw_rate),
            "depth": float(jh.depth_heading(jh.DepthParams(), frame).yaw_rate),
            "contour": float(jh.contour_heading(jh.ContourParams(), frame).yaw_rate),
            "cnn": float(cnn_heading(CnnParams(size=SMALL_ARCH["size"]), model,
                                     frame).yaw_rate)}


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """Bundles of every method exported from the JAX side, a frame, a scan, JAX's rates."""
    from flax import nnx

    from jaxheading.cnn import Architecture, HeadingCNN

    d = tmp_path_factory.mktemp("exported")
    model = HeadingCNN(Architecture.from_dict(SMALL_ARCH), rngs=nnx.Rngs(4))
    for method in METHODS:
        params = default_params(method)
        if method == "cnn":  # the params the network takes (export refuses others)
            params = params.replace(size=model.arch.size)
        export_bundle(d / method, params, model=model if method == "cnn" else None)
    frame = tunnel_frame(160, 120, yaw=-0.2, seed=1)  # open end on the left: turn left
    ranges, angles = tunnel_scan(yaw=-0.2, noise=0.01, seed=1)
    return d, frame, ranges, angles, _jax_rates(frame, ranges, angles, model)


def test_runtime_from_exported_bundles_matches_jax(exported):
    d, frame, ranges, angles, expected = exported
    for method in METHODS:
        rt = HeadingRuntime.from_bundle(d / method)
        out = rt.step_scan(ranges, angles) if method == "lidar" else rt.step_image(frame)
        assert out.method == method and out.valid
        # float32 on both sides; the runtime sums in float64 (estimators.py), hence 1e-5
        assert out.yaw_rate == pytest.approx(expected[method], abs=1e-5), method
        if method in ("depth", "contour"):
            assert out.yaw_rate > 0  # open on the left turns left (REP-103)
        if method == "lidar":
            assert out.heading > 0 and out.sx is None
        else:
            assert 0 <= out.sx <= frame.shape[1] and out.heading is None


def test_runtime_imports_and_runs_without_jax(exported):
    d, frame, ranges, angles, expected = exported
    code = textwrap.dedent(f"""
        import json, sys
        for name in ("jax", "jaxlib", "flax", "mujoco", "optax", "evosax"):
            sys.modules[name] = None  # any import of these now fails
        import numpy as np
        import jaxheading.runtime as rt
        data = np.load({str(d / "inputs.npz")!r})
        out = {{}}
        for method in ("lidar", "depth", "contour", "cnn"):
            runtime = rt.HeadingRuntime.from_bundle({str(d)!r} + "/" + method)
            step = (runtime.step_scan(data["ranges"], data["angles"]) if method == "lidar"
                    else runtime.step_image(data["frame"]))
            out[method] = step.yaw_rate
        heavy = [m for m in ("jax", "flax", "mujoco") if sys.modules.get(m) is not None]
        print(json.dumps({{"rates": out, "heavy": heavy}}))
    """)
    np.savez(d / "inputs.npz", frame=frame, ranges=ranges, angles=angles)
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120)
    assert run.returncode == 0, run.stderr
    result = json.loads(run.stdout)
    assert result["heavy"] == []
    for method, rate in result["rates"].items():
        assert rate == pytest.approx(expected[method], abs=1e-5), method


def test_runtime_inputs_and_wrong_sensor(exported):
    d, frame, ranges, angles, _ = exported
    camera = HeadingRuntime.from_bundle(d / "contour")
    rgb = camera.step_image(frame)
    assert camera.step_image(frame[..., ::-1], encoding="bgr8") == rgb
    rgba = np.concatenate([frame, np.full(frame.shape[:2] + (1,), 255, np.uint8)], -1)
    assert camera.step_image(rgba).yaw_rate == rgb.yaw_rate
    assert camera.step_image(rgba[..., [2, 1, 0, 3]], encoding="bgra8").yaw_rate == rgb.yaw_rate
    assert camera.step_image(frame.astype(np.float32) / 255).yaw_rate == rgb.yaw_rate
    grey = camera.step_image(frame[..., 0])
    assert grey.valid and math.isfinite(grey.yaw_rate)
    flat = camera.step_image(np.full((120, 160, 3), 40, np.uint8))
    assert not flat.valid and flat.yaw_rate == 0.0  # nothing to separate: no command
    with pytest.raises(ValueError, match="a mono8 image has 1 channel"):
        camera.step_image(frame, encoding="mono8")
    with pytest.raises(SensorMismatchError, match="call step_image or step_image_msg, "
                                                  "not step_scan"):
        camera.step_scan(ranges, angles)
    lidar = HeadingRuntime.from_bundle(d / "lidar")
    with pytest.raises(SensorMismatchError, match="call step_scan or step_laserscan, "
                                                  "not step_image"):
        lidar.step_image(frame)
    # tunnel_scan's angles are -pi + 2 pi i / 360 (not float32 differences: their rounding,
    # times 270 beams, would move the beam at pi / 2 past the sector edge's tolerance)
    msg = {"angle_min": -math.pi, "angle_increment": 2 * math.pi / 360,
           "ranges": ranges.tolist(), "range_min": 0.15, "range_max": 12.0,
           "intensities": []}
    assert lidar.step_laserscan(msg).yaw_rate == pytest.approx(
        lidar.step_scan(ranges, angles).yaw_rate, abs=1e-6)


def test_direct_construction(exported):
    d, frame, ranges, angles, expected = exported
    bundle = read_bundle(d / "cnn")
    rt = HeadingRuntime("cnn", bundle.estimator, bundle.weights["cnn"])  # a flat dict too
    assert rt.step_image(frame).yaw_rate == pytest.approx(expected["cnn"], abs=1e-5)
    rt = HeadingRuntime("lidar", {**default_estimator("lidar"), "median_window": 5})
    assert rt.step_scan(ranges, angles).yaw_rate > 0
    with pytest.raises(BundleError, match="missing key estimator.theta_geom"):
        HeadingRuntime("lidar", {"beta": 1.0})
    with pytest.raises(BundleError, match="method cnn needs weights 'cnn'"):
        HeadingRuntime("cnn", bundle.estimator)


# ------------------------------------------------------------------ jaxheading export


def test_export_cli(tmp_path, capsys):
    out = tmp_path / "lidar"
    assert cli.main(["export", "--method", "lidar", "--theta-geom", "1.2", "--median-window",
                     "5", "--set", "range_max=10", "--out", str(out)]) == 0
    assert "lidar bundle written" in capsys.readouterr().out
    bundle = read_bundle(out)
    assert bundle.estimator["theta_geom"] == 1.2 and bundle.estimator["median_window"] == 5
    assert bundle.estimator["range_max"] == 10.0
    assert bundle.provenance["command"] == "export"
    # from an existing bundle: its settings, changed by the flags
    again = tmp_path / "again"
    assert cli.main(["export", "--bundle", str(out), "--max-yaw-rate", "0.5",
                     "--out", str(again)]) == 0
    derived = read_bundle(again)
    assert derived.estimator == {**bundle.estimator, "max_yaw_rate": 0.5}
    assert derived.provenance["source"]["bundle"] == str(out)


def test_export_cli_cnn_weights(tmp_path, capsys):
    weights = tmp_path / "w.npz"
    np.savez(weights, **_random_cnn())
    out = tmp_path / "cnn"
    assert cli.main(["export", "--method", "cnn", "--weights", str(weights), "--set",
                     "size=32", "--beta", "2.0", "--out", str(out)]) == 0
    bundle = read_bundle(out)
    assert bundle.estimator["arch"] == {**SMALL_ARCH, "dropout": 0.5}
    assert bundle.estimator["beta"] == 2.0
    np.testing.assert_array_equal(bundle.weights["cnn"]["head.kernel"],
                                  np.load(weights)["head.kernel"])


@pytest.mark.parametrize("argv, message", [
    (["--method", "depth", "--theta-geom", "1"], "--theta-geom applies to method lidar "
                                                  "only, not depth"),
    (["--method", "depth", "--set", "theta_geom=1"], "unknown key estimator.theta_geom for "
                                                     "method depth"),
    (["--method", "cnn"], "method cnn needs --weights"),
    (["--method", "lidar", "--weights", "w.npz"], "--weights applies to method cnn only, "
                                                  "not lidar"),
    (["--bundle", "nowhere"], "nowhere: no such bundle directory"),  # a data error: 1
    (["--method", "contour", "--set", "patch"], "expected KEY=VALUE"),
    (["--beta", "2"], "--method is required"),
])
def test_export_cli_errors(argv, message, tmp_path, capsys):
    code = 1 if "--bundle" in argv else 2
    assert cli.main(["export", *argv, "--out", str(tmp_path / "b")]) == code
    err = capsys.readouterr().err
    assert err.startswith("jaxheading: ") and message in err
    assert len(err.strip().splitlines()) == 1


def test_a_bundle_written_before_the_schema_still_loads(tmp_path):
    # tests/fixtures/bundle_v1_lidar: `jaxheading tune`'s bundle as the release before the
    # settings schema wrote it (schema_version 1)
    path = Path(__file__).parents[1] / "fixtures" / "bundle_v1_lidar"
    manifest = json.loads((path / "manifest.json").read_text())
    bundle = read_bundle(path)
    assert bundle.schema_version == 1 and bundle.estimator == manifest["estimator"]
    rt = HeadingRuntime.from_loaded(bundle)
    ranges, angles = tunnel_scan(yaw=0.2, noise=0.01, seed=3)
    out = rt.step_scan(ranges, angles)
    params = jh.LidarParams(**{k: tuple(v) if isinstance(v, list) else v
                               for k, v in manifest["estimator"].items()})
    assert out.valid and out.yaw_rate == pytest.approx(
        float(jh.lidar_heading(params, ranges, angles).yaw_rate), abs=1e-6)
    # and what the new export writes from the same params is the same manifest entry
    again = read_bundle(export_bundle(tmp_path / "again", params))
    assert again.estimator == bundle.estimator
