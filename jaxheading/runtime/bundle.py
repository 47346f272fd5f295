"""The export bundle: what the onboard runtime loads. NumPy and the standard library only.

A bundle is a directory::

    BUNDLE/
      manifest.json     schema_version, method, estimator settings, weights index, provenance
      cnn.npz           zero or more weight files (plain .npy arrays in a zip, never pickles)
      cnn.<16 hex>.npz  after a replace (below): the new version's or the previous one's

`manifest.json` (schema_version 1) is one JSON object with exactly these keys:

    schema_version  int, 1
    method          "lidar" | "depth" | "contour" | "cnn"
    estimator       every setting of the method (ESTIMATOR_KEYS), e.g. for lidar
                    theta_geom (rad), centre/left/right_sector ([lo, hi] rad, CCW),
                    range_min/range_max (m), max_yaw_rate (rad/s), median_window (beams);
                    alpha = null means "the image width"; cnn adds `arch`, the network shape
    weights         {name: {"file": "NAME.npz" (or NAME.<16 hex>.npz), "sha256": hex digest,
                            "arrays": {key: shape}}}; method cnn needs the set "cnn",
                    keyed as `jaxheading.cnn.weights_dict` (convs.0.kernel, ...)
    provenance      free-form dict; `created` (ISO 8601 UTC) and `jaxheading_version`
                    are required (tunnel, metrics, seeds, versions are customary)

Every failure is a `BundleError` (a ValueError) naming the file and key at fault: an
unknown schema version, a missing or unknown key, an unknown method, a wrong type or
value, a weight file whose sha256 differs from the manifest (a flipped byte), arrays
missing, extra or of the wrong shape (against the manifest, and for the CNN against
`estimator.arch`), CNN weights that are not finite real floats. A file that cannot be
read (permissions, I/O) is a BundleError too.

Replacing a bundle. The manifest is the pointer to a version: `write_bundle` onto an
existing bundle writes the new weight files under names the current manifest does not use
(`NAME.npz`, or `NAME.<16 hex of its sha256>.npz` while the current manifest names
`NAME.npz`), then renames a new manifest.json over the old one (`os.replace`, the one
atomic step), then deletes the weight files that neither the new nor the previous manifest
names (a reader that opened the previous manifest just before may still be reading them)
and any temporary `.*.tmp-*` file a killed writer left. So a reader sees the old version or
the new one, whole, and a writer killed at any point leaves the old bundle or the new one.
A read that fails while the manifest changed under it (a reader slower than two replaces)
starts again, up to `_READ_ATTEMPTS` times. Files are fsynced before the rename; writers of
one bundle take turns (`flock` on the directory). A new bundle is written into a temporary
sibling directory and renamed into place. Directories are made 0755 and files 0644, less
the umask. The layout and schema_version 1 are those of every earlier release: old
bundles load, and an older reader loads new ones.

Hostile input. `read_bundle` opens only plain names inside the bundle directory, never
through a symlink (the directory itself may be reached through one), and only regular
files. Before anything is parsed it checks sizes: manifest.json at most
`MAX_MANIFEST_BYTES` and nested at most `MAX_DEPTH` deep (strict JSON: no NaN, no
duplicate keys); at most `MAX_ARRAYS` arrays, each at most `MAX_ARRAY_BYTES` and all the
weight files together at most `MAX_BUNDLE_BYTES`. Weight files are plain uncompressed zips
(`np.savez`): from the zip's directory every member must be `KEY.npy` for a listed key, no
larger than its listed shape allows, and each .npy header must give the listed shape and a
numeric dtype before its data are read.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import hashlib
import io
import json
import math
import os
import re
import shutil
import stat
import struct
import uuid
import zipfile
import zlib
from pathlib import Path

import numpy as np

from jaxheading.runtime import jsonio, schema

try:
    import fcntl  # serialises writers of one bundle; POSIX only
except ImportError:  # pragma: no cover
    fcntl = None

__all__ = ["SCHEMA_VERSION", "METHODS", "ESTIMATOR_KEYS", "Bundle", "BundleError",
           "default_estimator", "cnn_weight_shapes", "check_estimator", "check_weights",
           "read_bundle", "read_npz", "write_bundle", "bundle_target_problem",
           "MAX_MANIFEST_BYTES", "MAX_DEPTH",
           "MAX_ARRAYS", "MAX_ARRAY_BYTES", "MAX_BUNDLE_BYTES"]

SCHEMA_VERSION = 1
METHODS = schema.method_names()
CAMERA_METHODS = schema.camera_methods()
ESTIMATOR_KEYS = {name: m.keys for name, m in schema.METHODS.items()}
MANIFEST = "manifest.json"
_TOP_KEYS = ("schema_version", "method", "estimator", "weights", "provenance")
_PROVENANCE_REQUIRED = ("created", "jaxheading_version")
_SET_NAME = re.compile(r"[A-Za-z0-9_-]+")  # a weight set's name is its file's stem
_FILE_NAME = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9_.-]*\.npz")  # a plain name, not hidden
_TEMP_NAME = re.compile(r"\..+\.tmp-[0-9a-f]{8}")  # a writer's temporary file
_SHA256 = re.compile(r"[0-9a-f]{64}")
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)  # fixed zip timestamps: the same arrays, the same sha256

# Limits on what read_bundle accepts (write_bundle refuses to write more):
MAX_MANIFEST_BYTES = 1 << 20  # manifest.json's size, checked before it is parsed
MAX_DEPTH = jsonio.MAX_DEPTH  # nesting of lists and objects (provenance is free-form)
MAX_ARRAYS = 1024  # arrays in all the weight sets together
MAX_ARRAY_BYTES = 1 << 28  # one array's data (256 MiB; the paper's CNN is 30 MB in all)
MAX_BUNDLE_BYTES = 1 << 30  # all the weight files together (1 GiB)
_MAX_KEY = 200  # characters of an array key
_MAX_DIMS = 32  # dimensions of an array
_MAX_ITEMSIZE = 16  # the widest numeric dtype: bounds a member before its header is read
_NPY_HEADER_MAX = 4096  # bytes of an .npy header (numpy writes 128)
_MEMBER_SLACK = _NPY_HEADER_MAX + 1024  # an array's .npy header and zip records
_ZIP_DIRECTORY_MAX = MAX_ARRAYS * 512  # bytes of one weight file's zip directory
_ZIP_END = struct.Struct("<4s4H2LH")  # the zip's end-of-directory record, without comment
_READ_ATTEMPTS = 3  # reads of a bundle that a writer replaced meanwhile


class BundleError(ValueError):
    """A bundle that cannot be used; the message names the file and key at fault."""


# ------------------------------------------------------------------ settings
# The settings themselves (keys, types, defaults, constraints) are the schema's.


def default_estimator(method: str) -> dict:
    """The paper's settings for `method` as a fresh estimator dict."""
    return _spec(method, "default_estimator").defaults()


def _spec(method, where: str) -> schema.Method:
    if not isinstance(method, str):
        raise BundleError(f"{where}: method must be a string, got {type(method).__name__}")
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
    except _WRONG_TYPE:  # a schema check that assumed a type: find the setting
        for setting in spec.all_settings:
            try:
                setting.check(estimator[setting.name])
            except _WRONG_TYPE:
                raise BundleError(f"{where}: estimator.{setting.name} has the wrong type or "
                                  f"size, got {estimator[setting.name]!r}"[:300]) from None
            except schema.SettingError:
                pass
        raise BundleError(f"{where}: estimator has a value of the wrong type") from None


_WRONG_TYPE = (TypeError, KeyError, IndexError, AttributeError, OverflowError)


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


def _key_problem(key) -> str | None:
    """What is wrong with an array key (it names the zip member KEY.npy), or None."""
    if not isinstance(key, str) or not 0 < len(key) <= _MAX_KEY:
        return f"must be a string of 1 to {_MAX_KEY} characters"
    if "/" in key or "\\" in key or any(ord(c) < 32 for c in key):
        return "must not hold '/', '\\' or control characters"
    return None


def _as_arrays(name, arrays, where: str) -> dict[str, np.ndarray]:
    if not isinstance(name, str) or not _SET_NAME.fullmatch(name):
        raise BundleError(f"{where}: weight set name {name!r} must be letters, digits, _ "
                          f"or - (it names the file NAME.npz)")
    if not isinstance(arrays, dict) or not arrays:
        raise BundleError(f"{where}: weights {name!r} must be a non-empty "
                          f"{{key: array}} dict, got {type(arrays).__name__}")
    out = {}
    for key, value in arrays.items():
        problem = _key_problem(key)
        if problem:
            raise BundleError(f"{where}: weights {name!r}: array key {key!r} {problem}")
        # a read-only copy: the weights checked are the weights used, whatever the
        # caller's arrays do afterwards
        array = np.array(value)
        array.setflags(write=False)
        if array.dtype.hasobject or array.dtype.kind not in "biuf":
            raise BundleError(f"{where}: weights {name!r}: array {key} has dtype "
                              f"{array.dtype}; only numeric arrays are stored (never pickles)")
        if array.nbytes > MAX_ARRAY_BYTES or array.ndim > _MAX_DIMS:
            raise BundleError(f"{where}: weights {name!r}: array {key} is {array.nbytes} "
                              f"bytes in {array.ndim} dimensions; the limits are "
                              f"MAX_ARRAY_BYTES ({MAX_ARRAY_BYTES}) and {_MAX_DIMS}")
        out[key] = array
    return out


def _check_totals(weights: dict, where: str) -> None:
    """The writer's side of MAX_ARRAYS and MAX_BUNDLE_BYTES (with room for headers)."""
    arrays = [a for set_ in weights.values() for a in set_.values()]
    size = sum(a.nbytes + _MEMBER_SLACK for a in arrays)
    if len(arrays) > MAX_ARRAYS or size > MAX_BUNDLE_BYTES:
        raise BundleError(f"{where}: {len(arrays)} arrays, about {size} bytes; the limits "
                          f"are MAX_ARRAYS ({MAX_ARRAYS}) and MAX_BUNDLE_BYTES "
                          f"({MAX_BUNDLE_BYTES})")


def check_weights(method: str, estimator: dict, weights: dict, where: str = "weights") -> None:
    """Raise BundleError unless `weights` ({name: {key: array}}) suits the method.

    The CNN needs the set "cnn" holding exactly `cnn_weight_shapes(estimator["arch"])`,
    as finite floats. Other sets (and any set for the other methods) are carried as they are.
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
            raise BundleError(f"{where}: weights 'cnn': {key} has dtype {array.dtype}, not "
                              f"real floating point")
        with np.errstate(over="ignore"):  # the network runs in float32: 1e300 is inf
            finite = np.isfinite(array.astype(np.float32)).all()
        if not finite:
            raise BundleError(f"{where}: weights 'cnn': {key} holds NaN or inf (in float32); "
                              f"the weights are not finite")


def _write_npz(handle, arrays: dict[str, np.ndarray]) -> None:
    """An uncompressed .npz (as np.savez) with fixed timestamps: reproducible bytes."""
    with zipfile.ZipFile(handle, "w", compression=zipfile.ZIP_STORED) as archive:
        for key, array in arrays.items():
            info = zipfile.ZipInfo(f"{key}.npy", date_time=_ZIP_DATE)
            with archive.open(info, "w", force_zip64=True) as member:
                np.lib.format.write_array(member, np.ascontiguousarray(array),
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


def _json_safe(provenance, where: str) -> dict:
    """Provenance as strict JSON (`jsonio.plain`: NumPy to Python, non-finite to null),
    nested at most as deep as the reader reads it inside the manifest."""
    try:
        return jsonio.plain(provenance, MAX_DEPTH - 1)
    except (TypeError, ValueError) as err:
        if "nested" in str(err):
            raise BundleError(f"{where}: provenance is nested deeper than MAX_DEPTH "
                              f"({MAX_DEPTH}) in the manifest, or contains itself") from None
        raise BundleError(f"{where}: provenance: {err}"[:300]) from None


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
    try:  # the time a bundle was made is part of what a reader may trust
        created = datetime.datetime.fromisoformat(provenance["created"])
    except ValueError:
        created = None
    if created is None or created.tzinfo is None:
        raise BundleError(f"{where}: provenance.created must be an ISO 8601 time with its "
                          f"UTC offset (as 2026-12-22T16:00:00+00:00), got "
                          f"{provenance['created'][:80]!r}")
    return provenance


def _dumps(manifest: dict) -> str:
    """Indented strict JSON with lists of numbers (shapes, sectors) kept on one line; the
    text of every string is json.dumps' own (never rewritten)."""
    def dump(value, pad: str) -> str:
        inner = pad + " "
        if isinstance(value, dict) and value:
            items = (f"{json.dumps(k)}: {dump(v, inner)}" for k, v in value.items())
            return "{\n" + inner + (",\n" + inner).join(items) + "\n" + pad + "}"
        numbers = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value) \
            if isinstance(value, list) else True
        if isinstance(value, list) and not numbers:
            return "[\n" + inner + (",\n" + inner).join(dump(v, inner) for v in value) + \
                "\n" + pad + "]"
        return json.dumps(value, allow_nan=False)  # a number list: "[1, 2]"

    return dump(manifest, "") + "\n"


def _jaxheading_version() -> str:
    import jaxheading  # the package __init__ is lazy: no JAX

    return jaxheading.__version__


def _replaceable(path: Path) -> bool:
    """An existing directory we may overwrite: empty, or an earlier bundle."""
    return path.is_dir() and (not any(path.iterdir()) or (path / MANIFEST).is_file())


def bundle_target_problem(path) -> str | None:
    """Why `write_bundle` would refuse to write at `path`, or None: something is there that
    is neither an empty folder nor an earlier bundle. A command that ends by writing a
    bundle asks this first, so it refuses before its work, not after."""
    path = Path(path)
    if path.exists() and not _replaceable(path):
        return f"bundle {path}: exists and is not a bundle; not overwriting it"
    return None


def write_bundle(path, method: str, estimator: dict, weights: dict | None = None,
                 provenance: dict | None = None) -> Path:
    """Check, then write a bundle directory atomically; returns its path.

    Args:
      path: the bundle directory; an existing bundle (or empty directory) is replaced
        (see the module docstring: a concurrent reader sees the old or the new one),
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
    if not isinstance(weights or {}, dict):
        raise BundleError(f"{where}: weights must be a {{name: {{key: array}}}} dict, got "
                          f"{type(weights).__name__}")
    if not isinstance(provenance or {}, dict):
        raise BundleError(f"{where}: provenance must be a dict, got "
                          f"{type(provenance).__name__}")
    weights = {name: _as_arrays(name, arrays, where) for name, arrays in (weights or {}).items()}
    check_weights(method, estimator, weights, where)
    _check_totals(weights, where)
    now = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    provenance = {"created": now, "jaxheading_version": _jaxheading_version(),
                  **_json_safe(dict(provenance or {}), where)}
    _check_provenance(provenance, where)
    manifest = {"schema_version": SCHEMA_VERSION, "method": method, "estimator": estimator,
                "weights": {}, "provenance": provenance}
    longest = {name: {"file": f"{name}.{'0' * 16}.npz", "sha256": "0" * 64,
                      "arrays": {k: list(a.shape) for k, a in arrays.items()}}
               for name, arrays in weights.items()}
    size = len(_dumps({**manifest, "weights": longest}).encode())
    if size > MAX_MANIFEST_BYTES or not jsonio.depth_ok(manifest, MAX_DEPTH):
        raise BundleError(f"{where}: the manifest would be {size} bytes or nested deeper "
                          f"than MAX_DEPTH ({MAX_DEPTH}); at most MAX_MANIFEST_BYTES "
                          f"({MAX_MANIFEST_BYTES}) are read")
    problem = bundle_target_problem(path)
    if problem:
        raise BundleError(problem)
    try:
        if path.is_dir():
            _write_version(path, manifest, weights)
            return path
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex[:8]}")
        os.mkdir(tmp, 0o755)  # less the umask
        try:
            _write_version(tmp, manifest, weights)
            os.replace(tmp, path)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        _sync_directory(path.parent)
    except OSError as err:  # a parent that is a file, no permission, a full disk
        what = err.strerror or err
        at = f" ({err.filename})" if err.filename and str(err.filename) != str(path) else ""
        raise BundleError(f"{where}: cannot write: {what}{at}") from None
    return path


def _write_version(folder: Path, manifest: dict, weights: dict) -> None:
    """Write `weights`, then `manifest` over the current one, into `folder`; prune."""
    with _locked(folder) as folder_fd:
        in_use = _files_named(folder)  # by the current manifest: a reader may be reading
        index = {}
        for name, arrays in weights.items():
            tmp = _temp_path(folder, name)
            _write_new(tmp, lambda handle, arrays=arrays: _write_npz(handle, arrays))
            digest = _sha256(tmp)
            file = f"{name}.npz" if f"{name}.npz" not in in_use else f"{name}.{digest[:16]}.npz"
            os.replace(tmp, folder / file)
            index[name] = {"file": file, "sha256": digest,
                           "arrays": {k: list(a.shape) for k, a in arrays.items()}}
        text = _dumps({**manifest, "weights": index}).encode()
        tmp = _temp_path(folder, MANIFEST)
        _write_new(tmp, lambda handle: handle.write(text))
        os.replace(tmp, folder / MANIFEST)  # the switch from the old version to the new
        os.fsync(folder_fd)
        keep = in_use | {entry["file"] for entry in index.values()}
        for entry in os.scandir(folder):
            stale = _FILE_NAME.fullmatch(entry.name) or _TEMP_NAME.fullmatch(entry.name)
            if stale and entry.name not in keep and not entry.is_dir(follow_symlinks=False):
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(entry.path)


def _temp_path(folder: Path, name: str) -> Path:
    return folder / f".{name}.tmp-{uuid.uuid4().hex[:8]}"


def _write_new(file: Path, write) -> None:
    """Create `file` (0644 less the umask), fill it with `write(handle)`, fsync it."""
    fd = os.open(file, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    try:
        with os.fdopen(fd, "wb") as handle:
            write(handle)
            handle.flush()
            os.fsync(handle.fileno())
    except BaseException:
        file.unlink(missing_ok=True)
        raise


@contextlib.contextmanager
def _locked(folder: Path):
    """`folder` opened (for fsync) and locked against other writers where flock exists."""
    fd = os.open(folder, os.O_RDONLY)
    try:
        if fcntl is not None:
            with contextlib.suppress(OSError):  # a filesystem without flock: unlocked
                fcntl.flock(fd, fcntl.LOCK_EX)
        yield fd
    finally:
        os.close(fd)  # releases the lock


def _sync_directory(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _files_named(folder: Path) -> set[str]:
    """The weight files the manifest in `folder` names; none if it has no readable one."""
    try:
        manifest = _parse_manifest(_read_file(folder / MANIFEST, "", MAX_MANIFEST_BYTES, ""), "")
    except BundleError:
        return set()
    index = manifest.get("weights")
    entries = index.values() if isinstance(index, dict) else ()
    return {e["file"] for e in entries if isinstance(e, dict) and isinstance(e.get("file"), str)}


# ------------------------------------------------------------------ reading


def _read_file(file: Path, missing: str, limit: int, limit_name: str) -> bytes:
    """The bytes of `file`: a regular file, not a symlink, of at most `limit` bytes."""
    try:
        if not stat.S_ISREG(os.lstat(file).st_mode):  # refused before it is opened
            kind = "is a symlink" if file.is_symlink() else "not a regular file"
            raise BundleError(f"{file}: {kind}; a bundle holds only regular files")
        # A writer may rename another file into place meanwhile: from here on only what
        # was opened counts (O_NOFOLLOW refuses a symlink, O_NONBLOCK will not wait on a
        # fifo, fstat sizes the file that is read).
        nofollow = getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0)
        with os.fdopen(os.open(file, os.O_RDONLY | nofollow), "rb") as handle:
            info = os.fstat(handle.fileno())
            if not stat.S_ISREG(info.st_mode):
                raise BundleError(f"{file}: not a regular file")
            if info.st_size > limit:
                raise BundleError(f"{file}: {info.st_size} bytes, more than {limit_name} "
                                  f"({limit})")
            data = handle.read(info.st_size + 1)  # not `limit`: read() allocates it
    except FileNotFoundError:
        raise BundleError(missing) from None
    except OSError as err:
        raise BundleError(f"{file}: cannot read ({err.strerror or err})") from None
    if len(data) > info.st_size:
        raise BundleError(f"{file}: changed while it was read")
    return data


def _parse_manifest(raw: bytes, where: str) -> dict:
    """The manifest as a dict: UTF-8, strict JSON, no duplicate keys, MAX_DEPTH deep."""
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as err:
        raise BundleError(f"{where}: not UTF-8 ({err.reason} at byte {err.start})") from None
    try:
        manifest = jsonio.loads(text, MAX_DEPTH)
    except ValueError as err:  # bad JSON, a big integer, a duplicate key, NaN, too deep
        what = f"{err} (MAX_DEPTH)" if "nested" in str(err) else f"not valid JSON ({err})"
        raise BundleError(f"{where}: {what}"[:300]) from None
    if not isinstance(manifest, dict):
        raise BundleError(f"{where}: must be a JSON object, got {type(manifest).__name__}")
    return manifest


def _check_schema_version(manifest: dict, where: str) -> int:
    if "schema_version" not in manifest:
        raise BundleError(f"{where}: missing key schema_version")
    version = manifest["schema_version"]
    if isinstance(version, bool) or not isinstance(version, int):
        raise BundleError(f"{where}: schema_version must be an integer, got {version!r}"[:300])
    if version != SCHEMA_VERSION:
        newer = " (written by a newer jaxheading: upgrade)" if version > SCHEMA_VERSION else ""
        raise BundleError(f"{where}: unknown schema_version {version}; this jaxheading "
                          f"reads schema_version {SCHEMA_VERSION}{newer}")
    return version


def _check_entry(name, entry, where: str) -> tuple[str, str, dict[str, tuple]]:
    """(file, sha256, {key: shape}) of the manifest's weights.NAME, checked; no file read."""
    if not _SET_NAME.fullmatch(name):
        raise BundleError(f"{where}: weight set name {name!r} must be letters, digits, "
                          f"_ or -"[:300])
    if not (isinstance(entry, dict) and set(entry) == {"file", "sha256", "arrays"}):
        raise BundleError(f"{where}: weights.{name} must be an object with keys file, "
                          f"sha256, arrays; got {entry!r}"[:300])
    file_name, digest, shapes = entry["file"], entry["sha256"], entry["arrays"]
    if not (isinstance(file_name, str) and _FILE_NAME.fullmatch(file_name)):
        raise BundleError(f"{where}: weights.{name}.file must be a .npz file name inside "
                          f"the bundle (letters, digits, _ - .), got {file_name!r}"[:300])
    if not (isinstance(digest, str) and _SHA256.fullmatch(digest)):
        raise BundleError(f"{where}: weights.{name}.sha256 must be 64 lowercase hex digits, "
                          f"got {digest!r}"[:300])
    if not isinstance(shapes, dict):
        raise BundleError(f"{where}: weights.{name}.arrays must be an object {{key: shape}}, "
                          f"got {type(shapes).__name__}")
    if not shapes:  # as `write_bundle` refuses an empty set
        raise BundleError(f"{where}: weights.{name}.arrays must be a non-empty object "
                          f"{{key: shape}}, got {{}}")
    for key, shape in shapes.items():
        problem = _key_problem(key)
        if problem:
            raise BundleError(f"{where}: weights.{name}.arrays: key {key!r} {problem}"[:300])
        if not (isinstance(shape, list) and len(shape) <= _MAX_DIMS and all(
                type(n) is int and 0 <= n <= MAX_ARRAY_BYTES for n in shape)):
            raise BundleError(f"{where}: weights.{name}.arrays.{key} must be a shape: a list "
                              f"of at most {_MAX_DIMS} integers in [0, MAX_ARRAY_BYTES], got "
                              f"{shape!r}"[:300])
        if math.prod(shape) > MAX_ARRAY_BYTES:
            raise BundleError(f"{where}: weights.{name}.arrays.{key}: shape {shape} has more "
                              f"than MAX_ARRAY_BYTES ({MAX_ARRAY_BYTES}) elements"[:300])
    return file_name, digest, {key: tuple(shape) for key, shape in shapes.items()}


def _check_zip_end(file: Path, data: bytes) -> None:
    """Refuse a zip whose end record is not plainly at its end, or whose directory is big.

    zipfile reads the whole directory (the size this record gives) into ZipInfo objects;
    this bounds it before zipfile sees the file. np.savez writes no comment and no zip64
    end record (only archives over 4 GiB or 65535 members need one).
    """
    if len(data) < _ZIP_END.size:
        raise BundleError(f"{file}: not a zip file ({len(data)} bytes)")
    signature, *_, directory_size, _, comment = _ZIP_END.unpack_from(data, len(data) - 22)
    if signature != b"PK\x05\x06" or comment:
        raise BundleError(f"{file}: not a zip file ending in its end record (truncated?)")
    if data[-42:-22].startswith(b"PK\x06\x07"):
        raise BundleError(f"{file}: a zip64 archive; weight files are plain zips (np.savez)")
    if directory_size > _ZIP_DIRECTORY_MAX:
        raise BundleError(f"{file}: zip directory of {directory_size} bytes, more than "
                          f"{_ZIP_DIRECTORY_MAX} ({MAX_ARRAYS} arrays)")


def _check_members(file: Path, archive: zipfile.ZipFile, name: str,
                   shapes: dict[str, tuple]) -> dict[str, zipfile.ZipInfo]:
    """{key: ZipInfo}: from the zip directory alone, every member KEY.npy of a listed key,
    stored (not compressed), no larger than its listed shape allows."""
    infos = archive.infolist()
    names = [info.filename for info in infos]
    if len(set(names)) != len(names):
        twice = next(n for n in names if names.count(n) > 1)
        raise BundleError(f"{file}: zip member {twice!r} appears twice"[:300])
    expected = {f"{key}.npy": key for key in shapes}
    missing = sorted(expected[n] for n in expected.keys() - set(names))
    unlisted = sorted(set(names) - expected.keys())
    if missing or unlisted:
        raise BundleError(f"{file}: arrays do not match weights.{name}.arrays in {MANIFEST}:"
                          f" missing {missing}, unlisted {unlisted}"[:300])
    for info in infos:
        key = expected[info.filename]
        limit = min(math.prod(shapes[key]) * _MAX_ITEMSIZE, MAX_ARRAY_BYTES) + _NPY_HEADER_MAX
        if info.compress_type != zipfile.ZIP_STORED or info.flag_bits & 0x1:
            raise BundleError(f"{file}: array {key} is compressed or encrypted; weight files "
                              f"store arrays plainly (np.savez, not np.savez_compressed)")
        if info.file_size > limit or info.compress_size != info.file_size:
            raise BundleError(f"{file}: array {key} is {info.file_size} bytes in the zip; "
                              f"shape {shapes[key]} needs at most {limit}")
    return {expected[info.filename]: info for info in infos}


def _npy_header(member, key: str) -> tuple[tuple, bool, np.dtype]:
    """(shape, Fortran order, dtype) from the .npy header at the start of `member`, before
    any of its data: BundleError unless it is a 1.0 or 2.0 header of a numeric dtype (never
    a pickle). The message names the array; the caller names the file."""
    fmt = np.lib.format
    version = fmt.read_magic(member)  # numpy's ValueError for a bad magic or header
    if version not in ((1, 0), (2, 0)):
        raise BundleError(f"array {key}: .npy format {version} (reads 1.0, 2.0)")
    read_header = fmt.read_array_header_1_0 if version == (1, 0) else \
        fmt.read_array_header_2_0
    shape, fortran, dtype = read_header(member, max_header_size=_NPY_HEADER_MAX)
    if dtype.hasobject:
        raise BundleError(f"cannot load without pickle (array {key} holds Python objects); "
                          f"only numeric arrays are read")
    if dtype.kind not in "biuf":
        raise BundleError(f"array {key} has dtype {dtype}; only numeric arrays (bools, "
                          f"integers, real floats) are read"[:300])
    return shape, fortran, dtype


def _npy_data(member, key: str, shape: tuple, fortran: bool, dtype: np.dtype) -> np.ndarray:
    """The array whose header `_npy_header` read from `member`."""
    size = math.prod(shape) * dtype.itemsize
    data = member.read(size)
    if len(data) != size:
        raise BundleError(f"array {key} is truncated: {len(data)} of {size} bytes")
    array = np.frombuffer(data, dtype=dtype, count=math.prod(shape))
    return array.reshape(shape, order="F" if fortran else "C").copy()


def _read_array(file: Path, archive: zipfile.ZipFile, info: zipfile.ZipInfo, key: str,
                shape: tuple, where: str) -> np.ndarray:
    """One member's array; its .npy header is checked against `shape` before the data."""
    with archive.open(info) as member:
        try:
            header_shape, fortran, dtype = _npy_header(member, key)
        except BundleError as err:
            raise BundleError(f"{file}: {err}") from None
        if header_shape != shape:
            raise BundleError(f"{file}: array {key} has shape {header_shape}, {where} "
                              f"says {shape}"[:300])
        size = math.prod(shape) * dtype.itemsize
        if info.file_size != member.tell() + size:
            raise BundleError(f"{file}: array {key} is {info.file_size} bytes in the zip; its "
                              f"header and data take {member.tell() + size}")
        return _npy_data(member, key, shape, fortran, dtype)


def read_npz(path, max_elements: dict[str, int] | None = None) -> dict[str, np.ndarray]:
    """The arrays of a loose .npz file (`np.savez` or `np.savez_compressed`), never pickles.

    Each member's .npy header is read before its data, and the data only if the header
    gives a numeric dtype, at most `max_elements[key]` elements and `MAX_ARRAY_BYTES`
    bytes: a small compressed file that claims a huge array is refused before anything is
    allocated. Members whose key is not in `max_elements` are never read; None reads every
    member, at most `MAX_ARRAYS` of them and `MAX_BUNDLE_BYTES` in all. Raises BundleError
    (a ValueError) whose message leaves naming the file to the caller; OSError as `open`.
    """
    try:
        archive = zipfile.ZipFile(path)
    except zipfile.BadZipFile:
        with open(path, "rb") as handle:
            head = handle.read(6)
        why = ("a single .npy array; np.savez writes a .npz" if head == b"\x93NUMPY" else
               "pickled data" if head[:1] == b"\x80" else "not a zip file")
        raise BundleError(f"not a valid .npz ({why})") from None
    with archive:
        members = {info.filename.removesuffix(".npy"): info for info in archive.infolist()}
        if max_elements is not None:
            members = {k: v for k, v in members.items() if k in max_elements}
        if len(members) > MAX_ARRAYS:
            raise BundleError(f"{len(members)} arrays, more than MAX_ARRAYS ({MAX_ARRAYS})")
        arrays, total = {}, 0
        for key, info in members.items():
            try:
                with archive.open(info) as member:
                    shape, fortran, dtype = _npy_header(member, key)
                    count, size = math.prod(shape), math.prod(shape) * dtype.itemsize
                    if max_elements is not None and count > max_elements[key]:
                        raise BundleError(f"array {key} of shape {shape} is too large (at "
                                          f"most {max_elements[key]} values)")
                    if size > min(MAX_ARRAY_BYTES, MAX_BUNDLE_BYTES - total):
                        raise BundleError(f"array {key} of shape {shape} is too large: "
                                          f"{size} bytes; the limits are MAX_ARRAY_BYTES "
                                          f"({MAX_ARRAY_BYTES}) each, MAX_BUNDLE_BYTES "
                                          f"({MAX_BUNDLE_BYTES}) in all")
                    arrays[key] = _npy_data(member, key, shape, fortran, dtype)
                    total += size
            except BundleError:
                raise
            except (ValueError, zipfile.BadZipFile, EOFError, zlib.error, NotImplementedError,
                    RuntimeError) as err:  # a bad header; a corrupt or encrypted member
                raise BundleError(f"not a valid .npz (array {key}: {type(err).__name__}: "
                                  f"{' '.join(str(err).split())})"[:300]) from None
    return arrays


def _load_weight_set(file: Path, data: bytes, name: str, digest: str,
                     shapes: dict[str, tuple]) -> dict[str, np.ndarray]:
    """The arrays of one weight file's bytes, checked against its manifest entry."""
    actual = hashlib.sha256(data).hexdigest()
    if actual != digest:
        raise BundleError(f"{file}: sha256 mismatch, the file is corrupt or was changed "
                          f"after export (manifest weights.{name}.sha256 {digest[:16]}..., "
                          f"file {actual[:16]}...)")
    _check_zip_end(file, data)
    where = f"weights.{name}.arrays in {MANIFEST}"
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as archive:
            members = _check_members(file, archive, name, shapes)
            return {key: _read_array(file, archive, info, key, shapes[key], where)
                    for key, info in members.items()}
    except BundleError:
        raise
    except (zipfile.BadZipFile, ValueError, EOFError, OSError, struct.error,
            RuntimeError, NotImplementedError) as err:
        text = " ".join(str(err).split())  # numpy's messages run over several lines
        raise BundleError(f"{file}: not a readable .npz ({type(err).__name__}: {text})"[:300]) \
            from None


def _load(path: Path, raw: bytes) -> Bundle:
    """The bundle in `path` whose manifest.json holds `raw`."""
    where = str(path / MANIFEST)
    manifest = _parse_manifest(raw, where)
    version = _check_schema_version(manifest, where)
    for key in _TOP_KEYS:
        if key not in manifest:
            raise BundleError(f"{where}: missing key {key}")
    unknown = sorted(set(manifest) - set(_TOP_KEYS))
    if unknown:
        raise BundleError(f"{where}: unknown key {unknown[0]} (schema_version {version} has "
                          f"{', '.join(_TOP_KEYS)})"[:300])
    method = _spec(manifest["method"], where).name
    estimator = check_estimator(method, manifest["estimator"], where)
    provenance = _check_provenance(manifest["provenance"], where)
    index = manifest["weights"]
    if not isinstance(index, dict):
        raise BundleError(f"{where}: weights must be an object, got {type(index).__name__}")
    entries = {name: _check_entry(name, entry, where) for name, entry in index.items()}
    shapes = [s for _, _, arrays in entries.values() for s in arrays.values()]
    if len(shapes) > MAX_ARRAYS or sum(math.prod(s) for s in shapes) > MAX_BUNDLE_BYTES:
        raise BundleError(f"{where}: {len(shapes)} arrays of more than MAX_BUNDLE_BYTES "
                          f"({MAX_BUNDLE_BYTES}) in all, or more than MAX_ARRAYS "
                          f"({MAX_ARRAYS})")
    budget, weights = MAX_BUNDLE_BYTES, {}
    for name, (file_name, digest, arrays) in entries.items():
        file = path / file_name
        data = _read_file(file, f"{file}: missing (listed as weights.{name}.file in "
                                f"{MANIFEST})", budget, "what MAX_BUNDLE_BYTES leaves")
        budget -= len(data)
        weights[name] = _load_weight_set(file, data, name, digest, arrays)
    check_weights(method, estimator, weights, where)
    return Bundle(method=method, estimator=estimator, weights=weights, provenance=provenance,
                  schema_version=version, path=path)


def read_bundle(path) -> Bundle:
    """Load and check a bundle directory (or its manifest.json); raises BundleError.

    `Bundle.path` is the directory. A read that a writer's replace made fail (the manifest
    changed meanwhile) is tried again, up to `_READ_ATTEMPTS` times in all.
    """
    path = Path(path)
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        raise BundleError(f"{path}: no such bundle directory") from None
    except (OSError, ValueError) as err:  # ValueError: a NUL in the path
        raise BundleError(f"{path}: cannot read ({getattr(err, 'strerror', None) or err})") \
            from None
    if path.name == MANIFEST and stat.S_ISREG(mode):
        path = path.parent
    elif not stat.S_ISDIR(mode):
        raise BundleError(f"{path}: not a directory; a bundle is a directory holding "
                          f"{MANIFEST}")
    missing = f"{path}: no {MANIFEST}; not a bundle"
    for attempt in range(1, _READ_ATTEMPTS + 1):
        raw = _read_file(path / MANIFEST, missing, MAX_MANIFEST_BYTES, "MAX_MANIFEST_BYTES")
        try:
            return _load(path, raw)
        except BundleError:
            if attempt == _READ_ATTEMPTS or _same_manifest(path, raw):
                raise
    raise AssertionError("unreachable")  # pragma: no cover


def _same_manifest(path: Path, raw: bytes) -> bool:
    """Whether manifest.json still holds `raw` (or is gone: nothing to try again)."""
    try:
        return _read_file(path / MANIFEST, "", MAX_MANIFEST_BYTES, "") == raw
    except BundleError:
        return True
