"""One grid sweep shared by two `jax.distributed` processes on localhost (CPU).

The processes are real `jaxheading sweep` commands: each flies the chunks c with
c % 2 == its id, they meet at one barrier, and process 0 writes the report. The merged
result must be the single-process sweep's, bit for bit (the same episode keys, and every
process flies batches of the same size on one CPU device), and a resume after a lost
process must fly exactly that process's chunks.
"""

import dataclasses
import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from jaxheading.app import cli
from jaxheading.train.sweep import (
    SweepSettings,
    check_sweep,
    chunk_owner,
    chunk_slices,
    owned_items,
)

REPO = Path(__file__).resolve().parents[2]
# 2x2 cells x 2 episodes = 8 items in chunks of 2: 4 chunks, 2 per process
SWEEP = ["sweep", "--tunnel", "straight", "--cells", "2x2", "--episodes", "2", "--chunk", "2",
         "--duration", "2"]
TIMEOUT_S = 300  # per command; a compile takes ~10 s here, two at once on 2 cores ~30 s


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("localhost", 0))
        return sock.getsockname()[1]


def _start(out: Path, log: Path, *extra) -> subprocess.Popen:
    # one CPU device per process, as in the single-process reference: the same batch
    # shapes, so the same floats
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["JAX_PLATFORMS"] = "cpu"
    # the resume reuses the reference's compile (a multi-process compile has its own key)
    env["JAX_COMPILATION_CACHE_DIR"] = str(log.parent / "jax_cache")
    env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    with log.open("w") as handle:
        return subprocess.Popen([sys.executable, "-m", "jaxheading.app.cli", *SWEEP, "--out",
                                 str(out), *extra], cwd=REPO, env=env, stdout=handle,
                                stderr=subprocess.STDOUT)


def _wait_all(procs: list, logs: list):
    """Wait for every command; kill the rest as soon as one fails or time is up (a peer
    that died leaves the others waiting at the barrier for minutes)."""
    deadline = time.monotonic() + TIMEOUT_S
    try:
        while any(p.poll() is None for p in procs):
            failed = any(p.poll() not in (None, 0) for p in procs)
            if failed or time.monotonic() > deadline:
                break
            time.sleep(0.2)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    for p, log in zip(procs, logs, strict=True):
        assert p.returncode == 0, f"{p.args[-2:]} exit {p.returncode}:\n{log.read_text()[-3000:]}"


def _run(tmp_path, out: Path, name: str, *extra):
    log = tmp_path / f"{name}.log"
    _wait_all([_start(out, log, *extra)], [log])
    return log.read_text()


def _chunks(out: Path) -> dict:
    return {p.name: p.read_bytes() for p in sorted((out / "chunks").glob("chunk_*.csv"))}


# four sweep commands, three compiles: ~40 s on a quiet 2-core CPU (not `slow`: < 60 s)
def test_two_processes_sweep_like_one_and_a_lost_share_resumes(tmp_path):
    ref = tmp_path / "ref"
    _run(tmp_path, ref, "ref")

    out = tmp_path / "shared"
    port = _free_port()
    logs = [tmp_path / f"process{i}.log" for i in range(2)]
    procs = [_start(out, logs[i], "--coordinator", f"localhost:{port}", "--num-processes",
                    "2", "--process-id", str(i)) for i in range(2)]
    _wait_all(procs, logs)
    assert "best cell" in logs[0].read_text()  # process 0 reports ...
    assert "process 1/2: 2 chunks flown now" in logs[1].read_text()  # ... the other does not
    summary = json.loads((out / "summary.json").read_text())
    assert summary["processes"] == 2 and summary["chunks_flown_by_process"] == [2, 2]
    assert summary["chunks_flown_now"] == 4
    assert list(_chunks(out)) == [f"chunk_{c:05d}.csv" for c in range(4)]
    assert _chunks(out) == _chunks(ref)  # the same rows, the same floats
    assert (out / "sweep.csv").read_text() == (ref / "sweep.csv").read_text()
    assert (out / "sweep.json").read_text() == (ref / "sweep.json").read_text()

    # process 1 "died": its chunks (1 and 3) are gone; one process flies exactly those
    kept = {c: (out / "chunks" / f"chunk_{c:05d}.csv").stat().st_mtime_ns for c in (0, 2)}
    for c in (1, 3):
        (out / "chunks" / f"chunk_{c:05d}.csv").unlink()
    (out / "sweep.csv").unlink()
    _run(tmp_path, out, "resume")
    summary = json.loads((out / "summary.json").read_text())
    assert summary["processes"] == 1 and summary["chunks_flown_now"] == 2
    assert {c: (out / "chunks" / f"chunk_{c:05d}.csv").stat().st_mtime_ns
            for c in (0, 2)} == kept  # untouched
    assert _chunks(out) == _chunks(ref)
    assert (out / "sweep.csv").read_text() == (ref / "sweep.csv").read_text()


@pytest.mark.parametrize("processes", [1, 2, 3, 5])
def test_every_chunk_has_exactly_one_owner(processes):
    settings = SweepSettings(method="lidar", tunnel="t", cells=(3, 3), episodes=3, chunk=4)
    slices = chunk_slices(settings)
    assert [s.stop - s.start for s in slices] == [4] * 6 + [3]  # 27 items
    owners = [chunk_owner(c, processes) for c in range(len(slices))]
    assert set(owners) <= set(range(processes))
    shares = [owned_items(settings, i, processes) for i in range(processes)]
    assert sum(shares) == 27 and max(shares) - min(shares) <= 4  # round robin: balanced


def test_processes_creating_the_same_sweep_at_once_agree(tmp_path):
    settings = SweepSettings(method="lidar", tunnel="t", cells=(2, 2), episodes=2, chunk=2)
    out = tmp_path / "new" / "sweep"
    errors, start = [], threading.Barrier(8)

    def claim():
        start.wait()
        try:
            check_sweep(out, settings)
        except Exception as err:  # noqa: BLE001 (collected, asserted below)
            errors.append(err)

    threads = [threading.Thread(target=claim) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    assert [p.name for p in out.iterdir()] == ["sweep.json"]  # no temporary file left
    assert json.loads((out / "sweep.json").read_text())["chunk"] == 2
    with pytest.raises(ValueError, match="different sweep"):
        check_sweep(out, dataclasses.replace(settings, episodes=3))


@pytest.mark.parametrize("flags, message", [
    (["--coordinator", "localhost:1234"], "go together; got only --coordinator"),
    (["--num-processes", "2", "--process-id", "0"], "go together"),
    (["--coordinator", "localhost", "--num-processes", "2", "--process-id", "0"], "HOST:PORT"),
    (["--coordinator", "h:70000", "--num-processes", "2", "--process-id", "0"], "HOST:PORT"),
    (["--coordinator", "h:1", "--num-processes", "0", "--process-id", "0"], "must be >= 1"),
    (["--coordinator", "h:1", "--num-processes", "2", "--process-id", "2"], "in 0..1"),
])
def test_bad_distributed_flags_fail_in_one_line(flags, message, capsys):
    assert cli.main(["sweep", *flags]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
