"""Reading the CLI's inputs: images (PNG/JPEG) and scans (.npz, .csv, .json).

Every failure is an `InputError` whose message names the problem in one line; the CLI
prefixes the file name. NumPy and imageio only.
"""

from __future__ import annotations

import csv
import os
import stat
from pathlib import Path

import numpy as np

from jaxheading.runtime import jsonio, ros
from jaxheading.runtime.bundle import read_npz
from jaxheading.runtime.schema import RUN_LIMITS

__all__ = ["InputError", "load_image", "load_scan", "overwritten_input"]

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg"}
SCAN_SUFFIXES = {".npz", ".csv", ".json"}


class InputError(ValueError):
    """An input file that cannot be used, with a one-line reason."""


def load_image(path) -> np.ndarray:
    """RGB uint8 `(H, W, 3)` from a PNG or JPEG of any size: grey, grey + alpha, RGBA and
    CMYK are converted (alpha dropped), and a JPEG's EXIF orientation is applied, so the
    pixels are those a viewer shows."""
    import imageio.v3 as iio
    from PIL import Image, ImageOps

    path = Path(path)
    if path.suffix.lower() not in IMAGE_SUFFIXES:
        raise InputError(f"not a PNG or JPEG image (suffix {path.suffix or 'none'!r})")
    _check_readable(path)
    side = RUN_LIMITS["image_side"]
    try:
        with Image.open(path) as header:  # reads the size only: refuse before decoding
            w, h = header.size
            mode = header.mode
    except Exception:  # Pillow raises many types for a corrupt file
        w, h, mode = 0, 0, None
    if max(w, h) > side:
        raise InputError(f"image of {w}x{h} px is too large (at most {side} px a side; "
                         "resize it first)")
    try:
        if mode == "CMYK":  # its four planes are no RGB: Pillow converts them
            with Image.open(path) as im:
                image = np.asarray(ImageOps.exif_transpose(im).convert("RGB"))
        else:
            image = np.asarray(iio.imread(path, plugin="pillow", rotate=True))
    except Exception:  # imageio/Pillow raise many types for a corrupt file
        raise InputError(f"cannot decode as {path.suffix.lstrip('.').upper()}: the file is "
                         "corrupt or not an image") from None
    if image.dtype == np.uint16:
        image = (image // 257).astype(np.uint8)
    if image.dtype == bool:
        image = image.astype(np.uint8) * 255
    if image.dtype != np.uint8:
        raise InputError(f"unsupported pixel type {image.dtype}")
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=-1)
    if image.ndim != 3 or image.shape[-1] not in (1, 2, 3, 4):
        raise InputError(f"expected an (H, W), (H, W, 3) or (H, W, 4) image, got {image.shape}")
    if image.shape[-1] <= 2:  # grey, or grey + alpha
        image = np.repeat(image[..., :1], 3, axis=-1)
    image = image[..., :3]
    if min(image.shape[:2]) < 16:
        raise InputError(f"image of {image.shape[1]}x{image.shape[0]} px is too small "
                         f"(need at least 16x16)")
    return np.ascontiguousarray(image)


def _check_readable(path: Path) -> None:
    """InputError unless `path` is a file this process may read."""
    if not path.exists():
        raise InputError("no such file")
    if path.is_dir():
        raise InputError("is a folder, not a file")
    if not stat.S_ISREG(os.stat(path).st_mode):  # a pipe would be read twice, or block
        raise InputError("not a regular file (a pipe, a device or a socket)")
    if not os.access(path, os.R_OK):
        raise InputError("cannot read it: permission denied")


def overwritten_input(outputs, inputs: dict) -> str | None:
    """Why writing `outputs` (paths) would replace one of `inputs` ({what: path}, such as
    {"--tunnels": "t.json"}; None skipped), or None: an output that is an input, or a
    folder holding one (a report's bundle/). A FILE.json:SEED input names FILE.json. Paths
    are compared as files (os.path.samefile: through links and `..` too); what does not
    exist yet replaces nothing."""
    for output in map(Path, outputs):
        for what, given in inputs.items():
            if not isinstance(given, (str, os.PathLike)) or not str(given):
                continue
            given = Path(given)
            member = given.name.rsplit(":", 1)[0]  # FAMILY.json:SEED reads FAMILY.json
            if not given.exists() and member.lower().endswith(".json"):
                given = given.with_name(member)
            if not (output.exists() and given.exists()):
                continue
            if os.path.samefile(output, given):
                return f"{output} would overwrite {what} {given}"
            if output.is_dir() and any(os.path.samefile(output, folder)
                                       for folder in given.resolve().parents):
                return f"{output} would overwrite {what} {given}, inside it"
    return None


def _scan_from_mapping(data) -> dict:
    """ranges + angles, or LaserScan fields, from a dict-like object; the arrays and numbers
    pass the runtime's checks (`ros.beam_array`, `ros.real_number`): no bools, complex
    numbers or text, ranges and angles (N,) alike."""
    keys = set(data.keys())
    if "ranges" not in keys:
        raise InputError(f"scan needs 'ranges'; found keys {sorted(keys)}")
    beams = np.size(data["ranges"])
    if beams == 0:
        raise InputError("scan has no beams")
    if beams > RUN_LIMITS["scan_beams"]:
        raise InputError(f"scan of {beams} beams is too long (at most "
                         f"{RUN_LIMITS['scan_beams']})")
    ranges = ros.beam_array(data["ranges"], "ranges")
    scan = {}
    if "angles" in keys and keys & {"angle_min", "angle_increment"}:  # which one is meant?
        raise InputError("scan holds both 'angles' and LaserScan fields ('angle_min', "
                         "'angle_increment'): give one")
    if "angles" in keys:
        angles = ros.beam_array(data["angles"], "angles")
    elif {"angle_min", "angle_increment"} <= keys:
        angle_min = ros.real_number(data["angle_min"], "angle_min")
        increment = ros.real_number(data["angle_increment"], "angle_increment")
        try:
            ros.check_sweep(angle_min, increment, ranges.size)
        except ValueError as err:
            raise InputError(str(err)) from None
        angles = (angle_min + increment * np.arange(ranges.size)).astype(np.float32)
    else:
        raise InputError("scan needs 'angles', or 'angle_min' and 'angle_increment' "
                         f"(LaserScan fields); found keys {sorted(keys)}")
    for key in ("range_min", "range_max"):
        if key in keys:
            scan[key] = ros.real_number(data[key], key)
    if angles.shape != ranges.shape:
        raise InputError(f"{angles.size} angles for {ranges.size} ranges")
    if not np.all(np.isfinite(angles)):
        raise InputError("angles must be finite")
    scan.update(ranges=ranges, angles=angles)
    return scan


def _read_csv(path: Path) -> dict:
    """Two columns, angle (rad) and range (m); a header row naming them is optional."""
    with path.open(newline="") as handle:
        rows = [row for row in csv.reader(handle) if row and not row[0].startswith("#")]
    if not rows:
        raise InputError("empty CSV")
    header = [cell.strip().lower() for cell in rows[0]]
    try:
        jsonio.number(header[0])
        names = ["angle", "range"]
    except ValueError:
        names, rows = header, rows[1:]
    aliases = {"angles": "angle", "ranges": "range", "theta": "angle", "r": "range"}
    names = [aliases.get(n, n) for n in names]
    if "angle" not in names or "range" not in names:
        raise InputError(f"CSV needs columns 'angle' and 'range', got {names}")
    if not rows:
        raise InputError("CSV has a header but no rows of angle, range")
    ia, ir = names.index("angle"), names.index("range")
    try:
        values = np.array([[jsonio.number(r[ia]), jsonio.number(r[ir])] for r in rows],
                          dtype=np.float32)
    except (ValueError, IndexError) as err:
        raise InputError(f"bad CSV row: {err}") from None
    return _scan_from_mapping({"angles": values[:, 0], "ranges": values[:, 1]})


# the words a JSON scan's ranges may hold (JSON has no inf or NaN); other text is refused
_RANGE_WORDS = {"inf": np.inf, "+inf": np.inf, "infinity": np.inf, "+infinity": np.inf,
                "-inf": -np.inf, "-infinity": -np.inf, "nan": np.nan}


def _range_word(text: str, key: str) -> float:
    if key == "ranges" and text.strip().lower() in _RANGE_WORDS:
        return _RANGE_WORDS[text.strip().lower()]
    raise InputError(f"{key} holds the text {text[:40]!r}: numbers only (a range may be "
                     f'"inf": no return)')


def load_scan(path) -> dict:
    """A scan as {'ranges', 'angles'[, 'range_min', 'range_max']}, float32 arrays.

    `.npz` and `.json` hold `ranges` with `angles` (body-frame CCW, rad) or the LaserScan
    fields `angle_min`, `angle_increment` (and optionally `range_min`, `range_max`). JSON
    has no inf or NaN: write no-returns as "inf" (or Python's Infinity) and use null for an
    erroneous beam (read as NaN, which the estimator excludes). `.csv` holds angle, range
    columns.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in SCAN_SUFFIXES:
        raise InputError(f"not a scan file (.npz, .csv, .json), suffix {suffix or 'none'!r}")
    _check_readable(path)
    try:
        if suffix == ".npz":  # only the scan's members, each refused from its header
            beams = RUN_LIMITS["scan_beams"]  # if longer than a scan may be
            return _scan_from_mapping(read_npz(path, {
                "ranges": beams, "angles": beams, "angle_min": 1, "angle_increment": 1,
                "range_min": 1, "range_max": 1}))
        if suffix == ".csv":
            return _read_csv(path)
        data = jsonio.loads(path.read_text(), constants=True)  # Infinity: no return
        if not isinstance(data, dict):
            raise InputError("JSON scan must be an object")
        for key in ("ranges", "angles"):  # "inf" for no return, null for an error
            if isinstance(data.get(key), list):
                data[key] = [np.nan if v is None else _range_word(v, key) if isinstance(v, str)
                             else ros.real_number(v, key) for v in data[key]]
        return _scan_from_mapping(data)
    except InputError:
        raise
    except (ValueError, OSError, TypeError, KeyError, UnicodeDecodeError, csv.Error) as err:
        raise InputError(f"cannot read scan: {err}".splitlines()[0][:300]) from None
