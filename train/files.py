"""Files a run writes and a resume trusts: atomic writes, checksummed records, run identity.

    write_atomic(path, data)        the whole file or none of it (temp file, fsync, rename)
    sealed(text, identity) / unseal(text, identity)
                                    a text record ending in a checksum line; unseal returns
                                    None for a truncated, edited or foreign record
    identity(config)                sha256 of a config's canonical JSON: what makes a run
                                    the same run (resumes must match it exactly)
"""

from __future__ import annotations

import hashlib
import json

from jaxheading.output import write_atomic

__all__ = ["write_atomic", "sealed", "unseal", "identity", "SEAL", "REPORTS"]

SEAL = "# jaxheading sha256="

# What each report command writes in its --out (train/tune.py, train/cnn_train.py, the
# app's evaluate and paper); a name ending in "/" is a folder, one with a * a pattern of
# files. The CLI checks an --out against it before JAX loads, and a tune or sweep that no
# report file replaces an input.
REPORTS = {
    "sweep": ("sweep.json", "config.json", "summary.json", "sweep.csv",
              "heatmap_success_rate.png", "heatmap_cost.png", "chunks/",
              "chunks/chunk_*.csv", "bundle/"),
    "tune": ("config.json", "summary.json", "history.csv", "heldout_paper.csv",
             "heldout_tuned.csv", "convergence.png", "robustness.png", "bundle/"),
    "train-cnn": ("settings.json", "summary.json", "history.csv", "curves.png", "weights.npz",
                  "arch.json", "checkpoints/", "data/", "bundle/"),
    "evaluate": ("evaluation.json", "tunnels_paper.csv", "tunnels_bundle.csv",
                 "robustness.png"),
    "paper": ("paper.json", "report.md", "yaw_rates.png"),  # and fig*.png (app/paper.py)
}


def _digest(body: str, run: str) -> str:
    return hashlib.sha256(f"{run}\n{body}".encode()).hexdigest()


def sealed(body: str, run: str) -> str:
    """`body` (ending in a newline) plus a last line sealing it to the run `run`."""
    if not body.endswith("\n"):
        body += "\n"
    return f"{body}{SEAL}{_digest(body, run)} run={run}\n"


def unseal(text: str, run: str) -> str | None:
    """The body of a record `sealed` for run `run`; None if it is cut, changed or foreign."""
    body, sep, last = text.rstrip("\n").rpartition("\n")
    if not sep or not last.startswith(SEAL):
        return None
    body += "\n"
    return body if last == f"{SEAL}{_digest(body, run)} run={run}" else None


def identity(config: dict) -> str:
    """A short, stable id of a run's full configuration (sorted-key JSON, sha256)."""
    text = json.dumps(config, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]
