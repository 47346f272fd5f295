"""Hostile bundles: each probe is a BundleError with a one-line `PATH: what is wrong`.

Also: written bundles are readable by other users, a re-export is atomic for a concurrent
reader and for a writer killed at any moment, and a fuzz over manifests. The fuzz runs
JAXHEADING_FUZZ_EXAMPLES examples per test (default 300); the long run is

    JAXHEADING_FUZZ_EXAMPLES=10000 python -m pytest -q tests/runtime/test_bundle_hostile.py -k fuzz
"""

import collections
import copy
import hashlib
import io
import json
import os
import random
import shutil
import struct
import subprocess
import sys
import tempfile
import threading
import time
import warnings
import zipfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from jaxheading.runtime import bundle as bundle_module
from jaxheading.runtime.bundle import (
    MAX_ARRAYS,
    MAX_DEPTH,
    MAX_MANIFEST_BYTES,
    Bundle,
    BundleError,
    cnn_weight_shapes,
    default_estimator,
    read_bundle,
    write_bundle,
)

ROOT = Path(__file__).resolve().parents[2]
FIXTURE = Path(__file__).parents[1] / "fixtures" / "bundle_v1_lidar"
FUZZ_EXAMPLES = int(os.environ.get("JAXHEADING_FUZZ_EXAMPLES", "300"))
SMALL_ARCH = {"widths": [4, 8], "dense": 16, "kernel": 3, "dropout": 0.5, "size": 32}

# Shared with the reader and writer subprocesses below: a lidar bundle in which every part
# (a setting, the provenance, two weight files) says which version it is.
VERSIONS = '''
import numpy as np
from jaxheading.runtime.bundle import default_estimator, write_bundle


def write_version(path, v):
    estimator = {**default_estimator("lidar"), "theta_geom": 0.5 + v / 100}
    weights = {s: {"a": np.full(20_000, v, np.float32), "b": np.full((3, 2), v, np.int32)}
               for s in ("w", "x")}
    return write_bundle(path, "lidar", estimator, weights, {"version": v})


def whole_version(bundle):
    """The version every part of `bundle` names; ValueError if they disagree."""
    v = bundle.provenance["version"]
    seen = {v, round((bundle.estimator["theta_geom"] - 0.5) * 100)}
    seen |= {int(x) for arrays in bundle.weights.values() for a in arrays.values()
             for x in np.unique(a)}
    if seen != {v}:
        raise ValueError(f"a mixture of versions {sorted(seen)}")
    return v
'''
_shared: dict = {}
exec(VERSIONS, _shared)
write_version, whole_version = _shared["write_version"], _shared["whole_version"]


# ------------------------------------------------------------------ helpers


def _manifest(path: Path) -> dict:
    return json.loads((path / "manifest.json").read_text())


def _save(path: Path, manifest: dict) -> None:
    (path / "manifest.json").write_text(json.dumps(manifest))


def _edit(change):
    def edit(path):
        manifest = _manifest(path)
        change(manifest)
        _save(path, manifest)
    return edit


def _entry(change):
    """An edit of the manifest's weights.w entry."""
    return _edit(lambda m: change(m["weights"]["w"]))


def _text(change):
    """An edit of manifest.json's text (bytes in, bytes out)."""
    def edit(path):
        file = path / "manifest.json"
        file.write_bytes(change(file.read_bytes()))
    return edit


def _npy(array=None, *, header=None, data=b"", version=1) -> bytes:
    """An .npy member: `array`'s, or a hand-made `header` dict followed by `data`."""
    buf = io.BytesIO()
    if array is not None:
        np.lib.format.write_array(buf, array, allow_pickle=True)
        return buf.getvalue()
    write = {1: np.lib.format.write_array_header_1_0, 2: np.lib.format.write_array_header_2_0}
    write[version](buf, header)
    return buf.getvalue() + data


GOOD_NPY = _npy(np.arange(4, dtype=np.float32))


def _zip(members, compression=zipfile.ZIP_STORED, comment=b"") -> bytes:
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "Duplicate name": wanted here
        with zipfile.ZipFile(buf, "w", compression) as archive:
            for name, data in members:
                archive.writestr(name, data)
            archive.comment = comment
    return buf.getvalue()


def _patch_central(data: bytes, name: str, offset: int, fmt: str, value) -> bytes:
    """Set a field of member `name`'s zip directory record (offsets from APPNOTE 4.3.12)."""
    at = data.index(b"PK\x01\x02")
    while True:  # the record whose name is `name`
        length = struct.unpack_from("<H", data, at + 28)[0]
        if data[at + 46:at + 46 + length] == name.encode():
            break
        at = data.index(b"PK\x01\x02", at + 4)
    out = bytearray(data)
    struct.pack_into(fmt, out, at + offset, value)
    return bytes(out)


def _weights(data: bytes, arrays=None):
    """An edit: weights.w's file holds `data`, its sha256 updated (so the digest passes)."""
    def edit(path):
        manifest = _manifest(path)
        entry = manifest["weights"]["w"]
        (path / entry["file"]).write_bytes(data)
        entry["sha256"] = hashlib.sha256(data).hexdigest()
        if arrays is not None:
            entry["arrays"] = arrays
        _save(path, manifest)
    return edit


def _members(*members, **kwargs):
    return _weights(_zip(members, **kwargs))


def _nested(depth: int):
    """A value nested `depth` lists deep."""
    return json.loads("[" * depth + "]" * depth)


def _zip64_end() -> bytes:
    old = zipfile.ZIP_FILECOUNT_LIMIT
    zipfile.ZIP_FILECOUNT_LIMIT = 0  # any member count now needs a zip64 end record
    try:
        return _zip([("a.npy", GOOD_NPY)])
    finally:
        zipfile.ZIP_FILECOUNT_LIMIT = old


def _many_members() -> bytes:
    return _zip([("a.npy", GOOD_NPY)] + [(f"m{i:05d}.npy", b"") for i in range(12_000)])


def _symlink_out(name: str):
    """An edit: `name` becomes a symlink to a copy of itself outside the bundle."""
    def edit(path):
        manifest = _manifest(path)
        name_ = manifest["weights"]["w"]["file"] if name == "weights" else name
        outside = path.parent / f"outside-{name_}"
        shutil.copy(path / name_, outside)
        (path / name_).unlink()
        (path / name_).symlink_to(outside)
    return edit


def _symlink_in(name: str):
    """An edit: `name` becomes a symlink to a copy of itself inside the bundle."""
    def edit(path):
        real = path / f"real-{name}"
        (path / name).rename(real)
        (path / name).symlink_to(real.name)
    return edit


def _replace_with(name: str, make):
    def edit(path):
        (path / name).unlink()
        make(path / name)
    return edit


def _big_manifest(size: int, sparse: bool):
    def edit(path):
        file = path / "manifest.json"
        if sparse:
            os.truncate(file, size)
        else:
            manifest = _manifest(path)
            manifest["provenance"]["padding"] = "x" * size
            _save(path, manifest)
    return edit


def _base(path: Path) -> Path:
    """The probes' bundle: lidar, one extra weight set w = {a: float32 [0, 1, 2, 3]}."""
    return write_bundle(path, "lidar", default_estimator("lidar"),
                        {"w": {"a": np.arange(4, dtype=np.float32)}})


def _raises(path, fragment: str, where: Path | None = None) -> str:
    with pytest.raises(BundleError) as info:
        read_bundle(path)
    message = str(info.value)
    assert fragment in message
    assert "\n" not in message and message.startswith(str(where or path)), message
    return message


# ------------------------------------------------------------------ the probes

F4 = {"descr": "<f4", "fortran_order": False, "shape": (4,)}

PROBES = {
    # 1. symlinks and other files that are not plain files of the bundle
    "manifest symlinked out": (_symlink_out("manifest.json"), "manifest.json: is a symlink"),
    "weights symlinked out": (_symlink_out("weights"), "w.npz: is a symlink"),
    "manifest symlinked inside": (_symlink_in("manifest.json"),
                                  "manifest.json: is a symlink"),
    "weights symlinked inside": (_symlink_in("w.npz"), "w.npz: is a symlink"),
    "manifest a fifo": (_replace_with("manifest.json", os.mkfifo),
                        "manifest.json: not a regular file"),
    "weights a fifo": (_replace_with("w.npz", os.mkfifo), "w.npz: not a regular file"),
    "weights a directory": (_replace_with("w.npz", os.mkdir), "w.npz: not a regular file"),
    "manifest a directory": (_replace_with("manifest.json", os.mkdir),
                             "manifest.json: not a regular file"),
    # 2. .npy headers, checked before the data
    "header claims 1e11 elements": (
        _members(("a.npy", _npy(header={**F4, "shape": (100_000, 1_000_000)},
                                data=bytes(16)))),
        "w.npz: array a has shape (100000, 1000000), weights.w.arrays in manifest.json says "
        "(4,)"),
    "manifest claims 1e11 elements": (
        _entry(lambda e: e["arrays"].update(a=[100_000, 1_000_000])),
        "weights.w.arrays.a: shape [100000, 1000000] has more than MAX_ARRAY_BYTES"),
    "header dtype unicode": (_members(("a.npy", _npy(header={**F4, "descr": "<U4"},
                                                     data=bytes(64)))),
                             "w.npz: array a has dtype <U4; only numeric arrays"),
    "header dtype complex": (_members(("a.npy", _npy(header={**F4, "descr": "<c8"},
                                                     data=bytes(32)))),
                             "w.npz: array a has dtype complex64"),
    "header dtype structured": (
        _members(("a.npy", _npy(header={**F4, "descr": [("x", "<f4")]}, data=bytes(16)))),
        "w.npz: array a has dtype [('x', '<f4')]"),
    "header dtype object (pickle)": (
        _members(("a.npy", _npy(np.array([None] * 4, dtype=object)))),
        "w.npz: cannot load without pickle"),
    "npy bad magic": (_members(("a.npy", b"NOTNUMPY" + bytes(120))),
                      "w.npz: not a readable .npz (ValueError"),
    "npy version 3": (_members(("a.npy", b"\x93NUMPY\x03\x00" + GOOD_NPY[8:])),
                      "w.npz: array a: .npy format (3, 0)"),
    "npy header too long": (
        _weights(_zip([("a.npy", b"\x93NUMPY\x02\x00" + struct.pack("<I", 10_240)
                        + repr(F4 | {"shape": (1000,)}).encode().ljust(10_239) + b"\n"
                        + bytes(4000))]), {"a": [1000]}),
        "w.npz: not a readable .npz (ValueError: Header info length"),
    "npy data short": (_members(("a.npy", GOOD_NPY[:-4])), "header and data take 144"),
    "npy data long": (_members(("a.npy", GOOD_NPY + bytes(8))), "header and data take 144"),
    # 3. the zip directory, checked before any member is read
    "unlisted member": (_members(("a.npy", GOOD_NPY), ("b.npy", GOOD_NPY)),
                        "w.npz: arrays do not match weights.w.arrays in manifest.json: "
                        "missing [], unlisted ['b.npy']"),
    "unlisted big compressed member": (
        _members(("a.npy", GOOD_NPY), ("huge.npy", bytes(1 << 26)),
                 compression=zipfile.ZIP_DEFLATED), "unlisted ['huge.npy']"),
    "member claims 4 GiB": (
        _weights(_patch_central(_zip([("a.npy", GOOD_NPY)]), "a.npy", 24, "<L", 2**32 - 2)),
        "w.npz: array a is 4294967294 bytes in the zip; shape (4,) needs at most 4160"),
    "compressed member": (_members(("a.npy", GOOD_NPY), compression=zipfile.ZIP_DEFLATED),
                          "w.npz: array a is compressed or encrypted"),
    "encrypted member": (
        _weights(_patch_central(_zip([("a.npy", GOOD_NPY)]), "a.npy", 8, "<H", 1)),
        "w.npz: array a is compressed or encrypted"),
    "huge zip directory": (_weights(_many_members()), "w.npz: zip directory of"),
    "zip64 end record": (_weights(_zip64_end()), "w.npz: a zip64 archive"),
    # 4. nesting
    "manifest nested 200k deep": (_text(lambda t: t.replace(
        b'"provenance": {', b'"provenance": {"x": ' + b"[" * 200_000 + b"]" * 200_000 + b", ")),
        "manifest.json: nested more than 32 deep (MAX_DEPTH)"),
    "manifest nested 33 deep": (_edit(lambda m: m["provenance"].update(x=_nested(31))),
                                "manifest.json: nested more than 32 deep"),
    # 3. sizes
    "manifest over 1 MiB": (_big_manifest(MAX_MANIFEST_BYTES, sparse=False),
                            "manifest.json: 1049"),
    "manifest 10 GB (sparse)": (_big_manifest(10**10, sparse=True),
                                "manifest.json: 10000000000 bytes, more than "
                                "MAX_MANIFEST_BYTES (1048576)"),
    "too many arrays": (_entry(lambda e: e["arrays"].update(
        {f"k{i}": [1] for i in range(MAX_ARRAYS)})), "more than MAX_ARRAYS (1024)"),
    "arrays over 1 GiB in all": (_entry(lambda e: e["arrays"].update(
        {f"k{i}": [1 << 28] for i in range(5)})), "MAX_BUNDLE_BYTES (1073741824)"),
    # 7. more probes: the zip
    "truncated npz": (_weights(_zip([("a.npy", GOOD_NPY)])[:-10]),
                      "w.npz: not a zip file ending in its end record"),
    "truncated to 10 bytes": (_weights(_zip([("a.npy", GOOD_NPY)])[:10]),
                              "w.npz: not a zip file (10 bytes)"),
    "not a zip": (_weights(b"just some bytes, no zip here at all"), "w.npz: not a zip file"),
    "zip comment": (_members(("a.npy", GOOD_NPY), comment=b"hello"),
                    "w.npz: not a zip file ending in its end record"),
    "directory entry": (_members(("a.npy", GOOD_NPY), ("sub/", b"")), "unlisted ['sub/']"),
    "member with ..": (_members(("../a.npy", GOOD_NPY)),
                       "missing ['a'], unlisted ['../a.npy']"),
    "member absolute": (_members(("/a.npy", GOOD_NPY)), "missing ['a'], unlisted ['/a.npy']"),
    "duplicate member": (_members(("a.npy", GOOD_NPY), ("a.npy", GOOD_NPY)),
                         "w.npz: zip member 'a.npy' appears twice"),
    "no members": (_members(), "missing ['a'], unlisted []"),
    "savez_compressed": (lambda p: _weights(_savez_compressed())(p), "compressed or encrypted"),
    "bad crc": (_weights(_patch_central(_zip([("a.npy", GOOD_NPY)]), "a.npy", 16, "<L", 7)),
                "w.npz: not a readable .npz (BadZipFile: Bad CRC-32"),
    "flipped byte": (lambda p: _flip(p / "w.npz"), "w.npz: sha256 mismatch"),
    # 7. more probes: the manifest
    "manifest a list": (_text(lambda t: b"[1, 2]"), "manifest.json: must be a JSON object, "
                                                    "got list"),
    "manifest a string": (_text(lambda t: b'"bundle"'), "must be a JSON object, got str"),
    "manifest not UTF-8": (_text(lambda t: t.replace(b'"lidar"', b'"lid\xffar"')),
                           "manifest.json: not UTF-8 (invalid start byte at byte"),
    "manifest with a BOM": (_text(lambda t: "\ufeff".encode() + t),
                            "manifest.json: not valid JSON"),
    "manifest empty": (_text(lambda t: b""), "manifest.json: not valid JSON (Expecting value"),
    "duplicate JSON key": (_text(lambda t: t.replace(b'"method": "lidar"',
                                                     b'"method": "lidar", "method": "cnn"')),
                           "manifest.json: not valid JSON (duplicate key 'method')"),
    "NaN in a shape": (_text(lambda t: t.replace(b'"a": [4]', b'"a": [NaN]')),
                       "manifest.json: not valid JSON (NaN is not JSON)"),
    "Infinity in a setting": (_edit(lambda m: m["estimator"].update(theta_geom=float("inf"))),
                              "manifest.json: not valid JSON (Infinity is not JSON)"),
    "an integer of 5000 digits": (_text(lambda t: t.replace(b'"schema_version": 1',
                                                            b'"schema_version": 1' + b"0" * 5000)),
                                  "manifest.json: not valid JSON (Exceeds the limit"),
    "schema_version 1.0": (_edit(lambda m: m.update(schema_version=1.0)),
                           "schema_version must be an integer, got 1.0"),
    "schema_version true": (_edit(lambda m: m.update(schema_version=True)),
                            "schema_version must be an integer, got True"),
    "method a list": (_edit(lambda m: m.update(method=["lidar"])),
                      "manifest.json: method must be a string, got list"),
    "estimator a list": (_edit(lambda m: m.update(estimator=[1])),
                         "estimator must be an object, got list"),
    "provenance a list": (_edit(lambda m: m.update(provenance=[])),
                          "provenance must be an object, got list"),
    "weights a list": (_edit(lambda m: m.update(weights=[])),
                       "weights must be an object, got list"),
    "unknown top key": (_edit(lambda m: m.update(extra=1)), "manifest.json: unknown key extra"),
    "sha256 not hex": (_entry(lambda e: e.update(sha256="zz" * 32)),
                       "weights.w.sha256 must be 64 lowercase hex digits, got 'zzzz"),
    "sha256 upper case": (_entry(lambda e: e.update(sha256=e["sha256"].upper())),
                          "weights.w.sha256 must be 64 lowercase hex digits"),
    "sha256 a number": (_entry(lambda e: e.update(sha256=5)),
                        "weights.w.sha256 must be 64 lowercase hex digits, got 5"),
    "sha256 short": (_entry(lambda e: e.update(sha256=e["sha256"][:63])),
                     "weights.w.sha256 must be 64"),
    "negative shape entry": (_entry(lambda e: e["arrays"].update(a=[-1])),
                             "weights.w.arrays.a must be a shape: a list of at most 32 "
                             "integers in [0, MAX_ARRAY_BYTES], got [-1]"),
    "bool in a shape": (_entry(lambda e: e["arrays"].update(a=[True])), "got [True]"),
    "float in a shape": (_entry(lambda e: e["arrays"].update(a=[4.0])), "got [4.0]"),
    "shape a string": (_entry(lambda e: e["arrays"].update(a="4")), "must be a shape"),
    "shape entry 1e30": (_entry(lambda e: e["arrays"].update(a=[0, 10**30])),
                         "must be a shape"),
    "shape of 33 dimensions": (_entry(lambda e: e["arrays"].update(a=[1] * 33)),
                               "must be a shape"),
    "arrays a list": (_entry(lambda e: e.update(arrays=[4])),
                      "weights.w.arrays must be an object {key: shape}, got list"),
    "array key with /": (_entry(lambda e: e.update(arrays={"../a": [4]})),
                         "weights.w.arrays: key '../a' must not hold '/'"),
    "array key empty": (_entry(lambda e: e.update(arrays={"": [4]})),
                        "key '' must be a string of 1 to 200 characters"),
    "array key with NUL": (_entry(lambda e: e.update(arrays={"a\0": [4]})),
                           "must not hold '/', '\\' or control characters"),
    "entry with an extra key": (_entry(lambda e: e.update(dtype="f4")),
                                "weights.w must be an object with keys file, sha256, arrays"),
    "entry a string": (_edit(lambda m: m["weights"].update(w="w.npz")),
                       "weights.w must be an object"),
    "file with NUL": (_entry(lambda e: e.update(file="w\0.npz")),
                      "weights.w.file must be a .npz file name inside the bundle"),
    "file hidden": (_entry(lambda e: e.update(file=".w.npz")), "weights.w.file must be"),
    "file in a subfolder": (_entry(lambda e: e.update(file="sub/w.npz")),
                            "weights.w.file must be"),
    "file absolute": (_entry(lambda e: e.update(file="/etc/w.npz")), "weights.w.file must be"),
    "file the manifest": (_entry(lambda e: e.update(file="manifest.json")),
                          "weights.w.file must be"),
    "file a list": (_entry(lambda e: e.update(file=["w.npz"])), "weights.w.file must be"),
    "file missing": (lambda p: (p / "w.npz").unlink(),
                     "w.npz: missing (listed as weights.w.file in manifest.json)"),
    "set name with a newline": (_edit(lambda m: m["weights"].update({"w\n": m["weights"]["w"]})),
                                "weight set name 'w\\n' must be letters"),
    "sector an object": (_edit(lambda m: m["estimator"].update(centre_sector={"a": 0, "b": 1})),
                         "manifest.json: estimator.centre_sector must be [lo, hi] in radians, "
                         "got {'a': 0, 'b': 1}"),
    "setting 10**400": (_edit(lambda m: m["estimator"].update(theta_geom=10**400)),
                        "manifest.json: estimator.theta_geom must be a finite number"),
}


def _savez_compressed() -> bytes:
    buf = io.BytesIO()
    np.savez_compressed(buf, a=np.arange(4, dtype=np.float32))
    return buf.getvalue()


def _flip(file: Path) -> None:
    data = bytearray(file.read_bytes())
    data[len(data) // 2] ^= 1
    file.write_bytes(bytes(data))


@pytest.mark.parametrize("name", sorted(PROBES))
def test_probe(name, tmp_path):
    corrupt, fragment = PROBES[name]
    path = _base(tmp_path / "b")
    corrupt(path)
    _raises(path, fragment)


def test_the_probe_bundle_and_the_probe_members_are_valid(tmp_path):
    path = _base(tmp_path / "b")
    np.testing.assert_array_equal(read_bundle(path).weights["w"]["a"], np.arange(4))
    _members(("a.npy", GOOD_NPY))(path)  # the probes' own zip, unharmed, loads
    np.testing.assert_array_equal(read_bundle(path).weights["w"]["a"], np.arange(4))
    fortran = np.asfortranarray(np.arange(6, dtype=np.float64).reshape(2, 3))
    _weights(_zip([("a.npy", _npy(fortran))]), {"a": [2, 3]})(path)
    np.testing.assert_array_equal(read_bundle(path).weights["w"]["a"], fortran)
    _edit(lambda m: m["provenance"].update(x=_nested(MAX_DEPTH - 2)))(path)
    assert read_bundle(path).provenance["x"]  # exactly MAX_DEPTH deep: read


def test_symlinked_files_are_never_opened(tmp_path, monkeypatch):
    path = _base(tmp_path / "b")
    _symlink_out("weights")(path)
    opened, real_open = [], os.open
    monkeypatch.setattr(os, "open", lambda file, *a, **k: opened.append(Path(file))
                        or real_open(file, *a, **k))
    _raises(path, "w.npz: is a symlink")
    assert path / "manifest.json" in opened and path / "w.npz" not in opened
    assert not any("outside" in p.name for p in opened)


def test_no_member_is_read_before_the_directory_is_checked(tmp_path, monkeypatch):
    path = _base(tmp_path / "b")
    _members(("a.npy", GOOD_NPY), ("huge.npy", bytes(1 << 26)),
             compression=zipfile.ZIP_DEFLATED)(path)

    def never(*args, **kwargs):
        raise AssertionError("a zip member was opened")

    monkeypatch.setattr(zipfile.ZipFile, "open", never)
    _raises(path, "unlisted ['huge.npy']")


def test_limits_are_the_module_constants(tmp_path, monkeypatch):
    path = write_bundle(tmp_path / "b", "lidar", default_estimator("lidar"),
                        {"w": {"a": np.zeros(1000)}, "x": {"a": np.zeros(1000)}})
    size = (path / "w.npz").stat().st_size
    monkeypatch.setattr(bundle_module, "MAX_BUNDLE_BYTES", 2 * size - 1)
    _raises(path, "x.npz: ")  # each file fits, the two together do not
    monkeypatch.setattr(bundle_module, "MAX_BUNDLE_BYTES", 2 * size)
    read_bundle(path)
    monkeypatch.setattr(bundle_module, "MAX_ARRAY_BYTES", 999)
    _raises(path, "weights.w.arrays.a must be a shape")  # 1000 > 999 elements
    with pytest.raises(BundleError, match="MAX_ARRAY_BYTES"):
        write_bundle(tmp_path / "c", "lidar", default_estimator("lidar"),
                     {"w": {"a": np.zeros(1000)}})
    assert not (tmp_path / "c").exists()


def test_reading_a_small_bundle_allocates_little(tmp_path):
    import tracemalloc

    path = _base(tmp_path / "b")
    tracemalloc.start()
    try:
        read_bundle(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 1 << 20  # not the size limits: a read() of MAX_BUNDLE_BYTES allocates them


def test_the_writer_refuses_what_the_reader_would(tmp_path):
    write = lambda provenance: write_bundle(tmp_path / "b", "lidar", default_estimator("lidar"),
                                            provenance=provenance)
    with pytest.raises(BundleError, match="nested deeper than MAX_DEPTH"):
        write({"x": _nested(MAX_DEPTH - 1)})
    with pytest.raises(BundleError, match="at most MAX_MANIFEST_BYTES"):
        write({"x": "y" * MAX_MANIFEST_BYTES})
    with pytest.raises(BundleError, match="key 'a/b' must not hold '/'"):
        write_bundle(tmp_path / "b", "lidar", default_estimator("lidar"),
                     {"w": {"a/b": np.zeros(2)}})
    assert not (tmp_path / "b").exists()
    read_bundle(write({"x": _nested(MAX_DEPTH - 2)}))  # the deepest the reader reads


def test_paths_that_are_not_bundles(tmp_path):
    _raises(tmp_path / "nowhere", "nowhere: no such bundle directory")
    (tmp_path / "file").write_text("x")
    _raises(tmp_path / "file", "file: not a directory")
    _raises(tmp_path, "no manifest.json; not a bundle")
    with pytest.raises(BundleError, match="cannot read"):
        read_bundle("bad\0path")


def test_a_bundle_reached_through_a_symlinked_directory_loads(tmp_path):
    path = _base(tmp_path / "b")
    (tmp_path / "current").symlink_to(path)
    assert read_bundle(tmp_path / "current").path == tmp_path / "current"
    assert read_bundle(tmp_path / "current" / "manifest.json").method == "lidar"


# ------------------------------------------------------------------ 5. permissions


def _umask(mask: int):
    class Umask:
        def __enter__(self):
            self.old = os.umask(mask)

        def __exit__(self, *exc):
            os.umask(self.old)
    return Umask()


@pytest.mark.parametrize("mask, folder, file", [(0o022, 0o755, 0o644), (0o077, 0o700, 0o600),
                                                (0o002, 0o755, 0o644)])
def test_written_bundles_are_0755_and_0644_less_the_umask(mask, folder, file, tmp_path):
    with _umask(mask):
        path = write_version(tmp_path / "b", 1)
        write_version(path, 2)  # a replace writes new files: the same modes
    assert path.stat().st_mode & 0o777 == folder
    assert {p.stat().st_mode & 0o777 for p in path.iterdir()} == {file}


def _as_nobody(code: str) -> subprocess.CompletedProcess:
    """Run `code` as user nobody with this checkout importable, or skip."""
    if not hasattr(os, "geteuid") or os.geteuid() != 0:
        pytest.skip("acting as another user needs root")
    site = str(Path(np.__file__).resolve().parents[1])
    env = {"PYTHONPATH": os.pathsep.join([str(ROOT), site]), "PATH": os.defpath}
    for python in (sys.executable, "/usr/bin/python3", "/usr/local/bin/python3"):
        try:
            run = subprocess.run(
                [python, "-c", f"import sys; assert sys.version_info[:2] == "
                               f"{tuple(sys.version_info[:2])}\n" + code],
                user=65534, group=65534, extra_groups=[], env=env, capture_output=True,
                text=True, timeout=60)
        except (OSError, subprocess.SubprocessError):
            continue
        if "AssertionError" not in run.stderr and "ModuleNotFoundError" not in run.stderr:
            return run
    pytest.skip("no Python that user nobody may run with this checkout")


READ_AS_JSON = """
import json, sys
from jaxheading.runtime.bundle import read_bundle
try:
    print(json.dumps(["ok", read_bundle(sys.argv[1]).method]))
except Exception as err:
    print(json.dumps([type(err).__name__, str(err)]))
""".replace("sys.argv[1]", "{path!r}")


def test_another_user_reads_a_bundle_or_gets_a_bundle_error():
    base = Path(tempfile.mkdtemp(prefix="jaxheading-perm-"))  # not under pytest's 0700 dir
    try:
        base.chmod(0o755)
        with _umask(0o022):
            path = write_version(base / "b", 1)
        read = lambda: json.loads(_as_nobody(READ_AS_JSON.format(path=str(path))).stdout)
        assert read() == ["ok", "lidar"]  # the export is readable by another user
        path.chmod(0o700)  # as mkdtemp made it before
        kind, message = read()
        assert kind == "BundleError" and message == (
            f"{path}/manifest.json: cannot read (Permission denied)")
        path.chmod(0o755)
        (path / "x.npz").chmod(0o600)
        assert read() == ["BundleError", f"{path}/x.npz: cannot read (Permission denied)"]
    finally:
        shutil.rmtree(base)


def test_any_os_error_is_a_bundle_error(tmp_path, monkeypatch):
    import errno

    path = _base(tmp_path / "b")
    real_open = os.open

    def failing(file, *args, **kwargs):
        if Path(file).name == "w.npz":
            raise OSError(errno.EIO, "Input/output error", str(file))
        return real_open(file, *args, **kwargs)

    monkeypatch.setattr(os, "open", failing)
    _raises(path, "w.npz: cannot read (Input/output error)")


# ------------------------------------------------------------------ 6. atomic replace


def test_a_replace_keeps_the_previous_version_and_prunes_older_ones(tmp_path):
    path = write_version(tmp_path / "b", 1)
    raw = {1: (path / "manifest.json").read_bytes()}
    files = {1: {e["file"] for e in _manifest(path)["weights"].values()}}
    for v in (2, 3, 4):
        write_version(path, v)
        raw[v] = (path / "manifest.json").read_bytes()
        files[v] = {e["file"] for e in _manifest(path)["weights"].values()}
        names = {p.name for p in path.iterdir()}
        assert names == {"manifest.json"} | files[v] | files[v - 1]  # nothing older
        assert not files[v] & files[v - 1]  # never a file the current manifest names
        # a reader that read the previous manifest just before the replace still loads it
        assert whole_version(bundle_module._load(path, raw[v - 1])) == v - 1
    assert files[1] == {"w.npz", "x.npz"} and files[3] == files[1]  # the names alternate
    assert whole_version(read_bundle(path)) == 4 and read_bundle(path).path == path


def test_a_read_slower_than_two_replaces_starts_again(tmp_path, monkeypatch):
    path = write_version(tmp_path / "b", 1)
    real, replaced = bundle_module._read_file, []

    def slow(file, *args):
        if file.suffix == ".npz" and not replaced:  # the reader is between its reads
            replaced.append(file)
            write_version(path, 2)
            write_version(path, 3)  # writes over v1's file names
        return real(file, *args)

    monkeypatch.setattr(bundle_module, "_read_file", slow)
    assert whole_version(read_bundle(path)) == 3


def test_a_replace_between_a_files_lstat_and_its_open(tmp_path, monkeypatch):
    path = write_version(tmp_path / "b", 1)
    real, replaced = os.lstat, []

    def lstat_then_replace(file, *args, **kwargs):
        info = real(file, *args, **kwargs)
        if Path(file).name == "manifest.json" and not replaced:
            replaced.append(file)
            write_bundle(path, "lidar", default_estimator("lidar"),  # a longer manifest
                         provenance={"version": 2, "note": "x" * 5000})
        return info

    monkeypatch.setattr(os, "lstat", lstat_then_replace)
    bundle = read_bundle(path)  # the file opened counts, not the one lstat saw
    assert bundle.provenance["version"] == 2 and bundle.weights == {}


def test_a_corrupt_bundle_is_not_read_again(tmp_path, monkeypatch):
    path = write_version(tmp_path / "b", 1)
    _flip(path / "w.npz")
    calls, real = [], bundle_module._load
    monkeypatch.setattr(bundle_module, "_load", lambda *a: calls.append(1) or real(*a))
    _raises(path, "w.npz: sha256 mismatch")
    assert len(calls) == 1


def test_replacing_an_old_bundle_and_reading_the_old_fixture(tmp_path):
    path = tmp_path / "old"
    shutil.copytree(FIXTURE, path)
    assert read_bundle(path).schema_version == 1  # manifest.json in the folder: version 1
    write_version(path, 7)
    assert whole_version(read_bundle(path)) == 7 and _manifest(path)["schema_version"] == 1


READER = VERSIONS + """
import json, sys
from pathlib import Path
from jaxheading.runtime.bundle import read_bundle
path, stop = Path(sys.argv[1]), Path(sys.argv[2])
reads, failures, versions = 0, [], set()
whole_version(read_bundle(path))
print("ready", flush=True)
while not stop.exists():
    try:
        versions.add(whole_version(read_bundle(path)))
        reads += 1
    except Exception as err:
        failures.append(f"{type(err).__name__}: {err}")
print(json.dumps({"reads": reads, "failed": len(failures), "failures": failures[:3],
                  "versions": len(versions)}))
"""


def test_readers_racing_a_writer_see_whole_versions(tmp_path):
    path, stop = write_version(tmp_path / "b", 0), tmp_path / "stop"
    readers = [subprocess.Popen([sys.executable, "-c", READER, str(path), str(stop)],
                                stdout=subprocess.PIPE, text=True) for _ in range(2)]
    for reader in readers:
        assert reader.stdout.readline() == "ready\n"
    thread = collections.Counter()

    def read_in_a_thread():
        while not stop.exists():
            try:
                thread[whole_version(read_bundle(path))] += 1
            except Exception as err:  # noqa: BLE001 - any failure is counted
                thread[f"{type(err).__name__}: {err}"] += 1

    reader_thread = threading.Thread(target=read_in_a_thread)
    reader_thread.start()
    for v in range(1, 51):
        write_version(path, v)
    stop.touch()
    reader_thread.join()
    results = [json.loads(reader.communicate(timeout=60)[0]) for reader in readers]
    failed_in_thread = {k: n for k, n in thread.items() if isinstance(k, str)}
    print(f"race: 50 re-exports; reads {[r['reads'] for r in results]} in 2 processes, "
          f"{sum(thread.values())} in a thread; versions seen "
          f"{[r['versions'] for r in results]}, {len(thread)}; failed "
          f"{[r['failed'] for r in results]}, {failed_in_thread}")
    assert all(r["failed"] == 0 for r in results), results
    assert not failed_in_thread
    assert sum(r["reads"] for r in results) + sum(thread.values()) > 50
    assert all(r["versions"] > 1 for r in results)  # they did read during the writes


WRITER = VERSIONS + """
import sys
from pathlib import Path
path, v = Path(sys.argv[1]), int(sys.argv[2])
print("ready", flush=True)
while True:
    write_version(path, v)
    print(v, flush=True)
    v += 1
"""


def test_a_writer_killed_at_random_moments_leaves_the_old_or_the_new_bundle(tmp_path):
    path, rng = write_version(tmp_path / "b", 0), random.Random(1)
    version, outcomes, written = 0, collections.Counter(), 0
    for _ in range(20):
        writer = subprocess.Popen([sys.executable, "-c", WRITER, str(path), str(version + 1)],
                                  stdout=subprocess.PIPE, text=True)
        assert writer.stdout.readline() == "ready\n"
        time.sleep(rng.uniform(0, 0.3))
        writer.kill()  # SIGKILL
        done = [int(line) for line in writer.communicate()[0].split()]
        written += len(done)
        old = done[-1] if done else version
        got = whole_version(read_bundle(path))
        assert got in (old, old + 1)  # the last finished write, or the one it was in
        outcomes["old" if got == old else "new"] += 1
        version = got
    print(f"kill: 20 SIGKILLs during {written} finished re-exports: {dict(outcomes)}")
    write_version(path, version + 1)  # a killed writer's leftovers go with the next write
    assert not [p.name for p in path.iterdir() if p.name.startswith(".")]


KILL_AT_CALL = VERSIONS + """
import os, signal, sys
from pathlib import Path
path, v, kill_at = Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
calls = 0


def counted(fn):
    def call(*args, **kwargs):
        global calls
        calls += 1
        if calls == kill_at:
            os.kill(os.getpid(), signal.SIGKILL)
        return fn(*args, **kwargs)
    return call


for name in ("open", "mkdir", "replace", "rename", "fsync", "unlink", "rmdir"):
    setattr(os, name, counted(getattr(os, name)))
write_version(path, v)
print(calls, flush=True)
"""


@pytest.mark.parametrize("replace", [True, False], ids=["replace", "first write"])
def test_a_writer_killed_before_any_of_its_system_calls(replace, tmp_path):
    """SIGKILL before the 1st, 2nd, ... file system call of a write: old or new, whole."""
    path, kills = tmp_path / "b", 0
    for kill_at in range(1, 100):
        shutil.rmtree(path, ignore_errors=True)
        if replace:
            write_version(path, 1)
        run = subprocess.run([sys.executable, "-c", KILL_AT_CALL, str(path), "2",
                              str(kill_at)], capture_output=True, text=True, timeout=60)
        if run.returncode == 0:
            assert int(run.stdout) < kill_at  # finished before that call: all covered
            break
        assert run.returncode == -9, run.stderr
        kills += 1
        if replace or path.exists():
            assert whole_version(read_bundle(path)) in ((1, 2) if replace else (2,))
        else:
            _raises(path, "no such bundle directory")
        write_version(path, 3)  # and the next write succeeds
        assert whole_version(read_bundle(path)) == 3
    else:
        pytest.fail("the write never finished")
    assert kills >= 8
    print(f"kill at each call ({'replace' if replace else 'first write'}): {kills} points")


# ------------------------------------------------------------------ 8. fuzz

# The default run (CI) draws the same examples every time; a long run asked for by
# JAXHEADING_FUZZ_EXAMPLES draws fresh ones.
FUZZ = settings(max_examples=FUZZ_EXAMPLES, deadline=None, database=None,
                derandomize="JAXHEADING_FUZZ_EXAMPLES" not in os.environ,
                suppress_health_check=list(HealthCheck))
INTERESTING = st.sampled_from([
    -1, 0, 1, 2, 3, 2**31, 2**63, 10**30, -(10**30), 0.5, -0.0, 1e308, 1.0, True, False,
    None, "", "cnn", "lidar", "w.npz", "../w.npz", "a" * 300, "\0", [], {}, [1], [[1]],
    [0, 1], [-1, 1], [1.0, 0.0], {"a": 1, "b": 2}, "0" * 64, "f" * 64])
JSON = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=12)
    | INTERESTING,
    lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=8), kids,
                                                              max_size=4),
    max_leaves=20)


@pytest.fixture(scope="module")
def fuzz_bundles(tmp_path_factory):
    """{method: (folder, manifest)}: a lidar bundle with weights and a cnn bundle."""
    d = tmp_path_factory.mktemp("fuzz")
    rng = np.random.default_rng(0)
    cnn = {k: rng.standard_normal(s).astype(np.float32)
           for k, s in cnn_weight_shapes(SMALL_ARCH).items()}
    paths = {"lidar": write_bundle(d / "lidar", "lidar", default_estimator("lidar"),
                                   {"w": {"a": np.arange(4.0), "b": np.ones((2, 2), bool)}}),
             "cnn": write_bundle(d / "cnn", "cnn", {**default_estimator("cnn"), "size": 32,
                                                    "arch": SMALL_ARCH}, {"cnn": cnn})}
    return {m: (p, _manifest(p)) for m, p in paths.items()}


def _paths(value, prefix=()):
    yield prefix
    children = value.items() if isinstance(value, dict) else (
        enumerate(value) if isinstance(value, list) else ())
    for key, child in children:
        yield from _paths(child, prefix + (key,))


@st.composite
def _mutated(draw, manifest):
    """`manifest` with 1 to 4 values replaced, deleted or added at random places."""
    manifest = copy.deepcopy(manifest)
    value = lambda strategy: copy.deepcopy(draw(strategy))  # INTERESTING's [] is shared
    for _ in range(draw(st.integers(1, 4))):
        where = draw(st.sampled_from(list(_paths(manifest))))
        action = draw(st.sampled_from(["replace", "delete", "add"]))
        if not where:
            if action == "replace":
                manifest = value(JSON)
            continue
        parent = manifest
        for key in where[:-1]:
            parent = parent[key]
        target = parent[where[-1]]
        if action == "replace":
            parent[where[-1]] = value(JSON | INTERESTING)
        elif action == "delete":
            del parent[where[-1]]
        elif isinstance(target, dict):
            target[draw(st.text(max_size=8) | st.sampled_from(["file", "arrays", "x"]))] = \
                value(JSON)
        elif isinstance(target, list):
            target.insert(draw(st.integers(0, len(target))), value(JSON))
        if not isinstance(manifest, (dict, list)):
            break
    return manifest


def _outcome(path: Path) -> None:
    """A Bundle or a one-line BundleError naming the bundle; anything else fails."""
    try:
        assert isinstance(read_bundle(path), Bundle)
        event("a Bundle")
    except BundleError as err:
        assert "\n" not in str(err) and str(err).startswith(str(path)), str(err)
        event("a BundleError")


@FUZZ
@given(data=st.data(), method=st.sampled_from(["lidar", "cnn"]))
def test_fuzz_mutated_manifests(fuzz_bundles, data, method):
    path, manifest = fuzz_bundles[method]
    mutated = data.draw(_mutated(manifest))
    (path / "manifest.json").write_text(json.dumps(mutated))  # NaN, Infinity when drawn
    _outcome(path)


@FUZZ
@given(value=JSON)
def test_fuzz_random_json_manifests(fuzz_bundles, value):
    path, _ = fuzz_bundles["lidar"]
    (path / "manifest.json").write_text(json.dumps(value))
    _outcome(path)


@FUZZ
@given(data=st.data(), method=st.sampled_from(["lidar", "cnn"]))
def test_fuzz_manifest_bytes(fuzz_bundles, data, method):
    path, manifest = fuzz_bundles[method]
    text = bytearray(json.dumps(manifest).encode())
    for _ in range(data.draw(st.integers(1, 4))):
        at = data.draw(st.integers(0, len(text)))
        span = data.draw(st.integers(0, 8))
        text[at:at + span] = data.draw(st.binary(max_size=8))
    (path / "manifest.json").write_bytes(bytes(text))
    _outcome(path)


@pytest.fixture(scope="module")
def fuzz_npz(tmp_path_factory):
    path = _base(tmp_path_factory.mktemp("fuzz-npz") / "b")
    return path, (path / "w.npz").read_bytes()


@FUZZ
@given(data=st.data())
def test_fuzz_weight_file_bytes(fuzz_npz, data):
    """Mutated weight files whose digest is updated: the zip and .npy parsing is exposed."""
    path, good = fuzz_npz
    blob = bytearray(good)
    for _ in range(data.draw(st.integers(1, 4))):
        at = data.draw(st.integers(0, len(blob)))
        span = data.draw(st.integers(0, 8))
        blob[at:at + span] = data.draw(st.binary(max_size=8))
    _weights(bytes(blob))(path)
    _outcome(path)


def test_the_writer_refuses_hostile_arguments_with_a_bundle_error(tmp_path):
    """Before: a provenance that contains itself or nests 5000 deep raised RecursionError,
    a key of 5000 digits a bare "Exceeds the limit" ValueError, weights=[1] AttributeError
    and a parent that is a file FileExistsError."""
    write = lambda path=tmp_path / "b", **kw: write_bundle(path, "lidar",
                                                           default_estimator("lidar"), **kw)
    itself = {"a": 1}
    itself["me"] = itself
    deep = []
    for _ in range(5000):
        deep = [deep]
    for provenance in (itself, {"x": deep}, {"x": tuple(deep)}):
        with pytest.raises(BundleError, match="nested deeper than MAX_DEPTH .* or contains "
                                              "itself"):
            write(provenance=provenance)
    with pytest.raises(BundleError, match="provenance: a key of 16610 bits is over JSON's"):
        write(provenance={10**5000: 1})
    with pytest.raises(BundleError, match="provenance: an integer of .* bits is over"):
        write(provenance={"n": -10**5000})
    with pytest.raises(BundleError, match="provenance: object keys must be strings, got tuple"):
        write(provenance={(1, 2): 1})
    with pytest.raises(BundleError, match="provenance: object value .* is not JSON"):
        write(provenance={"x": object()})
    with pytest.raises(BundleError, match="weights must be a {name: {key: array}} dict, got "
                                          "list"):
        write(weights=[1])
    with pytest.raises(BundleError, match="provenance must be a dict, got list"):
        write(provenance=[1])
    (tmp_path / "file").write_text("x")
    with pytest.raises(BundleError, match="cannot write: File exists|cannot write: Not a "
                                          "directory"):
        write(tmp_path / "file" / "b")
    assert not (tmp_path / "b").exists()
    with pytest.raises(BundleError, match="weights must be a"):
        from jaxheading.runtime import HeadingRuntime

        HeadingRuntime("lidar", default_estimator("lidar"), weights=[1])


def test_provenance_strings_are_stored_as_given(tmp_path):
    """Before: the one-line number lists of `_dumps` also rewrote strings that looked like
    them: "[ 1, 2 ]" was stored as "[1, 2]", "x = [ -1 ,  2e5 ]" as "x = [-1, 2e5]"."""
    given = {"note": "[ 1, 2 ]", "cmd": "x = [ -1 ,  2e5 ]", "lines": "[\n  3\n ]",
             "list": [" [ 4 ] ", 5], "numbers": [1, -2.5, 3e-07], "nested": [[1, 2], []],
             "int key": {7: "[  8 ]"}, "created": "2024-01-01T00:00:00+00:00",
             "jaxheading_version": "0"}
    path = write_bundle(tmp_path / "b", "lidar", default_estimator("lidar"), provenance=given)
    text = (path / "manifest.json").read_text()
    provenance = read_bundle(path).provenance
    assert provenance == {**given, "int key": {"7": "[  8 ]"}}
    assert '"numbers": [1, -2.5, 3e-07]' in text  # number lists still on one line
