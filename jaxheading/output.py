"""Writing outputs whole or not at all.

    write_atomic(path, data)        bytes or text: a temp file beside `path`, fsync, rename
    save_figure(fig, path, dpi)     a matplotlib figure as PNG, the same way
    write_csv(path, rows, columns)  dicts as CSV rows (None as an empty cell), the same way
    drop_stale(folder, pattern, kept)  an earlier run's outputs that this one does not write

A kill leaves the old file or the new one, never half of one (a resume trusts what it
finds). And a name that is a symbolic link is replaced by the new file, not followed: a
link left in an output folder would have had its target, anywhere, overwritten. A device
or a pipe named as the output is written into.
"""

from __future__ import annotations

import csv
import io
import os
import uuid
from pathlib import Path

__all__ = ["write_atomic", "save_figure", "write_csv", "drop_stale"]


def write_atomic(path, data: bytes | str) -> Path:
    """Write `data` to `path` so a reader (or a resume after a kill) sees all or nothing.

    A `path` that is a device or a pipe (/dev/null, /dev/full, a FIFO) is written into as
    asked: renamed over, the device node itself would be replaced by a file."""
    path = Path(path)
    raw = data.encode() if isinstance(data, str) else data
    if not path.is_symlink() and path.exists() and not path.is_file() and not path.is_dir():
        with path.open("wb") as handle:
            handle.write(raw)
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        with tmp.open("wb") as handle:
            handle.write(raw)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def save_figure(fig, path, dpi: int = 100) -> Path:
    """`fig` as a PNG at `path`, through `write_atomic`."""
    buffer = io.BytesIO()
    fig.savefig(buffer, dpi=dpi, format="png")
    return write_atomic(path, buffer.getvalue())


def write_csv(path, rows: list[dict], columns=None) -> Path:
    """`rows` as CSV with a header of `columns` (None: the first row's keys), each row's
    values in that order, through `write_atomic`."""
    columns = list(rows[0]) if columns is None else list(columns)
    text = io.StringIO(newline="")
    writer = csv.writer(text)
    writer.writerow(columns)
    writer.writerows([row[k] for k in columns] for row in rows)
    return write_atomic(path, text.getvalue())


def drop_stale(folder, pattern: str, kept=()) -> None:
    """Delete the files of `folder` matching `pattern` (a glob) other than the names in
    `kept`: what an earlier run into the same folder wrote and this one does not (its
    figure of another method, its table of a comparison not made), which would otherwise
    sit beside this run's outputs as if they were its own."""
    for path in Path(folder).glob(pattern):
        if path.name not in kept and (path.is_file() or path.is_symlink()):
            path.unlink()
