"""The export bundle: what the onboard runtime loads. NumPy and the standard library only.

A bundle is a directory::

    BUNDLE/
      manifest.json     schema_version, method, estimator settings, weights index, provenance
      cnn.npz           zero or more weight files (plain .npy arrays in a zip, never pickles)

`manifest.json` (schema_version 1) is one JSON object with exactly these keys:

    schema_version  int, 1
    method          "lidar" | "depth" | "contour" | "cnn"
    estimator       every setting of the method (ESTIMATOR_KEYS), e.g. for lidar
                    theta_geom (rad), centre/left/right_sector ([lo, hi] rad, CCW),
                    range_min/range_max (m), max_yaw_rate (rad/s), median_window (beams);
                    alpha = null means "the image width"; cnn adds `arch`, the network shape
    weights         {name: {"file": "NAME.npz", "sha256": hex digest of the file,
                            "arrays": {key: shape}}}; method cnn needs the set "cnn",
                    keyed as `jaxheading.cnn.weights_dict` (convs.0.kernel, ...)
    provenance      free-form dict; `created` (ISO 8601 UTC) and `jaxheading_version`
                    are required (tunnel, metrics, seeds, versions are customary)

Every failure is a `BundleError` (a ValueError) naming the file and key at fault: an
unknown schema version, a missing or unknown key, an unknown method, a wrong type or
value, a weight file whose sha256 differs from the manifest (a flipped byte), arrays
missing, extra or of the wrong shape (against the manifest, and for the CNN against
`estimator.arch`). `write_bundle` runs the same checks before it writes, writes into a
temporary sibling directory and renames it into place, so a reader never sees half a
bundle.
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import json
import math
import os
import re
import shutil
import tempfile
import uuid
import zipfile
from pathlib import Path

import numpy as np

from jaxheading.runtime import schema

__all__ = ["SCHEMA_VERSION", "METHODS", "ESTIMATOR_KEYS", "Bundle", "BundleError",
           "default_estimator", "cnn_weight_shapes", "check_estimator", "check_weights",
           "read_bundle", "write_bundle"]

SCHEMA_VERSION = 1
METHODS = schema.method_names()
CAMERA_METHODS = schema.camera_methods()
ESTIMATOR_KEYS = {name: m.keys for name, m in schema.METHODS.items()}
MANIFEST = "manifest.json"
_TOP_KEYS = ("schema_version", "method", "estimator", "weights", "provenance")
_PROVENANCE_REQUIRED = ("created", "jaxheading_version")
_SET_NAME = re.compile(r"^[A-Za-z0-9_-]+$")  # a weight set's name is its file's stem
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)  # fixed zip timestamps: the same arrays, the same sha256


class BundleError(ValueError):
    """A bundle that cannot be used; the message names the file and key at fault."""


# ------------------------------------------------------------------ settings
# The settings themselves (keys, types, defaults, constraints) are the schema's.


def default_estimator(method: str) -> dict:
    """The paper's settings for `method` as a fresh estimator dict."""
    return _spec(method, "default_estimator").defaults()


def _spec(method, where: str) -> schema.Method:
    try:
        return schema.method(method)
    except schema.SettingError as err:
        raise BundleError(f"{where}: {err}") from None


def check_estimator(method: str, estimator, where: str = "estimator") -> dict:
    """A complete, normalised copy of `estimator` for `method`, or a BundleError.

    `where` prefixes the message (the manifest's path when reading a bundle).
    """
    spec = _spec(method, where)
    try:
        return spec.check(estimator)
    except schema.SettingError as err:
        raise BundleError(f"{where}: {err}") from None


# ------------------------------------------------------------------ weights


def cnn_weight_shapes(arch: dict) -> dict[str, tuple]:
    """{key: shape} of `jaxheading.cnn.HeadingCNN(arch)`'s weights (HWIO kernels)."""
    k, widths = arch["kernel"], list(arch["widths"])
    chans = [1] + widths
    shapes = {}
    for i, (cin, cout) in enumerate(zip(chans[:-1], chans[1:], strict=True)):
        shapes[f"convs.{i}.kernel"] = (k, k, cin, cout)
        shapes[f"convs.{i}.bias"] = (cout,)
    flat = schema.feature_side(arch) ** 2 * widths[-1]
    shapes.update({"dense.kernel": (flat, arch["dense"]), "dense.bias": (arch["dense"],),
                   "head.kernel": (arch["dense"], 1), "head.bias": (1,)})
    return shapes


def _as_arrays(name, arrays, where: str) -> dict[str, np.ndarray]:
    if not isinstance(name, str) or not _SET_NAME.match(name):
        raise BundleError(f"{where}: weight set name {name!r} must be letters, digits, _ "
                          f"or - (it names the file NAME.npz)")
    if not isinstance(arrays, dict) or not arrays:
        raise BundleError(f"{where}: weights {name!r} must be a non-empty "
                          f"{{key: array}} dict, got {type(arrays).__name__}")
    out = {}
    for key, value in arrays.items():
        if not isinstance(key, str) or not key or "/" in key:
            raise BundleError(f"{where}: weights {name!r}: array key {key!r} must be a "
                              f"non-empty string without '/'")
        array = np.asarray(value)
        if array.dtype.hasobject or array.dtype.kind not in "biuf":
            raise BundleError(f"{where}: weights {name!r}: array {key} has dtype "
                              f"{array.dtype}; only numeric arrays are stored (never pickles)")
        out[key] = array
    return out


def check_weights(method: str, estimator: dict, weights: dict, where: str = "weights") -> None:
    """Raise BundleError unless `weights` ({name: {key: array}}) suits the method.

    The CNN needs the set "cnn" holding exactly `cnn_weight_shapes(estimator["arch"])`,
    as floats. Other sets (and any set for the other methods) are carried as they are.
    """
    if method != "cnn":
        return
    if "cnn" not in weights:
        raise BundleError(f"{where}: method cnn needs weights 'cnn' (the network's "
                          f"parameters), found {sorted(weights) or 'none'}")
    arrays, expected = weights["cnn"], cnn_weight_shapes(estimator["arch"])
    missing = sorted(expected.keys() - arrays.keys())
    extra = sorted(arrays.keys() - expected.keys())
    if missing or extra:
        raise BundleError(f"{where}: weights 'cnn' do not match estimator.arch: missing "
                          f"{missing}, unexpected {extra}")
    for key, shape in expected.items():
        array = arrays[key]
        if tuple(array.shape) != shape:
            raise BundleError(f"{where}: weights 'cnn': {key} has shape {tuple(array.shape)}, "
                              f"estimator.arch needs {shape}")
        if array.dtype.kind != "f":
            raise BundleError(f"{where}: weights 'cnn': {key} has dtype {array.dtype}, "
                              f"expected float")


def _write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """An uncompressed .npz (as np.savez) with fixed timestamps: reproducible bytes."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_STORED) as archive:
        for key, array in arrays.items():
            info = zipfile.ZipInfo(f"{key}.npy", date_time=_ZIP_DATE)
            with archive.open(info, "w", force_zip64=True) as handle:
                np.lib.format.write_array(handle, np.ascontiguousarray(array),
                                          allow_pickle=False)


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


# ------------------------------------------------------------------ the bundle


@dataclasses.dataclass(frozen=True)
class Bundle:
    """A loaded bundle. `weights` is {name: {key: array}}; `path` is None if not on disk."""

    method: str
    estimator: dict
    weights: dict
    provenance: dict
    schema_version: int = SCHEMA_VERSION
    path: Path | None = None


def _json_safe(value):
    """Provenance as strict JSON: NumPy scalars and arrays to Python, non-finite to null."""
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return _json_safe(value.tolist())
    if isinstance(value, np.generic):
        return _json_safe(value.item())
    if isinstance(value, float) and not math.isfinite(value):
        return None  # JSON has no NaN or inf
    if value is None or isinstance(value, (str, bool, int, float)):
        return value
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    raise BundleError(f"provenance: {type(value).__name__} value {value!r} is not JSON")


def _check_provenance(provenance, where: str) -> dict:
    if not isinstance(provenance, dict):
        raise BundleError(f"{where}: provenance must be an object, got "
                          f"{type(provenance).__name__}")
    for key in _PROVENANCE_REQUIRED:
        if key not in provenance:
            raise BundleError(f"{where}: missing key provenance.{key} (required: "
                              f"{', '.join(_PROVENANCE_REQUIRED)})")
        if not isinstance(provenance[key], str):
            raise BundleError(f"{where}: provenance.{key} must be a string, got "
                              f"{provenance[key]!r}")
    return provenance


_NUMBER_LIST = re.compile(r"\[\s+([-+\d.eE,\s]+?)\s+\]")


def _dumps(manifest: dict) -> str:
    """Indented strict JSON with lists of numbers (shapes, sectors) kept on one line."""
    text = json.dumps(manifest, indent=1, allow_nan=False)
    return _NUMBER_LIST.sub(lambda m: "[" + ", ".join(
        v.strip() for v in m.group(1).split(",")) + "]", text) + "\n"


def _jaxheading_version() -> str:
    import jaxheading  # the package __init__ is lazy: no JAX

    return jaxheading.__version__


def _replaceable(path: Path) -> bool:
    """An existing directory we may overwrite: empty, or an earlier bundle."""
    return path.is_dir() and (not any(path.iterdir()) or (path / MANIFEST).is_file())


def write_bundle(path, method: str, estimator: dict, weights: dict | None = None,
                 provenance: dict | None = None) -> Path:
    """Check, then write a bundle directory atomically; returns its path.

    Args:
      path: the bundle directory; an existing bundle (or empty directory) is replaced,
        anything else there is refused.
      method: lidar, depth, contour or cnn.
      estimator: every setting of the method (`ESTIMATOR_KEYS[method]`), e.g.
        `default_estimator(method)` with changes.
      weights: {name: {key: array}}, written as NAME.npz; method cnn needs "cnn".
      provenance: free-form JSON-able dict; `created` (now, UTC) and `jaxheading_version`
        are filled in when absent.
    """
    path = Path(path)
    where = f"bundle {path}"
    estimator = check_estimator(method, estimator, where)
    weights = {name: _as_arrays(name, arrays, where) for name, arrays in (weights or {}).items()}
    check_weights(method, estimator, weights, where)
    now = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    provenance = {"created": now, "jaxheading_version": _jaxheading_version(),
                  **_json_safe(dict(provenance or {}))}
    _check_provenance(provenance, where)
    if path.exists() and not _replaceable(path):
        raise BundleError(f"{where}: exists and is not a bundle; not overwriting it")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.tmp-", dir=path.parent))
    try:
        index = {}
        for name, arrays in weights.items():
            file = tmp / f"{name}.npz"
            _write_npz(file, arrays)
            index[name] = {"file": file.name, "sha256": _sha256(file),
                           "arrays": {k: list(a.shape) for k, a in arrays.items()}}
        manifest = {"schema_version": SCHEMA_VERSION, "method": method,
                    "estimator": estimator, "weights": index, "provenance": provenance}
        (tmp / MANIFEST).write_text(_dumps(manifest))
        _move_into_place(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return path


def _move_into_place(tmp: Path, path: Path) -> None:
    """Rename `tmp` to `path`; an old bundle there is renamed aside first, then removed."""
    if not path.exists():
        os.replace(tmp, path)
        return
    old = path.with_name(f".{path.name}.old-{uuid.uuid4().hex[:8]}")
    os.replace(path, old)  # rename cannot replace a non-empty directory: move it aside
    os.replace(tmp, path)
    shutil.rmtree(old, ignore_errors=True)


def _read_manifest(path: Path) -> dict:
    file = path / MANIFEST
    if not file.is_file():
        raise BundleError(f"{path}: no {MANIFEST}; not a bundle")
    try:
        manifest = json.loads(file.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise BundleError(f"{file}: not valid JSON ({err})") from None
    if not isinstance(manifest, dict):
        raise BundleError(f"{file}: must be a JSON object, got {type(manifest).__name__}")
    return manifest


def _check_schema_version(manifest: dict, where: str) -> int:
    if "schema_version" not in manifest:
        raise BundleError(f"{where}: missing key schema_version")
    version = manifest["schema_version"]
    if isinstance(version, bool) or not isinstance(version, int):
        raise BundleError(f"{where}: schema_version must be an integer, got {version!r}")
    if version != SCHEMA_VERSION:
        newer = " (written by a newer jaxheading: upgrade)" if version > SCHEMA_VERSION else ""
        raise BundleError(f"{where}: unknown schema_version {version}; this jaxheading "
                          f"reads schema_version {SCHEMA_VERSION}{newer}")
    return version


def _load_weight_set(path: Path, name: str, entry, where: str) -> dict[str, np.ndarray]:
    """Check one weights entry of the manifest against its file; return its arrays."""
    if not (isinstance(entry, dict) and set(entry) == {"file", "sha256", "arrays"}):
        raise BundleError(f"{where}: weights.{name} must be an object with keys file, "
                          f"sha256, arrays; got {entry!r}"[:300])
    file_name, digest, shapes = entry["file"], entry["sha256"], entry["arrays"]
    if not (isinstance(file_name, str) and file_name == Path(file_name).name
            and file_name.endswith(".npz")):
        raise BundleError(f"{where}: weights.{name}.file must be a .npz file name inside "
                          f"the bundle, got {file_name!r}")
    if not (isinstance(shapes, dict) and all(
            isinstance(s, list) and all(isinstance(n, int) and n >= 0 for n in s)
            for s in shapes.values())):
        raise BundleError(f"{where}: weights.{name}.arrays must map each key to a shape "
                          f"(a list of integers)")
    file = path / file_name
    if not file.is_file():
        raise BundleError(f"{file}: missing (listed as weights.{name}.file in {MANIFEST})")
    actual = _sha256(file)
    if actual != digest:
        raise BundleError(f"{file}: sha256 mismatch, the file is corrupt or was changed "
                          f"after export (manifest weights.{name}.sha256 {str(digest)[:16]}..., "
                          f"file {actual[:16]}...)")
    try:
        with np.load(file, allow_pickle=False) as data:
            arrays = {key: data[key] for key in data.files}
    except ValueError as err:  # object arrays: np.load refuses to unpickle them
        raise BundleError(f"{file}: cannot load without pickle ({err})") from None
    except (OSError, zipfile.BadZipFile, EOFError) as err:
        raise BundleError(f"{file}: not a readable .npz ({err})") from None
    missing = sorted(shapes.keys() - arrays.keys())
    extra = sorted(arrays.keys() - shapes.keys())
    if missing or extra:
        raise BundleError(f"{file}: arrays do not match weights.{name}.arrays in {MANIFEST}:"
                          f" missing {missing}, unlisted {extra}")
    for key, shape in shapes.items():
        if list(arrays[key].shape) != shape:
            raise BundleError(f"{file}: array {key} has shape {tuple(arrays[key].shape)}, "
                              f"weights.{name}.arrays in {MANIFEST} says {tuple(shape)}")
    return arrays


def read_bundle(path) -> Bundle:
    """Load and check a bundle directory (or its manifest.json); raises BundleError."""
    path = Path(path)
    if path.name == MANIFEST and path.is_file():
        path = path.parent
    if not path.exists():
        raise BundleError(f"{path}: no such bundle directory")
    if not path.is_dir():
        raise BundleError(f"{path}: not a directory; a bundle is a directory holding "
                          f"{MANIFEST}")
    manifest = _read_manifest(path)
    where = str(path / MANIFEST)
    version = _check_schema_version(manifest, where)
    for key in _TOP_KEYS:
        if key not in manifest:
            raise BundleError(f"{where}: missing key {key}")
    unknown = sorted(set(manifest) - set(_TOP_KEYS))
    if unknown:
        raise BundleError(f"{where}: unknown key {unknown[0]} (schema_version {version} has "
                          f"{', '.join(_TOP_KEYS)})")
    method = _spec(manifest["method"], where).name
    estimator = check_estimator(method, manifest["estimator"], where)
    provenance = _check_provenance(manifest["provenance"], where)
    index = manifest["weights"]
    if not isinstance(index, dict):
        raise BundleError(f"{where}: weights must be an object, got {type(index).__name__}")
    weights = {}
    for name, entry in index.items():
        if not _SET_NAME.match(name):
            raise BundleError(f"{where}: weight set name {name!r} must be letters, digits, "
                              f"_ or -")
        weights[name] = _load_weight_set(path, name, entry, where)
    check_weights(method, estimator, weights, where)
    return Bundle(method=method, estimator=estimator, weights=weights, provenance=provenance,
                  schema_version=version, path=path)
