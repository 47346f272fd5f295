"""Outputs are written whole (temp file and rename): a symbolic link at an output's name is
replaced, never followed, and no temp file is left behind."""

import csv
import io

import imageio.v3 as iio
import numpy as np
import pytest

from jaxheading.output import drop_stale, save_figure, write_atomic, write_csv


@pytest.fixture
def linked(tmp_path):
    """(an output folder, a victim file outside it, the link to it at the name `out.x`)."""
    victim = tmp_path / "victim.txt"
    victim.write_text("VICTIM")
    out = tmp_path / "out"
    out.mkdir()
    (out / "out.x").symlink_to(victim)
    return out, victim


def test_write_atomic_replaces_a_link_and_leaves_no_temp_file(linked):
    out, victim = linked
    write_atomic(out / "out.x", "new")
    assert victim.read_text() == "VICTIM"
    assert not (out / "out.x").is_symlink() and (out / "out.x").read_text() == "new"
    assert sorted(p.name for p in out.iterdir()) == ["out.x"]


def test_save_figure_writes_a_png_of_the_figure(linked):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    out, victim = linked
    fig = Figure(figsize=(2, 1))
    FigureCanvasAgg(fig)
    fig.patch.set_facecolor((1.0, 0.0, 0.0))
    save_figure(fig, out / "out.x", 50)
    image = iio.imread(out / "out.x", extension=".png")
    assert image.shape[:2] == (50, 100) and (image[..., :3] == (255, 0, 0)).all()
    assert victim.read_text() == "VICTIM"


def test_write_csv_equals_the_csv_modules_dict_writer(tmp_path):
    rows = [{"a": 1, "b": None, "c": "x,y"}, {"a": 2.5, "b": True, "c": ""}]
    reference = io.StringIO(newline="")
    writer = csv.DictWriter(reference, fieldnames=["c", "a"], extrasaction="ignore")
    writer.writeheader()
    writer.writerows(rows)
    write_csv(tmp_path / "t.csv", rows, ["c", "a"])
    assert (tmp_path / "t.csv").read_bytes() == reference.getvalue().encode()
    write_csv(tmp_path / "all.csv", rows)  # the first row's keys; None as an empty cell
    assert list(csv.reader((tmp_path / "all.csv").open())) == [
        ["a", "b", "c"], ["1", "", "x,y"], ["2.5", "True", ""]]
    assert np.all([p.suffix == ".csv" for p in tmp_path.iterdir()])


def test_write_atomic_writes_into_a_device_and_leaves_it_a_device():
    """Renamed over, /dev/null itself would have become a file (a test run as root once
    turned /dev/full into one)."""
    import os
    import stat

    write_atomic("/dev/null", "discarded")
    assert stat.S_ISCHR(os.stat("/dev/null").st_mode)


def test_drop_stale_keeps_this_runs_files_and_what_the_pattern_does_not_name(tmp_path):
    for name in ("fig07_depth.png", "fig09_contour.png", "yaw_rates.png", "notes.txt"):
        (tmp_path / name).write_text(name)
    (tmp_path / "fig99_folder.png").mkdir()  # not a file: left alone
    drop_stale(tmp_path, "fig*.png", ["fig07_depth.png"])
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "fig07_depth.png", "fig99_folder.png", "notes.txt", "yaw_rates.png"]
